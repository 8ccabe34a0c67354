//! Estimation end to end: exact recovery on model-matched frames, accuracy on rendered frames,
//! the Cramér–Rao comparison, every status and how to reach it, and `suncal estimate`'s files
//! and errors. Numbers are printed (`--nocapture`) for the report.

use rand::SeedableRng;
use std::path::Path;
use suncal::cli::estimate::{run as run_cli, EstimateArgs, COLUMNS};
use suncal::dataset::npy::{Dtype, NpyWriter};
use suncal::dataset::Dataset;
use suncal::detect::Layout;
use suncal::engine::{Backend, Engine};
use suncal::estimate::crlb::{self, configs, model_matched_study, rendered_study};
use suncal::estimate::report::accuracy;
use suncal::estimate::synth::{self, SynthSpec};
use suncal::estimate::width_model::{Quartic, WidthModel};
use suncal::estimate::{estimate_frames, Algorithm, EstimateOptions, FrameEstimate, NoiseModel, Status};
use suncal::fieldpoints::annulus_points;
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::sensor::geometry::sun_from_angles;
use suncal::Sensor;

fn field(n: usize) -> Vec<[f64; 3]> {
    let annuli = if n >= 200 { 12 } else { 3 };
    annulus_points(n, annuli, 70f64.to_radians()).unwrap().iter().map(|p| p.s0).collect()
}

/// Rendered frames of `suns`: the noisy counts, or the noise-free ideal frame.
fn rendered(sensor: &Sensor, suns: &[[f64; 3]], noise: bool, seed: u64) -> Vec<f32> {
    let r = Renderer::new(sensor, RenderOptions { noise, optics_only: false, sample_scale: 1 }, seed);
    let f = r.render_cpu(0, suns);
    if noise {
        f.counts.iter().map(|&c| c as f32).collect()
    } else {
        f.ideal
    }
}

fn quartic() -> WidthModel {
    WidthModel {
        x: Quartic { a: 1.3e-8, b: 7.24e-5, c: 0.974, x0: 120.42 },
        y: Quartic { a: 2e-8, b: 3e-5, c: 1.1, x0: 130.0 },
    }
}

fn gapped() -> Sensor {
    let mut s = Sensor::ss411();
    s.gap_long = 25e-6;
    s.gap_trans = 12e-6;
    s
}

fn opts(sensor: &Sensor, alg: Algorithm, width: WidthModel, quantised: bool) -> EstimateOptions {
    let mut o = EstimateOptions::new(sensor, alg);
    o.width = width;
    o.noise.quantised = quantised;
    o
}

/// Noise-free model frames: NLSQ recovers every position to 1e-4 px (constant and quartic
/// widths, with and without chip gaps, 3-peak frames included); linear-phase converges to the
/// same point; the centroid stays within its window-truncation bias.
#[test]
fn model_frames_are_recovered() {
    for (name, sensor, width) in
        [("ss411, sigma 1.15", Sensor::ss411(), WidthModel::default()), ("gaps, quartic widths", gapped(), quartic())]
    {
        let layout = Layout::new(&sensor);
        // 1800 ADU: two coinciding model peaks stay below the 12-bit full scale.
        let spec = SynthSpec { width, amplitude_adu: 1800.0, ..SynthSpec::default() };
        let mut frames = Vec::new();
        let mut truth = Vec::new();
        for s0 in field(400) {
            let Ok(t) = synth::truth(&sensor, &spec, s0) else { continue };
            frames.extend(synth::expected_frame(&layout, &width, t.u, t.amp, 70.0).iter().map(|&v| v as f32));
            truth.push(t);
        }
        // The centroid's window bias grows with the width (Table 3.1's quartic reaches 4.7 px).
        let centroid = if width.is_constant() { (0.015, 0.1) } else { (0.03, 0.25) };
        for (alg, tol_rms, tol_max) in [
            (Algorithm::Nlsq, 1e-4, 1e-4),
            (Algorithm::LinearPhase, 1e-4, 1e-4),
            (Algorithm::Centroid, centroid.0, centroid.1),
        ] {
            let r = estimate_frames(&sensor, &frames, &opts(&sensor, alg, width, false), &Engine::Cpu).unwrap();
            let (mut worst, mut ss, mut n, mut three, mut cut) = (0.0f64, 0.0, 0usize, 0usize, 0usize);
            for (e, t) in r.iter().zip(&truth) {
                // The centroid leaves a pair to its other member when a peak is cut by the chip
                // gap or an array end; with no usable member the frame says so.
                if alg == Algorithm::Centroid && matches!(e.status, Status::InGap | Status::OffArray) {
                    cut += 1;
                    continue;
                }
                assert_eq!(e.status, Status::Ok, "{name} {}: {e:?}", alg.name());
                three += (e.peaks == 3) as usize;
                let m = e.m.unwrap();
                for k in 0..4 {
                    let d = (m[k] - t.m[k]).abs();
                    worst = worst.max(d);
                    ss += d * d;
                    n += 1;
                }
            }
            assert!(cut * 20 < r.len(), "{name} {}: {cut} frames cut", alg.name());
            let rms = (ss / n as f64).sqrt();
            eprintln!(
                "{name:<22} {:<12} {} frames ({three} with 3 peaks, {cut} in_gap/off_array): rms {rms:.2e} px, max {worst:.2e} px",
                alg.name(),
                r.len()
            );
            assert!(rms <= tol_rms && worst <= tol_max, "{name} {}: rms {rms:e} max {worst:e}", alg.name());
            assert!(three > 0, "the field has 3-peak frames");
        }
    }
}

