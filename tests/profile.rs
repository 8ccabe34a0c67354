//! The profile-matched estimator on the renderer's frames (the physical peak shape the thesis'
//! Gaussian does not have): angular bias on noise-free frames, mean error on noisy ones against
//! the Gaussian NLSQ and the centroid, efficiency against the bound for the rendered shape, and
//! its statuses. Numbers are printed (`--nocapture`) for docs/estimate.md.

use suncal::estimate::crlb::{configs, rendered_study};
use suncal::estimate::{estimate_frames, Algorithm, EstimateOptions, FrameEstimate, Status};
use suncal::fieldpoints::annulus_points;
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::Sensor;

fn field(n: usize, annuli: usize, deg: f64) -> Vec<[f64; 3]> {
    annulus_points(n, annuli, deg.to_radians()).unwrap().iter().map(|p| p.s0).collect()
}

/// The angle between two vectors, `atan2(|a×b|, a·b)`.
fn angle(a: [f64; 3], b: [f64; 3]) -> f64 {
    let c = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let cn = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
    cn.atan2(a[0] * b[0] + a[1] * b[1] + a[2] * b[2])
}

fn frames(sensor: &Sensor, suns: &[[f64; 3]], opts: RenderOptions, seed: u64) -> Vec<f32> {
    let f = Renderer::new(sensor, opts, seed).render_cpu(0, suns);
    if opts.noise {
        f.counts.iter().map(|&c| c as f32).collect()
    } else {
        f.ideal
    }
}

/// Mean and max angular error [rad] of the ok frames, and how many were ok.
fn errors(results: &[FrameEstimate], suns: &[[f64; 3]]) -> (f64, f64, usize) {
    let errs: Vec<f64> = results
        .iter()
        .zip(suns)
        .filter(|(r, _)| r.status == Status::Ok)
        .map(|(r, &s)| angle(r.s0.unwrap(), s))
        .collect();
    let mean = errs.iter().sum::<f64>() / errs.len().max(1) as f64;
    (mean, errs.iter().copied().fold(0.0, f64::max), errs.len())
}

fn run(sensor: &Sensor, alg: Algorithm, data: &[f32]) -> Vec<FrameEstimate> {
    let mut o = EstimateOptions::new(sensor, alg);
    o.noise.quantised = false;
    estimate_frames(sensor, data, &o, &suncal::engine::Engine::Cpu).unwrap()
}

/// Noise-free frames: monochromatic optics alone (slit, glass, pixel areas, sun disc: the
/// geometric model's physics), then with BK7 dispersion, then with the detector's fixed
/// patterns, ghost and stray light. The Gaussian's shape bias goes; on the first the profile
/// fit is within 0.02 mrad. Dispersion adds a bias of its own that no symmetric profile
/// removes: the band-mean index is `n_glass`, but the refracted position is not linear in
/// the index, so the light's mean position sits off the geometric one by a growing amount
/// off the boresight (docs/estimate.md).
#[test]
fn noise_free_rendered_frames_are_unbiased() {
    let mono = Sensor {
        source: suncal::sensor::Source { dispersion: "none".into(), ..Sensor::ss411().source },
        ..Sensor::ss411()
    };
    let suns = field(400, 8, 60.0);
    for (label, sensor, optics_only) in [
        ("monochromatic optics", mono, true),
        ("BK7 optics", Sensor::ss411(), true),
        ("full detector", Sensor::ss411(), false),
    ] {
        let data = frames(&sensor, &suns, RenderOptions { noise: false, optics_only, sample_scale: 1 }, 3);
        let mut means = vec![];
        for alg in Algorithm::ALL {
            let (mean, max, ok) = errors(&run(&sensor, alg, &data), &suns);
            eprintln!(
                "noise-free ({label}) {:<13} ok {ok}/{}  mean {:.4} mrad  max {:.4} mrad",
                alg.name(),
                suns.len(),
                mean * 1e3,
                max * 1e3
            );
            means.push((alg, mean, ok));
        }
        let get = |a: Algorithm| means.iter().find(|m| m.0 == a).unwrap();
        let (_, profile, ok) = *get(Algorithm::Profile);
        let (_, nlsq, nlsq_ok) = *get(Algorithm::Nlsq);
        assert!(ok >= nlsq_ok, "{label}: profile ok {ok} against NLSQ {nlsq_ok}");
        if label == "monochromatic optics" {
            assert!(profile < 0.02e-3, "profile mean bias {profile} rad");
        }
        // The detector's fixed patterns (1% PRNU, 10% DSNU) bias every estimator alike; the
        // shape bias the profile removes is the rest.
        let factor = if optics_only { 0.5 } else { 1.0 };
        assert!(profile < factor * nlsq, "{label}: profile {profile} against NLSQ {nlsq}");
    }
}

