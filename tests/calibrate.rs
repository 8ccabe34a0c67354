//! Vector-domain calibration recovers known parameters from synthetic peak sets.

use suncal::calibrate::params::parse_params;
use suncal::calibrate::solve::{minimise, SolveOptions};
use suncal::calibrate::{calibrate, CalState, Cost, Observation, SolverKind, Truth};
use suncal::fieldpoints::annulus_points;
use suncal::mounting::{ideal_command, LabMounting};
use suncal::Sensor;

fn truth_sensor() -> Sensor {
    let mut s = Sensor::ss411();
    s.rho_x = -5.65e-3;
    s.rho_y = -5.74e-3;
    s.phi = 0.004;
    s.psi = 0.79;
    s.h = 4.06e-3;
    s.n_glass = 1.49;
    s.gap_long = 35e-6;
    s.gap_trans = 12e-6;
    s
}

/// Noise-free peak positions of `truth` for 400 annulus points, as sun-vector observations.
fn sun_observations(truth: &Sensor) -> Vec<Observation> {
    annulus_points(400, 10, 68f64.to_radians())
        .unwrap()
        .iter()
        .filter_map(|p| {
            let m = truth.forward(truth.boresight.apply(p.s0)).ok()?.positions();
            Some(Observation { id: p.id as u64, m, truth: Truth::Sun(p.s0) })
        })
        .collect()
}

const GEOMETRY: &str = "rho_x,rho_y,phi,psi,h,n_glass,gap_long,gap_trans";

#[test]
fn gauss_newton_recovers_geometry_gaps_and_boresight() {
    let mut truth = truth_sensor();
    truth.boresight.rx = 2e-3;
    truth.boresight.ry = -1e-3;
    let obs = sun_observations(&truth);
    let specs = parse_params(&format!("{GEOMETRY},rx,ry")).unwrap();
    let start = CalState::new(Sensor::ss411());
    let r = calibrate(&start, &specs, &obs, Cost::SumSq, SolverKind::GaussNewton, false).unwrap();
    assert!(r.before.mean > 1e-3, "start is not wrong enough: {:?}", r.before);
    assert!(r.after.max < 1e-9, "residual error {:?}", r.after);
    let want = CalState::new(truth.clone());
    for p in &specs {
        let (got, exp) = (r.state.get(p.name), want.get(p.name));
        assert!((got - exp).abs() < 1e-6 * p.scale.max(1e-3) + 1e-4 * p.scale, "{}: {got} vs {exp}", p.name);
    }
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);
}

#[test]
fn nelder_mead_minimises_the_sum_of_angles() {
    let truth = truth_sensor();
    let obs = sun_observations(&truth);
    let specs = parse_params("rho_x,rho_y,h,gap_long").unwrap();
    let mut start_sensor = truth.clone();
    start_sensor.rho_x += 1e-4;
    start_sensor.rho_y -= 1e-4;
    start_sensor.h += 5e-5;
    start_sensor.gap_long = 0.0;
    let start = CalState::new(start_sensor);
    let r = calibrate(&start, &specs, &obs, Cost::Sum, SolverKind::NelderMead, false).unwrap();
    assert!(r.after.mean < 1e-3 * r.before.mean, "{:?} -> {:?}", r.before, r.after);
    assert!((r.state.sensor.gap_long - truth.gap_long).abs() < 1e-7, "{}", r.state.sensor.gap_long);
}

/// The seed of a re-fit (the solver without the statistics) is the full fit's minimum, bit for
/// bit, on both solvers; its counts are the fit's less the statistics' 1 + 2p residual evaluations.
#[test]
fn a_seed_pass_is_the_fits_minimum_without_its_statistics() {
    let truth = truth_sensor();
    let obs = sun_observations(&truth);
    let specs = parse_params("rho_x,rho_y,h,psi").unwrap();
    let mut start_sensor = truth.clone();
    start_sensor.rho_x += 1e-4;
    start_sensor.h -= 5e-5;
    start_sensor.psi += 2e-3;
    let start = CalState::new(start_sensor);
    for (cost, solver) in [(Cost::Sum, SolverKind::NelderMead), (Cost::SumSq, SolverKind::GaussNewton)] {
        let full = calibrate(&start, &specs, &obs, cost, solver, false).unwrap();
        let seed = minimise(&start, &specs, &obs, &SolveOptions::new(cost, solver)).unwrap();
        for p in &specs {
            assert_eq!(seed.state.get(p.name).to_bits(), full.state.get(p.name).to_bits(), "{solver:?} {}", p.name);
        }
        assert_ne!(seed.state.get("h").to_bits(), start.get("h").to_bits(), "{solver:?}: the seed did not move");
        assert_eq!(seed.iterations, full.iterations, "{solver:?}");
        assert_eq!(seed.evaluations.nfev, full.evaluations.nfev, "{solver:?}");
        assert_eq!(seed.evaluations.njev, full.evaluations.njev, "{solver:?}");
        let statistics = 1 + 2 * specs.len() as u64;
        assert_eq!(seed.evaluations.model_evaluations + statistics, full.evaluations.model_evaluations, "{solver:?}");
    }
}