/// Rendered frames of the default sensor, noise-free and noisy (800 points, 12 annuli, 70 deg):
/// every frame ok and each algorithm's sun-vector error within bounds that leave some margin
/// over what it reaches (printed).
#[test]
fn rendered_frames_are_accurate() {
    let s = Sensor::ss411();
    let suns = field(800);
    // (algorithm, max mean, max max) [mrad], for noise-free and noisy frames alike.
    let limits = [(Algorithm::Centroid, 0.25, 1.5), (Algorithm::Nlsq, 0.25, 1.5), (Algorithm::LinearPhase, 0.3, 1.5)];
    for noise in [false, true] {
        let frames = rendered(&s, &suns, noise, 1);
        for (alg, mean, max) in limits {
            let r = estimate_frames(&s, &frames, &opts(&s, alg, WidthModel::default(), noise), &Engine::Cpu).unwrap();
            let rep = accuracy(alg.name(), &r, &suns);
            eprintln!("rendered, noise {noise:<5} {}", rep.line());
            let st = rep.overall.unwrap();
            assert_eq!(st.n, 800, "{}: {:?}", alg.name(), rep.statuses);
            assert!(st.mean_mrad < mean && st.max_mrad < max, "{}", rep.line());
        }
    }
}

/// Cramér–Rao: on model-matched frames (the estimators' Gaussian, sigma 1.15, Poisson and read
/// noise of the default detector, uint16 counts) NLSQ is within 10 % of the bound; the other
/// estimators and the thesis' unweighted NLSQ are reported.
#[test]
fn nlsq_reaches_the_cramer_rao_bound() {
    let s = Sensor::ss411();
    let noise = NoiseModel::from_sensor(&s);
    let mut cfg = configs(&s, &Algorithm::ALL);
    let mut unweighted = EstimateOptions::new(&s, Algorithm::Nlsq);
    unweighted.nlsq.weighted = false;
    cfg.push(("nlsq unweighted (eq 2.27)".into(), unweighted));
    let rows = model_matched_study(&s, &SynthSpec::default(), &noise, &field(240), 16, 11, &cfg);
    for r in &rows {
        eprintln!("model-matched {}", r.line());
    }
    let nlsq = &rows[1];
    assert!(nlsq.frames > 3000 && nlsq.efficiency < 1.10 && nlsq.efficiency > 0.9, "{}", nlsq.line());
    assert!(rows[2].efficiency < 1.25, "{}", rows[2].line());
    assert!(rows[3].efficiency > nlsq.efficiency, "weighting should help: {}", rows[3].line());
    assert!(rows[0].noise_efficiency < 2.0 && rows[0].efficiency > rows[0].noise_efficiency, "{}", rows[0].line());
}

/// Rendered frames (model mismatch) against the Gaussian model's bound; and what a width model
/// fitted to the renderer's peaks buys NLSQ there.
#[test]
fn rendered_frames_against_the_bound() {
    let s = Sensor::ss411();
    let suns = field(160);
    let mut cfg = configs(&s, &Algorithm::ALL);
    // A width model fitted to noise-free renders (what `suncal width-fit` does).
    let calib = field(800);
    let ideal = rendered(&s, &calib, false, 2);
    let est =
        estimate_frames(&s, &ideal, &opts(&s, Algorithm::Nlsq, WidthModel::default(), false), &Engine::Cpu).unwrap();
    let samples = suncal::widthfit::width_samples(&s, &ideal, &est);
    let width = suncal::widthfit::fit_width_model(&samples).unwrap();
    eprintln!("width model fitted to {} rendered peaks: {width:?}", samples.len());
    let mut with_width = EstimateOptions::new(&s, Algorithm::Nlsq);
    with_width.width = width;
    cfg.push(("nlsq + width model".into(), with_width));
    let study = rendered_study(&s, &suns, 8, 4, &cfg);
    for r in &study.physical {
        eprintln!("rendered vs renderer's bound {}", r.line());
    }
    for r in &study.gaussian {
        eprintln!("rendered vs Gaussian bound   {}", r.line());
    }
    for r in &study.physical {
        assert!(r.frames as f64 > 0.99 * r.drawn as f64, "{}", r.line());
        assert!(r.noise_efficiency > 0.9 && r.noise_efficiency < 3.0 && r.efficiency < 10.0, "{}", r.line());
    }
}

