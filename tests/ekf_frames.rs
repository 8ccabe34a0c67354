//! The EKF fed by rendered frames (issue 15): the noise characterisation against closed forms
//! and a second estimator, the frames' readings against the geometric model, the frame-fed
//! filter against the geometry-fed one on the same truths, and the command line.

use rand::rngs::StdRng;
use rand::SeedableRng;
use suncal::cli::ekf::{run, EkfArgs};
use suncal::ekf::dynamics::{sun, Vec3};
use suncal::ekf::frames::{
    monte_carlo_frames, repeat_directions, sigma_against_truth, sigma_from_pairs, FrameSensor, FrameSigma,
};
use suncal::ekf::observe::RelModel;
use suncal::ekf::sensors::{mismatch_error, random_tilt, Mismatch, SensorModel};
use suncal::ekf::study::{summarize, FilterSettings, Scenario};
use suncal::engine::{Backend, Engine};
use suncal::estimate::Algorithm;
use suncal::sensor::geometry::{angle_between, sun_from_angles};
use suncal::Sensor;

fn v(s: [f64; 3]) -> Vec3 {
    Vec3::new(s[0], s[1], s[2])
}

fn ang(a: &Vec3, b: &Vec3) -> f64 {
    angle_between([a.x, a.y, a.z], [b.x, b.y, b.z])
}

#[test]
fn sigma_estimators_recover_the_eq_5_35_sigma() {
    // Closed form: with θ ~ N(0, σ²) about a random axis, E[δ²] = 2σ² between two readings and
    // E[angle²] = σ² against the truth. 20000 draws: the estimates' relative sd is below 1 %.
    let sigma = 1e-4;
    let mut rng = StdRng::seed_from_u64(3);
    let (mut pairs, mut truth) = (Vec::new(), Vec::new());
    for i in 0..20_000 {
        let s = v(sun_from_angles(0.6 * (i % 97) as f64 / 97.0, i as f64));
        let (a, b) = (random_tilt(&s, sigma, &mut rng), random_tilt(&s, sigma, &mut rng));
        pairs.push((a, b));
        truth.push((a, s));
    }
    let (p, t) = (sigma_from_pairs(&pairs), sigma_against_truth(&truth));
    assert!((p / sigma - 1.0).abs() < 0.03, "pairs {p:e}");
    assert!((t / sigma - 1.0).abs() < 0.03, "truth {t:e}");
}

/// The sensor makes frames of itself and believes itself: no file mismatch.
fn calibrated(algorithm: Algorithm) -> FrameSensor {
    let s = Sensor::ss411();
    FrameSensor::new(&s, &s, algorithm, 11).unwrap()
}