/// Noisy frames at the default signal: the profile fit's mean error is at least 10% below the
/// Gaussian NLSQ's.
#[test]
fn noisy_rendered_frames_beat_the_gaussian() {
    let sensor = Sensor::ss411();
    let suns = field(400, 8, 60.0);
    let data = frames(&sensor, &suns, RenderOptions::default(), 11);
    let mut means = vec![];
    for alg in Algorithm::ALL {
        let mut o = EstimateOptions::new(&sensor, alg);
        o.noise.quantised = true;
        let r = estimate_frames(&sensor, &data, &o, &suncal::engine::Engine::Cpu).unwrap();
        let (mean, max, ok) = errors(&r, &suns);
        eprintln!(
            "noisy {:<13} ok {ok}/{}  mean {:.4} mrad  max {:.4} mrad",
            alg.name(),
            suns.len(),
            mean * 1e3,
            max * 1e3
        );
        means.push((alg, mean));
    }
    let get = |a: Algorithm| means.iter().find(|m| m.0 == a).unwrap().1;
    assert!(get(Algorithm::Profile) < 0.9 * get(Algorithm::Nlsq), "{means:?}");
    assert!(get(Algorithm::Profile) < get(Algorithm::Centroid), "{means:?}");
}

/// Against the Cramér–Rao bound of the rendered shape (Fisher information of the noise-free
/// render), over repeated noisy renders of the same points.
#[test]
fn profile_is_efficient_against_the_rendered_bound() {
    let sensor = Sensor::ss411();
    let suns = field(60, 4, 60.0);
    let study = rendered_study(&sensor, &suns, 8, 5, &configs(&sensor, &Algorithm::ALL));
    for row in &study.physical {
        eprintln!("{}", row.line());
    }
    let profile = study.physical.iter().find(|r| r.label == "profile").unwrap();
    let nlsq = study.physical.iter().find(|r| r.label == "nlsq").unwrap();
    assert!(profile.efficiency < nlsq.efficiency, "{profile:?} {nlsq:?}");
}

/// Statuses on rendered frames: merged (three-peak) frames are fitted on the partners of the
/// merged pair and stay accurate; a fit out of iterations is `diverged`, never `ok`.
#[test]
fn merged_peaks_and_divergence() {
    let mono = Sensor {
        source: suncal::sensor::Source { dispersion: "none".into(), ..Sensor::ss411().source },
        ..Sensor::ss411()
    };
    let suns = field(400, 8, 60.0);
    let data = frames(&mono, &suns, RenderOptions { noise: false, optics_only: true, sample_scale: 1 }, 3);
    let r = run(&mono, Algorithm::Profile, &data);
    let three: Vec<usize> = (0..r.len()).filter(|&i| r[i].peaks == 3).collect();
    assert!(three.len() > 20, "{} three-peak frames", three.len());
    let worst = three
        .iter()
        .map(|&i| {
            assert_eq!(r[i].status, Status::Ok, "frame {i}");
            angle(r[i].s0.unwrap(), suns[i])
        })
        .fold(0.0, f64::max);
    eprintln!("{} three-peak frames, worst error {:.4} mrad", three.len(), worst * 1e3);
    assert!(worst < 0.05e-3, "worst three-peak error {worst}");
    let mut o = EstimateOptions::new(&mono, Algorithm::Profile);
    o.profile.max_iter = 1;
    let capped = estimate_frames(&mono, &data, &o, &suncal::engine::Engine::Cpu).unwrap();
    assert!(capped.iter().all(|e| e.status == Status::Diverged), "a capped fit is never ok");
}

/// Against the signal level: noisy renders at 5–40 ke- a fully lit pixel; the profile fit's
/// mean error stays below NLSQ's and the centroid's at every level.
#[test]
fn profile_leads_at_every_signal_level() {
    let suns = field(240, 6, 60.0);
    for signal in [5e3, 10e3, 20e3, 40e3] {
        let mut sensor = Sensor::ss411();
        sensor.detector.signal_e = signal;
        let data = frames(&sensor, &suns, RenderOptions::default(), 17);
        let mut line = format!("signal {signal:>6} e-:");
        let mut means = vec![];
        for alg in Algorithm::ALL {
            let mut o = EstimateOptions::new(&sensor, alg);
            o.noise.quantised = true;
            let (mean, _, ok) =
                errors(&estimate_frames(&sensor, &data, &o, &suncal::engine::Engine::Cpu).unwrap(), &suns);
            line += &format!("  {} {:.4} mrad ({ok} ok)", alg.name(), mean * 1e3);
            means.push((alg, mean));
        }
        eprintln!("{line}");
        let get = |a: Algorithm| means.iter().find(|m| m.0 == a).unwrap().1;
        assert!(
            get(Algorithm::Profile) < get(Algorithm::Nlsq) && get(Algorithm::Profile) < get(Algorithm::Centroid),
            "{line}"
        );
    }
}