/// A frame of four sampled Gaussians at chip-1 coordinates `u` on the default layout.
fn model_frame(sensor: &Sensor, u: [f64; 4], amp: f64) -> Vec<f32> {
    let l = Layout::new(sensor);
    synth::expected_frame(&l, &WidthModel::default(), u, [amp; 4], 70.0).iter().map(|&v| v as f32).collect()
}

fn one(sensor: &Sensor, alg: Algorithm, frame: &[f32]) -> FrameEstimate {
    let o = opts(sensor, alg, WidthModel::default(), false);
    estimate_frames(sensor, frame, &o, &Engine::Cpu).unwrap()[0]
}

fn statuses(sensor: &Sensor, frame: &[f32]) -> Vec<Status> {
    Algorithm::ALL.iter().map(|&a| one(sensor, a, frame).status).collect()
}

/// Every status, by a way to reach it, for every algorithm where it applies.
#[test]
fn every_status_is_reachable() {
    let s = Sensor::ss411();
    let l = Layout::new(&s);
    let (sx, sy) = (l.spacing[0], l.spacing[1]);
    let all = |want: Status, frame: &[f32], what: &str| {
        for (a, st) in Algorithm::ALL.iter().zip(statuses(&s, frame)) {
            assert_eq!(st, want, "{what}: {}", a.name());
        }
    };
    let good = model_frame(&s, [100.0, 100.0 + sx, 150.0, 150.0 + sy], 2500.0);
    all(Status::Ok, &good, "clean frame");
    // bad_frame: a NaN pixel (float32 frames can carry one).
    let mut nan = good.clone();
    nan[17] = f32::NAN;
    all(Status::BadFrame, &nan, "NaN pixel");
    // no_peaks: a dark frame (sun far outside the field of view).
    all(Status::NoPeaks, &vec![70.0f32; 256], "dark frame");
    // too_few_peaks: the y pair off the array, or three peaks that are no overlap.
    let two = model_frame(&s, [100.0, 100.0 + sx, 400.0, 400.0 + sy], 2500.0);
    all(Status::TooFewPeaks, &two, "two peaks");
    let three = model_frame(&s, [100.0, 100.0 + sx, 300.0, 200.0], 2500.0);
    all(Status::TooFewPeaks, &three, "three peaks, no overlap");
    // no_match: four peaks whose spacings fit no slit pair (e.g. the wrong sensor file).
    let wrong = model_frame(&s, [40.0, 60.0, 150.0, 190.0], 2500.0);
    all(Status::NoMatch, &wrong, "wrong spacings");
    // ambiguous_match: a fifth peak makes a second y pair as good as the first.
    let mut amb = model_frame(&s, [40.0, 40.0 + sx, 150.0, 150.0 + sy], 2500.0);
    let extra = model_frame(&s, [300.0, 300.0, 150.0 + 2.0 * sy, 400.0], 2500.0);
    amb.iter_mut().zip(&extra).for_each(|(a, e)| *a += e - 70.0);
    all(Status::AmbiguousMatch, &amb, "two y pairs");
    // saturated: the ADC clips the peak tops (a 11-bit converter under 2500 ADU peaks);
    // positions still come out, NLSQ without the clipped pixels.
    let mut s11 = s.clone();
    s11.detector.adc_bits = 11;
    let clipped: Vec<f32> =
        model_frame(&s11, [100.3, 100.3 + sx, 150.6, 150.6 + sy], 2500.0).iter().map(|v| v.min(2047.0)).collect();
    for (a, st) in Algorithm::ALL.iter().zip(statuses(&s11, &clipped)) {
        assert_eq!(st, Status::Saturated, "{}", a.name());
    }
    let n = one(&s11, Algorithm::Nlsq, &clipped);
    assert!((n.m.unwrap()[0] - 100.3).abs() < 1e-3, "NLSQ on a clipped frame: {n:?}");
    // diverged: NLSQ out of iterations; a window without signal (centroid, linear-phase).
    let mut o = opts(&s, Algorithm::Nlsq, WidthModel::default(), false);
    o.nlsq = o.nlsq.with_max_iter(1).unwrap();
    let off = model_frame(&s, [100.4, 100.4 + sx, 150.4, 150.4 + sy], 2500.0);
    assert_eq!(estimate_frames(&s, &off, &o, &Engine::Cpu).unwrap()[0].status, Status::Diverged);
    let mut holes = vec![100.0f32; 256];
    for c in [60usize, 93, 150, 161] {
        holes[c] = 3000.0;
        for d in [1usize, 2, 3] {
            holes[c - d] = -3000.0;
            holes[c + d] = -3000.0;
        }
    }
    // (the spacings of the holes' spikes: 33 and 11 px, within the matching tolerance)
    assert_eq!(one(&s, Algorithm::Centroid, &holes).status, Status::Diverged);
    assert_eq!(one(&s, Algorithm::LinearPhase, &holes).status, Status::Diverged);
    // in_gap: with a 3 px longitudinal gap, a strip whose centre falls between the chips
    // (its tails still light pixels 127 and 128).
    let mut g = s.clone();
    g.gap_long = 3.0 * g.pixel_pitch;
    let lg = Layout::new(&g);
    let in_gap =
        synth::expected_frame(&lg, &WidthModel::default(), [128.2 - sx, 128.2, 60.0, 60.0 + sy], [2500.0; 4], 70.0);
    let in_gap: Vec<f32> = in_gap.iter().map(|&v| v as f32).collect();
    for (a, st) in Algorithm::ALL.iter().zip(statuses(&g, &in_gap)) {
        assert_eq!(st, Status::InGap, "{}", a.name());
    }
    // off_array: a peak centred just past pixel 0.
    let edge = model_frame(&s, [-0.8, -0.8 + sx, 150.0, 150.0 + sy], 2500.0);
    all(Status::OffArray, &edge, "peak past pixel 0");
    // out_of_fov: a sun at 75 deg (rendered with a wider field), estimated with the 70 deg sensor.
    let mut wide = s.clone();
    wide.field.fov_half_angle_deg = 85.0;
    let s0 = sun_from_angles(75f64.to_radians(), 0.3);
    let t = synth::truth(&wide, &SynthSpec::default(), s0).unwrap();
    let far = synth::expected_frame(&l, &WidthModel::default(), t.u, [2500.0; 4], 70.0);
    let far: Vec<f32> = far.iter().map(|&v| v as f32).collect();
    all(Status::OutOfFov, &far, "75 deg sun");
    let est = one(&wide, Algorithm::Nlsq, &far);
    assert_eq!(est.status, Status::Ok, "the wider sensor accepts it");
}