#[test]
fn repeatability_matches_the_scatter_about_the_mean() {
    // A second estimator of the same noise: 200 frames of each of four directions, scatter about
    // their mean direction (mean |z - z̄|² = σ² (n-1)/n per direction) against the pair formula.
    let fs = calibrated(Algorithm::Nlsq);
    let dirs: Vec<Vec3> =
        [(0.2, 0.3), (0.5, 1.9), (0.35, -2.2), (0.1, 4.0)].map(|(z, a)| v(sun_from_angles(z, a))).into();
    let n = 200;
    let mut scatter2 = 0.0;
    let mut pairs = Vec::new();
    for (j, d) in dirs.iter().enumerate() {
        let r = fs.read(&Engine::Cpu, (j * n) as u32, &vec![*d; n]).unwrap();
        let z: Vec<Vec3> = r.z.iter().map(|z| z.expect("every frame reads")).collect();
        let mean = z.iter().fold(Vec3::zeros(), |a, b| a + b).normalize();
        scatter2 += z.iter().map(|zi| ang(zi, &mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        pairs.extend(z.chunks(2).map(|p| (p[0], p[1])));
    }
    let scatter = (scatter2 / dirs.len() as f64).sqrt();
    let p = sigma_from_pairs(&pairs);
    // 400 pairs: the pair estimate's relative sd is about 1/sqrt(2·400·2) ≈ 2.5 %.
    assert!((p / scatter - 1.0).abs() < 0.12, "pairs {p:e} scatter {scatter:e}");
    // The image-to-image noise of the default sensor is a few µrad to 0.2 mrad, not zero.
    assert!(p > 5e-6 && p < 2e-4, "{p:e}");
}

#[test]
fn frame_readings_follow_the_geometric_mismatch() {
    // A true sensor whose glass is thicker and of lower index than the file says: the frames
    // carry the mismatch (mrad at 30°), which the geometric model predicts from the two files
    // alone (`nominal.inverse(truth.forward(s))`). Agreement to the estimator's own error pins
    // the frames' conventions (axes, signs, body = sensor frame); a swapped axis or sign would
    // miss by the bias itself. (No chip-gap mismatch here: the estimators tie each family's two
    // peaks by the file's chip offset, so a wrong gap is shared between the peaks of a frame in a
    // way a point model of the peaks cannot follow: docs/ekf.md.)
    let mut truth = Sensor::ss411();
    truth.n_glass = 1.49;
    truth.h += 40e-6;
    let nominal = Sensor::ss411();
    let fs = FrameSensor::new(&truth, &nominal, Algorithm::Profile, 5).unwrap();
    let scn = Scenario { duration: 20.0, ..Scenario::default() };
    let dirs = repeat_directions(&scn, &fs.geometry_model(0.0), 1, 100);
    let r = fs.read(&Engine::Cpu, 0, &dirs).unwrap();
    let (mut bias, mut miss) = (0.0f64, Vec::new());
    for (d, z) in dirs.iter().zip(&r.z) {
        let z = z.expect("every frame reads");
        let g = (d + mismatch_error(&truth, &nominal, d).expect("in view")).normalize();
        bias = bias.max(ang(&g, d));
        miss.push(ang(&z, &g));
    }
    let worst = miss.iter().copied().fold(0.0, f64::max);
    let mean = miss.iter().sum::<f64>() / miss.len() as f64;
    eprintln!("frames against the geometric mismatch: mean {mean:e}, largest {worst:e} rad (bias up to {bias:e})");
    assert!(bias > 1e-3, "the mismatch is large: {bias:e}");
    // The profile fit's noisy error at the default signal is about 0.1 mrad mean (docs/estimate.md).
    assert!(mean < 2e-4 && worst < 6e-4, "frames against the mismatch: {mean:e} {worst:e} (bias {bias:e})");
}

fn short() -> Scenario {
    Scenario { duration: 40.0, settle: 15.0, ..Scenario::default() }
}

#[test]
fn frame_fed_filter_beside_the_geometry_fed_one() {
    // A calibrated sensor (truth = file): the geometric model has no bias, the frames keep the
    // estimator's error on real peaks and the fixed pattern, which repeat at one direction. So the
    // frame-fed filter is worse, and with the repeatability sigma far overconfident; the accuracy
    // sigma restores the NIS but not the NEES, because the fixed errors are correlated in time.
    let scn = short();
    let fsens = calibrated(Algorithm::Nlsq);
    let dirs = repeat_directions(&scn, &fsens.geometry_model(0.0), 2, 128);
    let noise = fsens.characterise(&Engine::Cpu, &dirs, 1_000_000).unwrap();
    assert!(noise.accuracy > 2.0 * noise.repeatability, "{noise:?}");
    let fs = FilterSettings { rel_model: RelModel::Exact, ..FilterSettings::default() };
    let runs = 3;
    let mut by_sigma = Vec::new();
    for which in [FrameSigma::Repeatability, FrameSigma::Accuracy] {
        let geometry = fsens.geometry_model(noise.sigma(which));
        let ff = monte_carlo_frames(&scn, &geometry, &fsens, &Engine::Cpu, &fs, &[false], runs, 2, &|| {}).unwrap();
        assert_eq!(ff.frames_rendered, runs * scn.samples());
        assert_eq!(ff.readings_frames.missing, 0, "{:?}", ff.failures);
        // The readings' rms against truth is the accuracy sigma (same sensor, same trajectory).
        assert!((ff.readings_frames.rms / noise.accuracy - 1.0).abs() < 0.25, "{:?} {noise:?}", ff.readings_frames);
        let (g, f) = (summarize(&scn, &ff.geometry[0], None), summarize(&scn, &ff.frames[0], None));
        assert!(f.mean_error < 1e-4, "the frame-fed filter converges: {}", f.mean_error);
        if which == FrameSigma::Repeatability {
            // The geometric twin sees only the repeatable noise; the frames add their fixed errors.
            assert!(f.mean_error > 2.0 * g.mean_error, "{} {}", f.mean_error, g.mean_error);
        }
        // Same truths: the geometry-fed filter with its own consistent noise model is consistent.
        assert!(g.nees_mean > 2.0 && g.nees_mean < 10.0, "{}", g.nees_mean);
        by_sigma.push(f);
    }
    let (rep, acc) = (&by_sigma[0], &by_sigma[1]);
    assert!(rep.nis_mean > 5.0, "repeatability sigma: NIS {}", rep.nis_mean);
    assert!(acc.nis_mean < 3.0, "accuracy sigma: NIS {}", acc.nis_mean);
    assert!(acc.nees_mean < rep.nees_mean, "{} {}", acc.nees_mean, rep.nees_mean);
}

#[test]
fn frame_fed_trajectory_truths_are_the_geometry_fed_ones() {
    // Common random numbers: both filters see the same true states, so their difference is the
    // measurements alone. A frame sensor that reads nothing (sun beyond its view) is refused.
    let scn = Scenario { duration: 5.0, settle: 1.0, ..Scenario::default() };
    let fsens = calibrated(Algorithm::Centroid);
    let geometry = fsens.geometry_model(1e-4);
    let ff =
        monte_carlo_frames(&scn, &geometry, &fsens, &Engine::Cpu, &FilterSettings::default(), &[false], 2, 9, &|| {})
            .unwrap();
    for (a, b) in ff.geometry[0].trace.iter().zip(&ff.frames[0].trace) {
        assert_eq!(a.truth, b.truth);
        assert!((sun(&a.truth).norm() - 1.0).abs() < 1e-12);
    }
    let away = Scenario { sun0: v(sun_from_angles(80f64.to_radians(), 0.0)), ..scn };
    let dirs = repeat_directions(&away, &SensorModel::generic(), 1, 32);
    let e = fsens.characterise(&Engine::Cpu, &dirs, 0).unwrap_err().to_string();
    assert!(e.contains("usable frame pairs"), "{e}");
}

fn args(out: &std::path::Path) -> EkfArgs {
    EkfArgs {
        sensor: Some("ss411".into()),
        nominal: None,
        relative: false,
        dt: 0.1,
        duration: 8.0,
        runs: 2,
        seed: 1,
        out: out.to_path_buf(),
        cases: false,
        settle: 2.0,
        sigma_deg: None,
        q: 1e-14,
        truth_q: 0.0,
        r_scale: 1.0,
        rel_model: RelModel::Exact,
        cross_cov: false,
        sun_zeta_deg: 30.0,
        bias_scale: 1.0,
        sweep_runs: 1,
        no_sweep: false,
        frames: true,
        frame_sigma: FrameSigma::Repeatability,
        algorithm: Algorithm::Nlsq,
        backend: Backend::Cpu,
    }
}

#[test]
fn cli_frames_writes_both_feeds() {
    let dir = tempfile::tempdir().unwrap();
    run(&EkfArgs { relative: true, ..args(dir.path()) }, true).unwrap();
    for f in [
        "summary.json",
        "steps_frames_relative.csv",
        "steps_geometry_relative.csv",
        "err_frames_relative.png",
        "err_geometry_relative.png",
        "err_frames_vs_geometry.png",
        "relx_frames.png",
        "bias_map.csv",
    ] {
        assert!(dir.path().join(f).is_file(), "{f} missing");
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap()).unwrap();
    let ff = &v["frame_feed"];
    assert_eq!(ff["frames_rendered"], 2 * 81);
    assert_eq!(ff["sigma_source"], "repeatability");
    let rep = ff["characterisation"]["repeatability_sigma_deg"].as_f64().unwrap();
    assert_eq!(ff["filter_sigma_deg"].as_f64().unwrap(), rep);
    for feed in ["frames", "geometry"] {
        assert!(v["cases"][feed]["relative"]["mean_error"].as_f64().unwrap() > 0.0, "{feed}");
        assert_eq!(
            v["readings"][feed]["count"].as_u64().unwrap() + v["readings"][feed]["missing"].as_u64().unwrap(),
            162
        );
    }
    assert!(v["frames_minus_geometry"]["mean"].as_f64().unwrap().is_finite());
}

#[test]
fn cli_frames_rejects_what_makes_no_frames() {
    let dir = tempfile::tempdir().unwrap();
    let base = args(dir.path());
    for (a, want) in [
        (EkfArgs { sensor: Some("generic".into()), ..base.clone() }, "--frames"),
        (EkfArgs { sensor: Some("map.csv".into()), ..base.clone() }, "--frames"),
        (EkfArgs { cases: true, ..base.clone() }, "--cases"),
        (EkfArgs { bias_scale: 0.5, ..base.clone() }, "--bias-scale"),
        (EkfArgs { sensor: Some("/nonexistent/t.toml".into()), ..base.clone() }, "/nonexistent/t.toml"),
        (EkfArgs { nominal: Some("/nonexistent/n.toml".into()), ..base.clone() }, "/nonexistent/n.toml"),
    ] {
        let e = format!("{:#}", run(&a, true).unwrap_err());
        assert!(e.contains(want) && !e.contains('\n'), "{want}: {e}");
    }
}

#[test]
fn frame_readings_on_the_gpu_match_the_cpu_twins() {
    // The frame feed on the GPU path (render and NLSQ/profile stages) against the CPU twins:
    // the same frames (counts are bit-identical or one count off at a rounding edge), the same
    // readings to f32 precision of the fits. Skips without an adapter unless SUNCAL_REQUIRE_GPU=1.
    let Some(gpu) = suncal::gpu::gpu_or_skip("ekf_frames frame_readings_on_the_gpu_match_the_cpu_twins") else {
        return;
    };
    let gpu = Engine::Gpu(gpu);
    let scn = Scenario { duration: 30.0, ..Scenario::default() };
    for algorithm in [Algorithm::Nlsq, Algorithm::Profile] {
        let fs = FrameSensor::new(&Mismatch::default().truth(), &Sensor::ss411(), algorithm, 3).unwrap();
        let dirs = repeat_directions(&scn, &fs.geometry_model(0.0), 1, 100);
        let (c, g) = (fs.read(&Engine::Cpu, 0, &dirs).unwrap(), fs.read(&gpu, 0, &dirs).unwrap());
        let (mut both, mut worst) = (0, 0.0f64);
        for (a, b) in c.z.iter().zip(&g.z) {
            if let (Some(a), Some(b)) = (a, b) {
                both += 1;
                worst = worst.max(ang(a, b));
            }
        }
        eprintln!("{algorithm:?}: {both} of {} read on both, largest difference {worst:e} rad", dirs.len());
        assert!(both >= 98, "{algorithm:?}: {both}");
        // The fits' parity tolerance, 1e-4 px on a 63.5 µm pixel over 4 mm of glass, is ~1.6e-6 rad
        // (lavapipe measured 2e-8 NLSQ, 6e-8 profile).
        assert!(worst < 1.6e-6, "{algorithm:?}: {worst:e}");
    }
}
