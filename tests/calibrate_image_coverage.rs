//! Coverage of the image domain's standard errors (issue 12): 20 noise seeds of a manufactured
//! sensor, each fitted by the kernel path from an offset start; at least 90% of the parameter
//! estimates must lie within 2 reported standard errors of the truth (95.4% for a correct
//! Gaussian error; 90% leaves room for 80 draws: P(< 90% | 95.4%) ≈ 2%).

use suncal::calibrate::image::{calibrate_image_with, ImageMethod, ImageObservation};
use suncal::calibrate::params::parse_params;
use suncal::calibrate::{CalState, Observation, Truth};
use suncal::engine::Engine;
use suncal::fieldpoints::annulus_points;
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::Sensor;

fn manufactured() -> Sensor {
    let mut s = Sensor::ss411();
    s.rho_x = -5.65e-3;
    s.h = 4.06e-3;
    s.n_glass = 1.49;
    s.gap_long = 35e-6;
    s.gap_trans = 12e-6;
    s
}

/// Noisy frames of `truth` at `n` field points, detector noise seeded by `seed`.
fn observed(truth: &Sensor, n: usize, seed: u64) -> Vec<ImageObservation> {
    let pts = annulus_points(n, 5, 65f64.to_radians()).unwrap();
    let suns: Vec<[f64; 3]> = pts.iter().map(|p| p.s0).collect();
    let frames = Renderer::new(truth, RenderOptions::default(), seed).render_cpu(0, &suns);
    let px = truth.pixels as usize;
    pts.iter()
        .enumerate()
        .map(|(i, p)| ImageObservation {
            id: i as u64,
            truth: Truth::Sun(p.s0),
            frame: frames.counts[i * px..(i + 1) * px].iter().map(|&c| c as f32).collect(),
        })
        .collect()
}

#[test]
fn image_domain_standard_errors_cover_the_truth() {
    let truth = manufactured();
    let specs = parse_params("rho_x,rho_y,h,gap_long").unwrap();
    let want = CalState::new(truth.clone()).to_scaled(&specs);
    let mut start = truth.clone();
    start.rho_x += 4e-5;
    start.rho_y -= 3e-5;
    start.h -= 4e-5;
    start.gap_long = 0.0;
    let start = CalState::new(start);
    // Peak positions of the truth for the report's before/after angles (and its success test).
    let check: Vec<Observation> = annulus_points(100, 6, 60f64.to_radians())
        .unwrap()
        .iter()
        .filter_map(|p| {
            let m = truth.forward(p.s0).ok()?.positions();
            Some(Observation { id: p.id as u64, m, truth: Truth::Sun(p.s0) })
        })
        .collect();
    let (mut inside, mut total, mut worst) = (0, 0, 0.0f64);
    for seed in 0..20 {
        let obs = observed(&truth, 60, 100 + seed);
        let r = calibrate_image_with(&start, &specs, &obs, &check, &Engine::Cpu, ImageMethod::Kernel, false).unwrap();
        assert!(r.success, "seed {seed}: {}", r.message);
        let got = r.state.to_scaled(&specs);
        for k in 0..specs.len() {
            let z = (got[k] - want[k]) * specs[k].scale / r.std_errors[k];
            assert!(z.is_finite(), "seed {seed} {}: {z}", specs[k].name);
            worst = worst.max(z.abs());
            inside += usize::from(z.abs() < 2.0);
            total += 1;
        }
    }
    let frac = inside as f64 / total as f64;
    eprintln!("image domain: {inside}/{total} estimates within 2 se ({frac:.3}), largest |z| {worst:.2}");
    assert!(frac >= 0.9, "{inside}/{total} within 2 se, largest |z| {worst:.2}");
    // Not so wide that they cover everything by being loose: some estimate beyond 1 se.
    assert!(worst > 1.0, "largest |z| {worst:.2}: standard errors suspiciously wide");
}