/// Detection on integer frames: ties at the peak never lose a peak (eq 2.10's slip), over
/// rendered uint16 frames whose peaks sit half-way between pixels.
#[test]
fn ties_never_lose_a_peak() {
    let s = Sensor::ss411();
    // Suns along +x whose x1 peak sits at a half pixel.
    let mut suns = Vec::new();
    for i in 0..200 {
        let zeta = (0.1 + 0.3 * i as f64).to_radians();
        suns.push(sun_from_angles(zeta, 0.0));
    }
    let frames = rendered(&s, &suns, true, 9);
    let plateaus = frames.chunks(256).filter(|f| (1..255).any(|k| f[k] > 1000.0 && f[k] == f[k + 1])).count();
    let r = estimate_frames(&s, &frames, &EstimateOptions::new(&s, Algorithm::Nlsq), &Engine::Cpu).unwrap();
    let ok = r.iter().filter(|e| e.status == Status::Ok).count();
    eprintln!("{plateaus} frames with a tie at a peak top; {ok}/{} ok", r.len());
    assert_eq!(ok, r.len());
}

/// A dataset directory: uint16 frames, truth.csv and manifest.json of a small render.
fn dataset(dir: &Path, n: usize) {
    let s = Sensor::ss411();
    let suns = field(n);
    let r = Renderer::new(&s, RenderOptions::default(), 5).render_cpu(0, &suns);
    let mut w = NpyWriter::create(&dir.join("frames.npy"), Dtype::U16, n, 256).unwrap();
    w.write_u16(&r.counts.iter().map(|&c| c as u16).collect::<Vec<_>>()).unwrap();
    w.finish().unwrap();
    let mut t = String::from("id,s0x,s0y,s0z\n");
    for (i, v) in suns.iter().enumerate() {
        t.push_str(&format!("{i},{:?},{:?},{:?}\n", v[0], v[1], v[2]));
    }
    std::fs::write(dir.join("truth.csv"), t).unwrap();
    std::fs::write(dir.join("manifest.json"), serde_json::json!({ "sensor": s }).to_string()).unwrap();
}