#[test]
fn lab_mounting_is_recovered_from_platform_commands() {
    let mut truth = truth_sensor();
    truth.mounting = LabMounting { eta1: 3e-3, eta2: -2e-3, r1_y: 4e-3, r1_z: -3e-3, r2: [0.0, 0.0, 0.0] };
    let obs: Vec<Observation> = annulus_points(400, 10, 68f64.to_radians())
        .unwrap()
        .iter()
        .filter_map(|p| {
            let cmd = ideal_command(p.s0);
            let m = truth.forward(truth.mounting.sun_vector(cmd)).ok()?.positions();
            Some(Observation { id: p.id as u64, m, truth: Truth::Platform(cmd) })
        })
        .collect();
    let specs = parse_params(&format!("{GEOMETRY},tip_tilt,r1")).unwrap();
    let r =
        calibrate(&CalState::new(Sensor::ss411()), &specs, &obs, Cost::SumSq, SolverKind::GaussNewton, false).unwrap();
    assert!(r.after.max < 1e-8, "{:?}", r.after);
    assert!((r.state.sensor.mounting.eta1 - 3e-3).abs() < 1e-8);
    assert!((r.state.sensor.mounting.r1_z + 3e-3).abs() < 1e-8);
}

#[test]
fn standard_errors_scale_with_measurement_noise() {
    // Peak noise of 0.01 px: the standard errors must match the scatter of repeated calibrations.
    use rand::{Rng, SeedableRng};
    let truth = truth_sensor();
    let clean = sun_observations(&truth);
    let specs = parse_params("rho_x,h").unwrap();
    let mut estimates = Vec::new();
    let mut reported = Vec::new();
    for seed in 0..12 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let obs: Vec<Observation> = clean
            .iter()
            .map(|o| {
                let mut o = *o;
                for m in &mut o.m {
                    let z: f64 = rng.sample(rand_distr::StandardNormal);
                    *m += 0.01 * z;
                }
                o
            })
            .collect();
        let r = calibrate(&CalState::new(truth.clone()), &specs, &obs, Cost::SumSq, SolverKind::GaussNewton, false)
            .unwrap();
        estimates.push(r.state.sensor.h);
        reported.push(r.std_errors[1]);
    }
    let mean = estimates.iter().sum::<f64>() / 12.0;
    let sd = (estimates.iter().map(|h| (h - mean).powi(2)).sum::<f64>() / 11.0).sqrt();
    let se = reported.iter().sum::<f64>() / 12.0;
    // 12 samples: the sample sd is within a factor of ~1.6 of the truth with high probability.
    assert!(sd / se > 0.5 && sd / se < 1.8, "scatter {sd:e} vs reported {se:e}");
}

#[test]
fn phi_and_a_boresight_roll_are_one_rotation() {
    // Both turn the sensor about +z: a set of sun vectors cannot tell them apart.
    let obs = sun_observations(&truth_sensor());
    let specs = parse_params("rho_x,phi,rz").unwrap();
    let r =
        calibrate(&CalState::new(Sensor::ss411()), &specs, &obs, Cost::SumSq, SolverKind::NelderMead, false).unwrap();
    let w = r.warnings.join("; ");
    assert!(w.contains("phi") && w.contains("boresight.rz"), "{w}");
}

#[test]
fn unidentifiable_parameters_are_named() {
    let truth = truth_sensor();
    let obs = sun_observations(&truth);
    // The inverse model uses only each pair's mean: the slit spacing d_x never enters it.
    let specs = parse_params("rho_x,d_x").unwrap();
    let r = calibrate(&CalState::new(truth), &specs, &obs, Cost::SumSq, SolverKind::NelderMead, false).unwrap();
    assert!(r.warnings.iter().any(|w| w.contains("`d_x`")), "{:?}", r.warnings);
}

#[test]
fn image_domain_recovers_geometry_from_noisy_frames() {
    use suncal::calibrate::image::{calibrate_image, ImageObservation};
    use suncal::render::run::Renderer;
    use suncal::render::RenderOptions;
    let truth = truth_sensor();
    let pts = annulus_points(120, 5, 65f64.to_radians()).unwrap();
    let suns: Vec<[f64; 3]> = pts.iter().map(|p| p.s0).collect();
    let frames = Renderer::new(&truth, RenderOptions::default(), 21).render_cpu(0, &suns);
    let px = truth.pixels as usize;
    let obs: Vec<ImageObservation> = pts
        .iter()
        .enumerate()
        .map(|(i, p)| ImageObservation {
            id: i as u64,
            truth: Truth::Sun(p.s0),
            frame: frames.counts[i * px..(i + 1) * px].iter().map(|&c| c as f32).collect(),
        })
        .collect();
    let check = sun_observations(&truth);
    let specs = parse_params("rho_x,rho_y,h,gap_long").unwrap();
    let mut start = truth.clone();
    start.rho_x += 5e-5;
    start.h -= 4e-5;
    start.gap_long = 0.0;
    let r = calibrate_image(&CalState::new(start), &specs, &obs, &check, &suncal::engine::Engine::Cpu, false).unwrap();
    let s = &r.state.sensor;
    // Shot and read noise leave a scatter of the order of the reported standard errors.
    for (k, (got, want)) in
        [(s.rho_x, truth.rho_x), (s.rho_y, truth.rho_y), (s.h, truth.h), (s.gap_long, truth.gap_long)]
            .iter()
            .enumerate()
    {
        assert!(
            (got - want).abs() < 5.0 * r.std_errors[k] + 1e-9,
            "{}: {got} vs {want} (se {})",
            specs[k].name,
            r.std_errors[k]
        );
    }
    assert!(r.after.mean < 0.05 * r.before.mean, "{:?} -> {:?}", r.before, r.after);
}
