//! Indirect inference (calibrate::bias) on rendered sets of a manufactured sensor: the corrected
//! parameters lie within their reported standard errors of the truth, over many noise seeds.

use suncal::calibrate::bias::{indirect_inference, BiasOptions, Measured};
use suncal::calibrate::params::parse_params;
use suncal::calibrate::{calibrate, CalState, Cost, Observation, SolverKind, Truth};
use suncal::engine::Engine;
use suncal::estimate::{estimate_frames, Algorithm, EstimateOptions, Status};
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::Sensor;

fn manufactured() -> Sensor {
    let mut s = Sensor::ss411();
    s.rho_x += 4e-5;
    s.rho_y -= 3e-5;
    s.h += 5e-5;
    s.n_glass = 1.495;
    s.gap_long = 30e-6;
    s
}

const PARAMS: &str = "rho_x,rho_y,h,n_glass,gap_long";

/// A set of the manufactured sensor (`n` annulus points, noise seed `seed`): frames and truths.
fn set(truth: &Sensor, n: usize, seed: u64, noisy: bool) -> (Vec<f32>, Vec<Truth>) {
    let pts = suncal::fieldpoints::annulus_points(n, 8, 60f64.to_radians()).unwrap();
    let suns: Vec<[f64; 3]> = pts.iter().map(|p| p.s0).collect();
    let r = Renderer::new(truth, RenderOptions { noise: noisy, ..RenderOptions::default() }, seed);
    let frames = r.render(&Engine::Cpu, 0, &suns).unwrap();
    let f: Vec<f32> = if noisy { frames.counts.iter().map(|&c| c as f32).collect() } else { frames.ideal };
    (f, suns.into_iter().map(Truth::Sun).collect())
}

/// The set's peaks estimated with `sensor`, as observations.
fn observe(truth: &Sensor, sensor: &Sensor, n: usize, seed: u64, noisy: bool) -> Vec<Observation> {
    let (f, truths) = set(truth, n, seed, noisy);
    let suns: Vec<[f64; 3]> = truths
        .iter()
        .map(|t| match t {
            Truth::Sun(s) => *s,
            _ => unreachable!(),
        })
        .collect();
    let mut o = EstimateOptions::new(sensor, Algorithm::Nlsq);
    o.noise.quantised = noisy;
    let est = estimate_frames(sensor, &f, &o, &Engine::Cpu).unwrap();
    est.iter()
        .zip(&suns)
        .enumerate()
        .filter(|(_, (e, _))| e.status == Status::Ok)
        .map(|(i, (e, s))| Observation { id: i as u64, m: e.m.unwrap(), truth: Truth::Sun(*s) })
        .collect()
}

/// Fit from the nominal sensor (two passes, as `suncal calibrate`), then correct; returns per
/// parameter (uncorrected error / its std error, corrected error / its std error).
fn run(seed: u64, n: usize, noisy: bool) -> Vec<(f64, f64)> {
    let truth = manufactured();
    let specs = parse_params(PARAMS).unwrap();
    let mut state = CalState::new(Sensor::ss411());
    let mut fit = None;
    for _ in 0..2 {
        let obs = observe(&truth, &state.sensor, n, seed, noisy);
        let r = calibrate(&state, &specs, &obs, Cost::SumSq, SolverKind::GaussNewton, false).unwrap();
        state = r.state.clone();
        fit = Some((r, obs));
    }
    let (r, _) = fit.unwrap();
    let (frames, truths) = set(&truth, n, seed, noisy);
    let m = Measured { frames: &frames, truths: &truths, quantised: noisy, detections: None };
    let c = indirect_inference(&r.state, &specs, m, &BiasOptions::new(Algorithm::Nlsq), &Engine::Cpu).unwrap();
    let want = CalState::new(truth);
    specs
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let t = want.get(p.name);
            ((r.state.get(p.name) - t) / r.std_errors[k], (c.state.get(p.name) - t) / c.std_errors[k])
        })
        .collect()
}

#[test]
fn noise_free_sets_are_corrected_onto_the_truth() {
    // Without noise the measured frames are the renderer's own at the truth: the fixed point is
    // the truth itself, while the plain fit carries the NLSQ bias (a Gaussian model of
    // flat-topped peaks) into the geometry.
    let truth = manufactured();
    let specs = parse_params(PARAMS).unwrap();
    let mut state = CalState::new(Sensor::ss411());
    for _ in 0..2 {
        let obs = observe(&truth, &state.sensor, 300, 1, false);
        state = calibrate(&state, &specs, &obs, Cost::SumSq, SolverKind::GaussNewton, false).unwrap().state;
    }
    let (frames, truths) = set(&truth, 300, 1, false);
    let m = Measured { frames: &frames, truths: &truths, quantised: false, detections: None };
    let c = indirect_inference(&state, &specs, m, &BiasOptions::new(Algorithm::Nlsq), &Engine::Cpu).unwrap();
    let want = CalState::new(truth);
    for p in &specs {
        let (before, after) =
            ((state.get(p.name) - want.get(p.name)).abs(), (c.state.get(p.name) - want.get(p.name)).abs());
        assert!(after < 0.02 * before, "{}: error {before:.3e} -> {after:.3e}", p.name);
    }
    assert!(
        c.noise_rms[0] < 0.01 * c.bias_rms[0],
        "noise-free residuals left: {:?} vs bias {:?}",
        c.noise_rms,
        c.bias_rms
    );
    // Matching the measured frames from detections made once gives the same correction, bit for
    // bit, as detecting them every round.
    let opts = suncal::estimate::EstimateOptions::new(&state.sensor, Algorithm::Nlsq);
    let dets = suncal::estimate::Detections::of(&frames, state.sensor.pixels as usize, &opts.detect);
    let m = Measured { detections: Some(&dets), ..m };
    let once = indirect_inference(&state, &specs, m, &BiasOptions::new(Algorithm::Nlsq), &Engine::Cpu).unwrap();
    for p in &specs {
        assert_eq!(once.state.get(p.name).to_bits(), c.state.get(p.name).to_bits(), "{}", p.name);
    }
    assert_eq!(once.std_errors, c.std_errors);
}

#[test]
fn corrected_standard_errors_cover_the_truth_over_twenty_seeds() {
    // 20 noise seeds x 5 parameters: at least 90% of the corrected estimates within 2 reported
    // standard errors of the truth (a normal gives 95%); the plain fit, whose bias is no noise,
    // covers far fewer (the test would catch a correction that did nothing).
    let runs: Vec<Vec<(f64, f64)>> = (1..=20).map(|seed| run(seed, 300, true)).collect();
    let all: Vec<(f64, f64)> = runs.into_iter().flatten().collect();
    let within =
        |f: &dyn Fn(&(f64, f64)) -> f64| all.iter().filter(|z| f(z).abs() <= 2.0).count() as f64 / all.len() as f64;
    let (plain, corrected) = (within(&|z| z.0), within(&|z| z.1));
    eprintln!("within 2 sigma: plain fit {:.0}%, corrected {:.0}%", 100.0 * plain, 100.0 * corrected);
    assert!(corrected >= 0.90, "corrected coverage {corrected}");
    assert!(plain < 0.5, "the plain fit covers {plain}: this set shows no bias to correct");
}