/// The command as a test drives it: outputs are replaced between runs.
fn run(a: &EstimateArgs) -> anyhow::Result<()> {
    run_cli(a, true)
}

fn args(dir: &Path, out: &Path) -> EstimateArgs {
    EstimateArgs {
        dataset: dir.to_path_buf(),
        algorithm: Algorithm::Nlsq,
        width_model: None,
        sensor: None,
        backend: Backend::Cpu,
        sigma: None,
        out: out.display().to_string(),
        report: None,
        unweighted: false,
        free_width: false,
        nlsq_cpu: suncal::estimate::nlsq::CpuFit::Lanes,
        block_frames: suncal::cli::estimate::STREAM_FRAMES,
        profile_cpu: suncal::estimate::nlsq::CpuFit::Lanes,
    }
}

#[test]
fn estimate_writes_csv_and_report() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("set");
    std::fs::create_dir(&dir).unwrap();
    dataset(&dir, 120);
    let out = tmp.path().join("est.csv");
    let rep = tmp.path().join("report");
    for alg in Algorithm::ALL {
        let a = EstimateArgs { algorithm: alg, report: Some(rep.clone()), ..args(&dir, &out) };
        run(&a).unwrap();
        let text = std::fs::read_to_string(&out).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next().unwrap(), COLUMNS.join(","));
        let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
        assert_eq!(rows.len(), 120);
        assert!(
            rows.iter().all(|r| r.len() == 13 && r[1] == "ok" && r[10].parse::<f64>().unwrap() < 2e-3),
            "{}",
            alg.name()
        );
        for f in ["summary.txt", "summary.json", "by_angle.csv", "fov_error_map.png", "error_vs_angle.png"] {
            let p = rep.join(format!("{}_{f}", alg.name()));
            assert!(p.exists(), "{}", p.display());
        }
        assert!(image::open(rep.join(format!("{}_fov_error_map.png", alg.name()))).is_ok());
        // The thesis' Figs 2.4 and 3.1 come from the same frames.
        for f in ["fig2_4_peaks.png", "fig3_1_peak_fit.png", "fig3_1_residual.png"] {
            assert!(image::open(rep.join(f)).is_ok(), "{f}");
        }
    }
    // Every estimator against the rendered-shape bound: no estimator beats the bound (over
    // the whole set, where chance cannot lift it by more than a few per cent), and the
    // profile fit comes closest.
    let eff = std::fs::read_to_string(rep.join("efficiency.csv")).unwrap();
    let mut lines = eff.lines();
    assert_eq!(lines.next().unwrap(), "algorithm,zeta_lo_deg,zeta_hi_deg,n,rms_px,bound_px,rms_over_bound");
    let rows: Vec<Vec<String>> = lines.map(|l| l.split(',').map(str::to_string).collect()).collect();
    let overall =
        |a: Algorithm| -> f64 { rows.iter().rfind(|r| r[0] == a.name()).map(|r| r[6].parse().unwrap()).unwrap() };
    for a in Algorithm::ALL {
        assert!(overall(a) > 0.9, "{}: {} below the bound", a.name(), overall(a));
    }
    assert!(overall(Algorithm::Profile) < overall(Algorithm::Nlsq), "{eff}");
    assert!(image::open(rep.join("efficiency.png")).is_ok());
    // Without truth: err_rad is empty; a width-model file and --sigma are accepted.
    std::fs::remove_file(dir.join("truth.csv")).unwrap();
    let wm = tmp.path().join("w.toml");
    std::fs::write(&wm, quartic().to_toml()).unwrap();
    run(&EstimateArgs { width_model: Some(wm), ..args(&dir, &out) }).unwrap();
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(text.lines().skip(1).all(|l| l.split(',').nth(10) == Some("")));
    run(&EstimateArgs { sigma: Some(1.3), ..args(&dir, &out) }).unwrap();
    // A GPU-less `--backend gpu` is an error only for NLSQ when no adapter exists at all; the
    // CPU-only algorithms ignore it (with a note).
    run(&EstimateArgs { algorithm: Algorithm::Centroid, backend: Backend::Gpu, ..args(&dir, &out) }).unwrap();
}

#[test]
fn float_frames_without_manifest_or_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let s = Sensor::ss411();
    let suns = field(40);
    let ideal = rendered(&s, &suns, false, 1);
    let mut w = NpyWriter::create(&dir.join("frames_ideal.npy"), Dtype::F32, 40, 256).unwrap();
    w.write_f32(&ideal).unwrap();
    w.finish().unwrap();
    let ds = Dataset::load(dir, None).unwrap();
    assert_eq!((ds.n_frames, ds.dtype, ds.truth.is_none()), (40, Dtype::F32, true));
    let out = dir.join("o.csv");
    run(&args(dir, &out)).unwrap();
    assert_eq!(std::fs::read_to_string(&out).unwrap().lines().filter(|l| l.contains(",ok,")).count(), 40);
}

/// Every bad input is one clean line, never a panic.
#[test]
fn bad_datasets_are_clean_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("set");
    std::fs::create_dir(&dir).unwrap();
    dataset(&dir, 10);
    let out = tmp.path().join("o.csv");
    let err = |a: &EstimateArgs| -> String {
        let e = format!("{:#}", run(a).unwrap_err());
        assert!(!e.contains('\n'), "multi-line: {e}");
        e
    };
    let frames = dir.join("frames.npy");
    let good = std::fs::read(&frames).unwrap();
    // Wrong frame width.
    let mut w = NpyWriter::create(&frames, Dtype::U16, 10, 200).unwrap();
    w.write_u16(&vec![70u16; 2000]).unwrap();
    w.finish().unwrap();
    assert!(err(&args(&dir, &out)).contains("200 pixels wide"), "{}", err(&args(&dir, &out)));
    // Truncated and non-npy files.
    std::fs::write(&frames, &good[..good.len() - 7]).unwrap();
    assert!(err(&args(&dir, &out)).contains("truncated"));
    std::fs::write(&frames, "id,s0x\n0,1\n").unwrap();
    assert!(err(&args(&dir, &out)).contains("not an .npy"));
    std::fs::write(&frames, &good).unwrap();
    // Ids that do not match the frames.
    let truth = dir.join("truth.csv");
    let t = std::fs::read_to_string(&truth).unwrap();
    std::fs::write(&truth, t.replace("\n9,", "\n12,")).unwrap();
    assert!(err(&args(&dir, &out)).contains("id 12 has no frame"));
    let short: String = t.lines().take(10).map(|l| format!("{l}\n")).collect();
    std::fs::write(&truth, short).unwrap();
    assert!(err(&args(&dir, &out)).contains("9 rows but frames.npy has 10 frames"));
    std::fs::write(&truth, t.replace("\n3,", "\n2,")).unwrap();
    assert!(err(&args(&dir, &out)).contains("duplicate id 2"));
    // The truth is parsed beside the first block's fit: its failure still commits no output.
    assert!(!out.exists(), "a failed run left {out:?}");
    std::fs::write(&truth, &t).unwrap();
    // Missing files and directories; a bad manifest; bad width settings.
    assert!(err(&args(&tmp.path().join("nope"), &out)).contains("no such dataset directory"));
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    assert!(err(&args(&empty, &out)).contains("no frames.npy"));
    std::fs::write(dir.join("manifest.json"), "{\"sensor\": {\"phi\": 0}}").unwrap();
    assert!(err(&args(&dir, &out)).contains("manifest.json"));
    std::fs::write(dir.join("manifest.json"), "{}").unwrap();
    assert!(err(&args(&dir, &out)).contains("give --sensor"));
    std::fs::remove_file(dir.join("manifest.json")).unwrap();
    assert!(err(&EstimateArgs { sigma: Some(-1.0), ..args(&dir, &out) }).contains("--sigma"));
    let wm = tmp.path().join("w.toml");
    std::fs::write(&wm, "[x]\na = 1\n").unwrap();
    assert!(err(&EstimateArgs { width_model: Some(wm), ..args(&dir, &out) }).contains("w.toml"));
    std::fs::remove_file(&truth).unwrap();
    assert!(err(&EstimateArgs { report: Some(tmp.path().join("r")), ..args(&dir, &out) }).contains("needs truth.csv"));
}

/// The binary: `suncal estimate` is wired and fails with one line and a non-zero exit.
#[test]
fn binary_estimate_runs_and_fails_cleanly() {
    let tmp = tempfile::tempdir().unwrap();
    dataset(tmp.path(), 20);
    let out = tmp.path().join("o.csv");
    let run = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_suncal"))
            .args(["estimate", "--dataset"])
            .arg(tmp.path())
            .args(["--out", out.to_str().unwrap(), "--backend", "cpu"])
            .args(extra)
            .output()
            .unwrap()
    };
    let ok = run(&["--algorithm", "linear-phase"]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let bad = run(&["--algorithm", "nlsq", "--sigma", "0"]);
    let e = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && e.trim().lines().count() == 1 && e.contains("--sigma"), "{e}");
}

/// `--unweighted` is eq 2.27 as printed: on frames whose noise is strongly non-uniform (shot
/// noise of a bright peak over a nearly noiseless background) the weighted fit is the more
/// precise. Their means differ by a few hundredths of a pixel: the rendered strip is not a
/// Gaussian, and the misfit's pull on the position depends on which pixels weigh most.
#[test]
fn unweighted_nlsq_is_less_precise_on_shot_noise_limited_frames() {
    let mut s = Sensor::ss411();
    // Shot-noise limited: 10 e- per ADU over 16 bits, little read noise, dark charge or stray light.
    s.detector.e_per_adu = 10.0;
    s.detector.adc_bits = 16;
    s.detector.read_noise_e = 2.0;
    s.detector.dark_e = 5.0;
    s.detector.stray_fraction = 0.0;
    s.detector.ghost_fraction = 0.0;
    let k = 300;
    let suns = vec![sun_from_angles(25f64.to_radians(), 0.6); k];
    let frames = rendered(&s, &suns, true, 11);
    let spread = |weighted: bool| -> (f64, f64) {
        let mut o = EstimateOptions::new(&s, Algorithm::Nlsq);
        o.nlsq.weighted = weighted;
        let r = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
        let xs: Vec<f64> = r.iter().filter(|e| e.status == Status::Ok).map(|e| e.m.unwrap()[0]).collect();
        assert!(xs.len() > k * 9 / 10, "{} of {k} frames ok", xs.len());
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        (mean, (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (xs.len() - 1) as f64).sqrt())
    };
    let ((mw, sw), (mu, su)) = (spread(true), spread(false));
    eprintln!("m_x1 scatter: weighted {sw:.5} px, unweighted {su:.5} px (ratio {:.3})", su / sw);
    // The standard error of a standard deviation of 300 draws is 4%: the two sides apart by more.
    assert!(su > 1.1 * sw, "unweighted scatter {su} px not above weighted {sw} px");
    eprintln!("m_x1 mean: weighted {mw:.4} px, unweighted {mu:.4} px");
    assert!((mw - mu).abs() < 0.1, "means {mw} and {mu}");
}

#[test]
fn unweighted_switch_reaches_the_fit_and_is_refused_elsewhere() {
    let tmp = tempfile::tempdir().unwrap();
    dataset(tmp.path(), 30);
    let (a, b) = (tmp.path().join("w.csv"), tmp.path().join("u.csv"));
    run(&args(tmp.path(), &a)).unwrap();
    run(&EstimateArgs { unweighted: true, ..args(tmp.path(), &b) }).unwrap();
    let (ta, tb) = (std::fs::read_to_string(&a).unwrap(), std::fs::read_to_string(&b).unwrap());
    assert_ne!(ta, tb, "--unweighted changed no estimate");
    let e = format!(
        "{:#}",
        run(&EstimateArgs { unweighted: true, algorithm: Algorithm::Centroid, ..args(tmp.path(), &b) }).unwrap_err()
    );
    assert!(e.contains("--unweighted") && e.contains("nlsq"), "{e}");
}

/// The library's statuses agree with the rendered truth: frames whose truth is off the array
/// or outside the field of view never come out ok.
#[test]
fn truth_failures_are_never_ok() {
    let mut wide = Sensor::ss411();
    wide.field.fov_half_angle_deg = 88.0;
    let mut rng = rand::rngs::StdRng::seed_from_u64(2);
    let suns: Vec<[f64; 3]> = (0..200)
        .map(|_| {
            use rand::Rng;
            sun_from_angles(rng.random_range(60f64..85.0).to_radians(), rng.random_range(0.0..std::f64::consts::TAU))
        })
        .collect();
    let frames = rendered(&wide, &suns, true, 3);
    let s = Sensor::ss411();
    for alg in Algorithm::ALL {
        let r = estimate_frames(&s, &frames, &EstimateOptions::new(&s, alg), &Engine::Cpu).unwrap();
        let mut tally = std::collections::BTreeMap::new();
        for (e, s0) in r.iter().zip(&suns) {
            *tally.entry(e.status.as_str()).or_insert(0) += 1;
            if s.forward(*s0).is_err() {
                assert_ne!(e.status, Status::Ok, "{}: truth {:?} fails the forward model", alg.name(), s.forward(*s0));
            }
        }
        eprintln!("60-85 deg suns, {}: {tally:?}", alg.name());
    }
    let _ = crlb::pair_position;
}

#[test]
#[ignore = "benchmark: cargo test --release --test estimate bench -- --ignored --nocapture"]
fn bench_throughput() {
    let n: usize = std::env::var("SUNCAL_BENCH_N").ok().and_then(|v| v.parse().ok()).unwrap_or(100_000);
    let engine = match std::env::var("SUNCAL_BENCH_GPU").as_deref() {
        Ok("1") => suncal::gpu::Gpu::new().map(Engine::Gpu).unwrap_or(Engine::Cpu),
        _ => Engine::Cpu,
    };
    suncal::bench::estimate::bench_estimate(n, &engine, &mut suncal::bench::Report::new(|l| eprintln!("{l}")));
}

#[test]
fn streamed_blocks_write_the_same_csv_as_one_block() {
    // Without --report the set is read, fitted and written a block at a time; block boundaries
    // (7 frames: 17 blocks, the last short) must not change a byte of the output.
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("set");
    std::fs::create_dir(&dir).unwrap();
    dataset(&dir, 120);
    let (one, many) = (tmp.path().join("one.csv"), tmp.path().join("many.csv"));
    run(&EstimateArgs { block_frames: 1000, ..args(&dir, &one) }).unwrap();
    run(&EstimateArgs { block_frames: 7, ..args(&dir, &many) }).unwrap();
    let (a, b) = (std::fs::read_to_string(&one).unwrap(), std::fs::read_to_string(&many).unwrap());
    assert_eq!(a, b);
    let ids: Vec<usize> = a.lines().skip(1).map(|l| l.split(',').next().unwrap().parse().unwrap()).collect();
    assert_eq!(ids, (0..120).collect::<Vec<_>>());
    let e = run(&EstimateArgs { block_frames: 0, ..args(&dir, &one) }).unwrap_err().to_string();
    assert!(e.contains("--block-frames"), "{e}");
}

/// Detections made once and matched with another sensor give what detecting afresh gives, bit
/// for bit, on every CPU path (NLSQ lanes and scalar twin, profile lanes and twin, centroid,
/// linear phase), with 3-peak frames and failures among the frames. The reuse is real (the
/// detections of other frames change the results) and guarded (detections under another
/// threshold rule are not used).
#[test]
fn detections_made_once_match_with_any_sensor() {
    use suncal::estimate::nlsq::CpuFit;
    use suncal::estimate::{estimate_frames_detected, Detections};
    let truth = gapped();
    let mut suns = field(240);
    suns.extend([sun_from_angles(80f64.to_radians(), 0.3), sun_from_angles(1.0, 0.7)]);
    let frames = rendered(&truth, &suns, true, 5);
    let px = truth.pixels as usize;
    // The sensor the frames are estimated with is not the one they were rendered with, nor the
    // one the detections were made with.
    let mut fitted = truth.clone();
    fitted.psi += 4e-3;
    fitted.gap_long = 20e-6;
    let rule = EstimateOptions::new(&Sensor::ss411(), Algorithm::Nlsq).detect;
    let dets = Detections::of(&frames, px, &rule);
    let n = suns.len();
    let reversed: Vec<f32> = (0..n).rev().flat_map(|i| frames[i * px..(i + 1) * px].to_vec()).collect();
    let others = Detections::of(&reversed, px, &rule);
    let mut strict = rule;
    strict.k_sigma = 3.0;
    let other_rule = Detections::of(&reversed, px, &strict);
    let runs = [
        (Algorithm::Nlsq, CpuFit::Lanes),
        (Algorithm::Nlsq, CpuFit::Scalar),
        (Algorithm::Profile, CpuFit::Lanes),
        (Algorithm::Profile, CpuFit::Scalar),
        (Algorithm::Centroid, CpuFit::Lanes),
        (Algorithm::LinearPhase, CpuFit::Lanes),
    ];
    for (alg, cpu) in runs {
        let mut o = opts(&fitted, alg, WidthModel::default(), true);
        (o.nlsq.cpu, o.profile.cpu) = (cpu, cpu);
        let fresh = estimate_frames(&fitted, &frames, &o, &Engine::Cpu).unwrap();
        let reused = estimate_frames_detected(&fitted, &frames, Some(&dets), &o, &Engine::Cpu).unwrap();
        assert_eq!(fresh, reused, "{alg:?} {cpu:?}");
        let ok = fresh.iter().filter(|e| e.status == Status::Ok).count();
        assert!(ok > n / 2 && ok < n, "{alg:?}: {ok} of {n} ok: the set needs fits and failures");
        let wrong = estimate_frames_detected(&fitted, &frames, Some(&others), &o, &Engine::Cpu).unwrap();
        assert_ne!(fresh, wrong, "{alg:?} {cpu:?}: the detections were not used");
        let guarded = estimate_frames_detected(&fitted, &frames, Some(&other_rule), &o, &Engine::Cpu).unwrap();
        assert_eq!(fresh, guarded, "{alg:?} {cpu:?}: detections under another rule were used");
    }
}
