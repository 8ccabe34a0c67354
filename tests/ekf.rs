//! Rate-sensing EKF (thesis chapter 5): each numerical routine against an independent check.

use nalgebra::Rotation3;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use suncal::cli::ekf::{run as run_cli, EkfArgs};

fn run(a: &EkfArgs) -> anyhow::Result<()> {
    run_cli(a, true)
}
use suncal::ekf::dynamics::{
    derivative, exact_axisymmetric, propagate, rates, state, steps_for, sun, RigidBody, State, Vec3,
};
use suncal::ekf::observe::{
    measured_relative, predict_relative, relative_noise, stacked_observation, sun_observation, RelModel, RelSetup,
};
use suncal::ekf::sensors::{fov_coords, mismatch_error, random_tilt, BiasMap, SensorModel};
use suncal::ekf::study::{chi2_mean_bounds, monte_carlo, summarize, FilterSettings, Scenario};
use suncal::Sensor;

fn w0() -> Vec3 {
    Vec3::new(0.0471, -0.0337, 0.7105)
}

fn sun30() -> Vec3 {
    Vec3::new(0.5, 0.0, 0.75f64.sqrt())
}

// ---------------------------------------------------------------- dynamics

#[test]
fn rk4_matches_the_exact_axisymmetric_solution() {
    // Eq 5.40–5.43 for w and the closed-form attitude for s, over 100 s (about 11 spin periods).
    let body = RigidBody::thesis();
    let mut x = state(&w0(), &sun30());
    let (dt, turn) = (0.1, 0.0025);
    for k in 1..=1000 {
        x = propagate(&body, &x, &Vec3::zeros(), dt, steps_for(&rates(&x), dt, turn));
        if k % 100 == 0 {
            let (w, s) = exact_axisymmetric(&body, &w0(), &sun30(), k as f64 * dt).unwrap();
            // RK4 truncation grows linearly, ~1e-14 rad/s per second here (16x less at half the step).
            assert!((rates(&x) - w).norm() < 2e-12, "t = {}: w error {:e}", k as f64 * dt, (rates(&x) - w).norm());
            assert!((sun(&x) - s).norm() < 2e-11, "t = {}: s error {:e}", k as f64 * dt, (sun(&x) - s).norm());
        }
    }
}

#[test]
fn exact_solution_satisfies_the_equations_of_motion() {
    // Differentiate the closed form numerically: it must obey Euler's equations and ds/dt = -w × s.
    let body = RigidBody::thesis();
    let h = 1e-5;
    for t in [0.0, 3.7, 41.0] {
        let at = |t: f64| {
            let (w, s) = exact_axisymmetric(&body, &w0(), &sun30(), t).unwrap();
            state(&w, &s)
        };
        let fd = (at(t + h) - at(t - h)) / (2.0 * h);
        let f = derivative(&body, &at(t), &Vec3::zeros());
        assert!((fd - f).norm() < 1e-9, "t = {t}: {:e}", (fd - f).norm());
    }
    assert!(exact_axisymmetric(&RigidBody { inertia: Vec3::new(1.0, 2.0, 3.0) }, &w0(), &sun30(), 1.0).is_none());
}

#[test]
fn sun_turns_against_the_body() {
    // Spin +90° about z: an inertially fixed sun on +x appears on -y in the body frame.
    let body = RigidBody { inertia: Vec3::new(2.0, 2.0, 2.0) };
    let omega = 0.5;
    let x = state(&Vec3::new(0.0, 0.0, omega), &Vec3::x());
    let t = std::f64::consts::FRAC_PI_2 / omega;
    let s = sun(&propagate(&body, &x, &Vec3::zeros(), t, 2000));
    assert!((s - Vec3::new(0.0, -1.0, 0.0)).norm() < 1e-12, "{s}");
}

#[test]
fn triaxial_motion_keeps_its_invariants() {
    // Torque free: energy, |h|, and the inertially fixed s · h (both fixed in inertial space).
    let body = RigidBody { inertia: Vec3::new(8.0, 12.0, 19.8) };
    let w = Vec3::new(0.3, -0.2, 0.6);
    let x0 = state(&w, &Vec3::new(0.2, 0.5, 0.84).normalize());
    let inv = |x: &State| {
        let h = body.momentum(&rates(x));
        (body.energy(&rates(x)), h.norm(), sun(x).dot(&h), sun(x).norm())
    };
    let x = propagate(&body, &x0, &Vec3::zeros(), 200.0, 40_000);
    let (a, b) = (inv(&x0), inv(&x));
    assert!((a.0 - b.0).abs() < 1e-10 * a.0 && (a.1 - b.1).abs() < 1e-10 * a.1, "{a:?} {b:?}");
    assert!((a.2 - b.2).abs() < 1e-10 && (b.3 - 1.0).abs() < 1e-10, "{a:?} {b:?}");
}

#[test]
fn torque_drives_eulers_equations() {
    // A constant torque on a body at rest: w = N t / I exactly (the quadratic terms vanish on an axis).
    let body = RigidBody::thesis();
    let n = Vec3::new(0.0, 0.0, 0.198);
    let x = propagate(&body, &state(&Vec3::zeros(), &Vec3::z()), &n, 10.0, 100);
    assert!((rates(&x) - Vec3::new(0.0, 0.0, 0.1)).norm() < 1e-14);
}

// ---------------------------------------------------------------- observations

fn fd_jacobian<const M: usize>(
    f: impl Fn(&State) -> nalgebra::SVector<f64, M>,
    x: &State,
    eps: f64,
) -> nalgebra::SMatrix<f64, M, 6> {
    let mut j = nalgebra::SMatrix::<f64, M, 6>::zeros();
    for c in 0..6 {
        let (mut xp, mut xm) = (*x, *x);
        xp[c] += eps;
        xm[c] -= eps;
        j.set_column(c, &((f(&xp) - f(&xm)) / (2.0 * eps)));
    }
    j
}

#[test]
fn relative_jacobians_match_finite_differences() {
    let body = RigidBody { inertia: Vec3::new(10.1, 11.3, 19.8) };
    for (w, s) in [(w0(), sun30()), (Vec3::new(0.3, -0.2, 0.5), Vec3::new(-0.3, 0.4, 0.8).normalize())] {
        let x = state(&w, &s);
        for m in [RelModel::Exact, RelModel::Rate, RelModel::Thesis, RelModel::ThesisPrinted] {
            let (dt, turn) = (0.2, 0.005);
            let pred = predict_relative(m, &body, &x, dt, turn);
            // The exact model's RK4 step count, ceil(|w| dt / turn), is the same at x ± eps here,
            // and RK4 applied to the variational equation is the exact derivative of RK4's map.
            let fd = fd_jacobian(|y| predict_relative(m, &body, y, dt, turn).h, &x, 1e-6);
            let scale = pred.jac.norm();
            assert!((fd - pred.jac).norm() < 1e-7 * scale, "{m:?}: {:e} of {scale:e}", (fd - pred.jac).norm());
        }
    }
}

#[test]
fn sun_observation_jacobian_matches_finite_differences() {
    let x = state(&w0(), &sun30());
    let z = (sun30() + Vec3::new(1e-3, -2e-3, 5e-4)).normalize();
    let o = sun_observation(&x, &z, 1e-3);
    // h(x) = Eᵀ s with E held at the prior: ν(y) = o.nu - H (y - x) must hold exactly.
    let e = suncal::ekf::observe::tangent_basis(&sun(&x));
    let fd = fd_jacobian(|y| e.transpose() * sun(y), &x, 1e-6);
    assert!((fd - o.h).norm() < 1e-9);
    assert!((o.nu - e.transpose() * (z - sun(&x))).norm() < 1e-15);
}

/// The noise-free relative observation from the exact trajectory, samples dt apart ending at t.
fn true_relative(body: &RigidBody, t: f64, dt: f64) -> (State, Vec3) {
    let at = |t: f64| exact_axisymmetric(body, &w0(), &sun30(), t).unwrap();
    let (s0, s1, s2) = (at(t).1, at(t - dt).1, at(t - 2.0 * dt).1);
    (state(&at(t).0, &s0), measured_relative(&[s2, s1, s0]))
}

#[test]
fn relative_models_against_the_exact_trajectory() {
    let body = RigidBody::thesis();
    let rel_err = |m: RelModel, dt: f64| {
        (0..20)
            .map(|i| {
                let (x, truth) = true_relative(&body, 5.0 + 1.37 * i as f64, dt);
                (predict_relative(m, &body, &x, dt, 0.002).h - truth).norm() / truth.norm()
            })
            .fold(0.0, f64::max)
    };
    // Exact three-point model: only RK4 error remains.
    assert!(rel_err(RelModel::Exact, 0.1) < 1e-9, "{:e}", rel_err(RelModel::Exact, 0.1));
    // Eq 5.25 drops the change-of-w term (~10% here) and the O(|w| dt) remainder.
    let (th1, th2) = (rel_err(RelModel::Thesis, 0.1), rel_err(RelModel::Thesis, 0.025));
    assert!(th2 > 0.05 && th2 < 0.2, "thesis form at dt 0.025: {th2}");
    assert!(th1 > th2, "{th1} {th2}");
    // With the change-of-w term the error is O(dt): halving dt halves it.
    let (r1, r2) = (rel_err(RelModel::Rate, 0.05), rel_err(RelModel::Rate, 0.025));
    assert!(r2 < 0.1 * th2, "rate form {r2} vs thesis form {th2}");
    assert!((r1 / r2 - 2.0).abs() < 0.25, "rate form is not first order: {r1} / {r2}");
    // Sign: the re-derived form points along the truth, the printed one against it.
    let (x, truth) = true_relative(&body, 12.0, 0.1);
    assert!(predict_relative(RelModel::Thesis, &body, &x, 0.1, 0.01).h.dot(&truth) > 0.0);
    assert!(predict_relative(RelModel::ThesisPrinted, &body, &x, 0.1, 0.01).h.dot(&truth) < 0.0);
}

#[test]
fn relative_noise_covariance_matches_monte_carlo() {
    // Linearised covariance of Δs_n × Δs_{n-1} and its covariance with v_n, against samples.
    let body = RigidBody::thesis();
    let dt = 0.1;
    let at = |t: f64| exact_axisymmetric(&body, &w0(), &sun30(), t).unwrap().1;
    let z = [at(10.0 - 2.0 * dt), at(10.0 - dt), at(10.0)];
    let sigma = 1e-4;
    let (cov, cross) = relative_noise(&z, sigma);
    let clean = measured_relative(&z);
    let mut rng = StdRng::seed_from_u64(11);
    let n = 40_000;
    let (mut c, mut x) = (nalgebra::Matrix3::<f64>::zeros(), nalgebra::Matrix3::<f64>::zeros());
    for _ in 0..n {
        let noisy = z.map(|s| random_tilt(&s, sigma, &mut rng));
        let d = measured_relative(&noisy) - clean;
        c += d * d.transpose();
        x += d * (noisy[2] - z[2]).transpose();
    }
    c /= n as f64;
    x /= n as f64;
    // Sampling error of a covariance from n draws: about sqrt(2/n) = 0.7% of its norm.
    assert!((c - cov).norm() < 0.03 * cov.norm(), "{:e} of {:e}", (c - cov).norm(), cov.norm());
    assert!((x - cross).norm() < 0.03 * cross.norm(), "{:e} of {:e}", (x - cross).norm(), cross.norm());
}

#[test]
fn stacked_observation_is_consistent_with_its_parts() {
    let body = RigidBody::thesis();
    let x = state(&w0(), &sun30());
    let at = |t: f64| exact_axisymmetric(&body, &w0(), &sun30(), t).unwrap().1;
    let z = [at(-0.2), at(-0.1), at(0.0)];
    let rs = RelSetup { model: RelModel::Exact, body, dt: 0.1, max_turn: 0.005, cross_cov: true };
    let (o, pred) = stacked_observation(&rs, &x, &z, 1e-3);
    // Noise-free measurements of the filter's own state: the innovation vanishes (up to RK4
    // error in the back-propagation and rounding in the sun part).
    let (rel, sunpart) = (o.nu.fixed_rows::<3>(0).norm(), o.nu.fixed_rows::<2>(3).norm());
    assert!(rel < 1e-9 * pred.h.norm() && sunpart < 1e-15, "{}", o.nu);
    let sym = o.r - o.r.transpose();
    assert!(sym.norm() == 0.0);
    assert!(o.r.cholesky().is_some(), "R must be positive definite");
}

// ---------------------------------------------------------------- sensors

#[test]
fn noise_follows_eq_5_35() {
    let sigma = 0.07f64.to_radians();
    let s = sun30();
    let mut rng = StdRng::seed_from_u64(5);
    let n = 50_000;
    let (mut ang2, mut cov) = (0.0, nalgebra::Matrix3::<f64>::zeros());
    for _ in 0..n {
        let z = random_tilt(&s, sigma, &mut rng);
        assert!((z.norm() - 1.0).abs() < 1e-15);
        let theta = suncal::sensor::geometry::angle_between([z.x, z.y, z.z], [s.x, s.y, s.z]);
        // Eq 5.35's sqrt(2 (1 - cos θ)), written as 2 |sin(θ/2)| to avoid cancellation.
        assert!(((z - s).norm() - 2.0 * (0.5 * theta).sin().abs()).abs() < 1e-15);
        ang2 += theta * theta;
        cov += (z - s) * (z - s).transpose();
    }
    // E[θ²] = σ²; tangent covariance σ²/2 (I - s sᵀ). Standard error of a mean of θ² ≈ sqrt(2/n).
    assert!((ang2 / n as f64 / (sigma * sigma) - 1.0).abs() < 0.02);
    let want = (nalgebra::Matrix3::identity() - s * s.transpose()) * (0.5 * sigma * sigma);
    assert!((cov / n as f64 - want).norm() < 0.02 * want.norm());
}

#[test]
fn bias_map_reproduces_a_quadratic_field_exactly() {
    // Catmull–Rom has quadratic precision: a quadratic field in p is interpolated exactly.
    let f = |p: [f64; 2]| Vec3::new(1e-3 * p[0] * p[0] - 2e-3 * p[0] * p[1], 5e-4 + 3e-4 * p[1], -2e-4 * p[1] * p[1]);
    let map = BiasMap::from_fn(1.2, 0.02, |s| Some(f(fov_coords(s))));
    let mut rng = StdRng::seed_from_u64(3);
    for _ in 0..500 {
        let p = [rng.random_range(-0.84..0.84), rng.random_range(-0.84..0.84)];
        let s = suncal::ekf::sensors::fov_direction(p);
        let e = map.eval(&s).unwrap();
        assert!((e - f(p)).norm() < 1e-15, "{p:?}: {:e}", (e - f(p)).norm());
    }
    assert!(map.eval(&suncal::ekf::sensors::fov_direction([1.3, 0.0])).is_none(), "outside the FOV");
}

#[test]
fn bias_map_matches_the_direct_mismatch_where_smooth() {
    // A refraction-index mismatch alone is smooth: the 1° map and the direct evaluation agree
    // to the spline's O(h³) error, which a 0.5° map must shrink by about 8.
    let nominal = Sensor::ss411();
    let mut truth = Sensor::ss411();
    truth.n_glass = 1.49;
    let coarse = BiasMap::from_mismatch(&truth, &nominal, 1f64.to_radians());
    let fine = BiasMap::from_mismatch(&truth, &nominal, 0.5f64.to_radians());
    let mut rng = StdRng::seed_from_u64(9);
    let (mut e1, mut e2, mut scale) = (0.0f64, 0.0f64, 0.0f64);
    for _ in 0..300 {
        let p = [rng.random_range(-0.6..0.6), rng.random_range(-0.6..0.6)];
        let s = suncal::ekf::sensors::fov_direction(p);
        let Some(direct) = mismatch_error(&truth, &nominal, &s) else { continue };
        e1 = e1.max((coarse.eval(&s).unwrap() - direct).norm());
        e2 = e2.max((fine.eval(&s).unwrap() - direct).norm());
        scale = scale.max(direct.norm());
    }
    assert!(scale > 1e-3, "the mismatch must be visible: {scale:e}");
    assert!(e1 < 1e-4 * scale, "1° map error {e1:e} of {scale:e}");
    assert!(e1 / e2 > 5.0, "no cubic convergence: {e1:e} -> {e2:e}");
}

#[test]
fn scattered_resampling_is_exact_for_linear_fields() {
    let f = |p: [f64; 2]| Vec3::new(1e-3 + 2e-3 * p[0], -1e-3 * p[1], 4e-4 * p[0] - 3e-4 * p[1]);
    let mut rng = StdRng::seed_from_u64(21);
    let samples: Vec<(Vec3, Vec3)> = (0..400)
        .map(|_| {
            let (z, a) = (rng.random_range(0.0f64..1.0).sqrt() * 1.2, rng.random_range(0.0..std::f64::consts::TAU));
            let s = suncal::ekf::sensors::fov_direction([z * a.cos(), z * a.sin()]);
            (s, f(fov_coords(&s)))
        })
        .collect();
    let map = BiasMap::from_scattered(&samples, 1.2, 0.05).unwrap();
    for _ in 0..200 {
        let p = [rng.random_range(-0.8..0.8), rng.random_range(-0.8..0.8)];
        let e = map.eval(&suncal::ekf::sensors::fov_direction(p)).unwrap();
        assert!((e - f(p)).norm() < 1e-12, "{p:?}: {:e}", (e - f(p)).norm());
    }
    assert!(BiasMap::from_scattered(&samples[..2], 1.2, 0.05).is_err());
}

#[test]
fn bias_map_csv_round_trip_and_errors() {
    let dir = tempfile::tempdir().unwrap();
    let f = |p: [f64; 2]| Vec3::new(2e-3 * p[0], 1e-3 - 1e-3 * p[1], 5e-4 * p[0]);
    let map = BiasMap::from_fn(1.0, 0.05, |s| Some(f(fov_coords(s))));
    let path = dir.path().join("map.csv");
    let ps = path.to_str().unwrap();
    map.write_csv(ps).unwrap();
    let back = BiasMap::load_csv(ps, 0.05).unwrap();
    for p in [[0.0, 0.0], [0.3, -0.4], [-0.6, 0.5]] {
        let s = suncal::ekf::sensors::fov_direction(p);
        assert!((back.eval(&s).unwrap() - f(p)).norm() < 1e-12);
    }
    // zeta/azimuth columns work too.
    let za = dir.path().join("za.csv");
    let rows: String = (0..50)
        .map(|i| {
            let (z, a) = (1.0 + (i % 7) as f64 * 8.0, i as f64 * 37.0);
            format!("{z},{a},1e-4,0,0\n")
        })
        .collect();
    std::fs::write(&za, format!("zeta_deg,azimuth_deg,ex,ey,ez\n{rows}")).unwrap();
    let m = BiasMap::load_csv(za.to_str().unwrap(), 0.05).unwrap();
    assert!((m.eval(&Vec3::z()).unwrap() - Vec3::new(1e-4, 0.0, 0.0)).norm() < 1e-15);
    // Errors: one line, naming the file.
    for (text, want) in [
        ("a,b\n1,2\n", "s0x,s0y,s0z or zeta_deg"),
        ("s0x,s0y,s0z,ex,ey\n0,0,1,0,0\n", "missing column `ez`"),
        ("s0x,s0y,s0z,ex,ey,ez\n0,0,-1,0,0,0\n0,0.1,1,0,0,0\n0.1,0,1,0,0,0\n", "s0z > 0"),
        ("s0x,s0y,s0z,ex,ey,ez\n0,0,1,x,0,0\n", "'x' is not a number"),
    ] {
        let p = dir.path().join("bad.csv");
        std::fs::write(&p, text).unwrap();
        let e = format!("{:#}", BiasMap::load_csv(p.to_str().unwrap(), 0.05).unwrap_err());
        assert!(e.contains(want) && e.contains("bad.csv") && !e.contains('\n'), "{e}");
    }
    let e = format!("{:#}", SensorModel::from_spec("/nonexistent/map.csv", None).unwrap_err());
    assert!(e.contains("/nonexistent/map.csv") && !e.contains('\n'), "{e}");
}

#[test]
fn sensor_toml_defines_the_truth_of_a_mismatch_map() {
    let dir = tempfile::tempdir().unwrap();
    let text = suncal::sensor::DEFAULT_SENSOR_TOML.replace("n_glass = 1.51", "n_glass = 1.50");
    assert_ne!(text, suncal::sensor::DEFAULT_SENSOR_TOML);
    let p = dir.path().join("truth.toml");
    std::fs::write(&p, text).unwrap();
    let m = SensorModel::from_spec(p.to_str().unwrap(), Some(0.01)).unwrap();
    assert!((m.sigma() - 0.01f64.to_radians()).abs() < 1e-18);
    let mut truth = Sensor::ss411();
    truth.n_glass = 1.50;
    let s = suncal::ekf::sensors::fov_direction([-15f64.to_radians(), 7f64.to_radians()]);
    let direct = mismatch_error(&truth, &Sensor::ss411(), &s).unwrap();
    assert!((m.map().unwrap().eval(&s).unwrap() - direct).norm() < 1e-12, "{direct}");
    let e = format!("{:#}", SensorModel::from_spec("generic", Some(-1.0)).unwrap_err());
    assert!(e.contains("--sigma-deg"), "{e}");
    // Truth and nominal swapped: the same direction gives the reverse mismatch.
    let q = dir.path().join("nominal.toml");
    std::fs::write(&q, suncal::sensor::DEFAULT_SENSOR_TOML).unwrap();
    let m2 = SensorModel::from_sensor_files(q.to_str().unwrap(), Some(p.to_str().unwrap())).unwrap();
    let back = mismatch_error(&Sensor::ss411(), &truth, &s).unwrap();
    assert!((m2.map().unwrap().eval(&s).unwrap() - back).norm() < 1e-12, "{back}");
}

#[test]
fn default_ss411_map_is_the_documented_mismatch() {
    let m = SensorModel::ss411();
    let map = m.map().unwrap();
    let truth = suncal::ekf::sensors::Mismatch::default().truth();
    let nominal = Sensor::ss411();
    // At a node the map returns the mismatch itself.
    let s = suncal::ekf::sensors::fov_direction([10f64.to_radians(), -20f64.to_radians()]);
    let direct = mismatch_error(&truth, &nominal, &s).unwrap();
    assert!((map.eval(&s).unwrap() - direct).norm() < 1e-12 * direct.norm().max(1e-3), "{direct}");
    assert!((m.sigma() - 0.005f64.to_radians()).abs() < 1e-18);
    assert!((SensorModel::generic().sigma() - 0.07f64.to_radians()).abs() < 1e-18);
}

// ---------------------------------------------------------------- filter and study

fn short_scenario() -> Scenario {
    Scenario { duration: 40.0, settle: 15.0, ..Scenario::default() }
}

#[test]
fn chi_square_bounds_match_tables() {
    // χ²(5): 2.5% and 97.5% quantiles 0.8312 and 12.8325 (standard tables).
    let b = chi2_mean_bounds(5, 1);
    assert!((b[0] - 0.8312).abs() < 1e-4 && (b[1] - 12.8325).abs() < 1e-4, "{b:?}");
    // χ²(100)/20: 74.2219/20 and 129.5612/20.
    let b = chi2_mean_bounds(5, 20);
    assert!((b[0] - 3.7111).abs() < 1e-4 && (b[1] - 6.4781).abs() < 1e-4, "{b:?}");
}

#[test]
fn tuned_filter_is_consistent() {
    // Truth with a random angular acceleration and the filter told the same Q: NEES (5 dof)
    // and NIS (2 dof) Monte Carlo means must sit inside their 95% bounds almost always.
    let scn = Scenario { truth_q: 1e-12, ..short_scenario() };
    let fs = FilterSettings { q_w: 1e-12, ..FilterSettings::default() };
    let st = monte_carlo(&scn, &SensorModel::generic(), &fs, &[false], 24, 42, &|| {}).unwrap().remove(0);
    let c = summarize(&scn, &st, None);
    assert_eq!(c.diverged, 0);
    assert!(c.nees_mean > c.nees_bounds[0] && c.nees_mean < c.nees_bounds[1], "{c:?}");
    assert!(c.nis_mean > c.nis_bounds[0] && c.nis_mean < c.nis_bounds[1], "{c:?}");
    assert!(c.nees_in_bounds > 0.85, "{c:?}");
    // Eq 5.35's noise is a 1-D Gaussian angle in a random direction, so one NIS is 2 χ²(1)
    // (mean 2, variance 8), not χ²(2): the mean of 24 runs is (2/24) χ²(24).
    let chi = statrs::distribution::ChiSquared::new(24.0).unwrap();
    use statrs::distribution::ContinuousCDF;
    let (lo, hi) = (chi.inverse_cdf(0.025) / 12.0, chi.inverse_cdf(0.975) / 12.0);
    let after = &st.nis_mean[scn.settle_index()..];
    let inside = after.iter().filter(|&&v| v >= lo && v <= hi).count() as f64 / after.len() as f64;
    assert!(inside > 0.85, "NIS inside the 2 χ²(1) bounds [{lo:.3}, {hi:.3}]: {inside}");
    // And the estimate beats a single measurement by a wide margin.
    assert!(c.mean_error < 0.2 * SensorModel::generic().sigma(), "{c:?}");
}

#[test]
fn relative_observation_study_effects() {
    // Paired runs (same truths and noise). With the exact prediction the relative observation
    // changes the error by a few percent; eq 5.25's truncated form (about 10% off in h) biases
    // the rate estimate, which a low-noise sensor cannot afford; the printed sign is worse still.
    let scn = Scenario { duration: 60.0, settle: 30.0, ..Scenario::default() };
    let err = |sensor: &SensorModel, m: RelModel, rel: bool| {
        let fs = FilterSettings { rel_model: m, ..FilterSettings::default() };
        let st = monte_carlo(&scn, sensor, &fs, &[rel], 8, 3, &|| {}).unwrap().remove(0);
        summarize(&scn, &st, None).mean_error
    };
    let generic = SensorModel::generic();
    let quiet = SensorModel::ss411().with_bias_scale(0.0); // 0.005 deg noise, no bias
    for (name, s) in [("generic", &generic), ("quiet", &quiet)] {
        let vector = err(s, RelModel::Exact, false);
        let exact = err(s, RelModel::Exact, true);
        assert!((exact / vector - 1.0).abs() < 0.1, "{name}: exact {exact:e} vs vector {vector:e}");
        let printed = err(s, RelModel::ThesisPrinted, true);
        assert!(printed > 10.0 * vector, "{name}: printed sign {printed:e} vs vector {vector:e}");
    }
    let (vector, thesis) = (err(&quiet, RelModel::Exact, false), err(&quiet, RelModel::Thesis, true));
    assert!(thesis > 3.0 * vector, "quiet sensor, thesis form {thesis:e} vs vector {vector:e}");
}

#[test]
fn biased_sensor_error_is_set_by_the_bias() {
    // SS-411 model: the noise (0.005°) is small; the estimate's error is about the bias along the
    // trajectory, and the relative observation barely changes it.
    let scn = short_scenario();
    let m = SensorModel::ss411();
    let fs = FilterSettings::default();
    let st = monte_carlo(&scn, &m, &fs, &[false, true], 4, 5, &|| {}).unwrap();
    let (v, r) = (summarize(&scn, &st[0], None), summarize(&scn, &st[1], None));
    let bias: f64 = {
        let t = &st[0].trace;
        let after: Vec<f64> = t
            .iter()
            .filter(|s| s.k >= scn.settle_index())
            .map(|s| m.map().unwrap().eval(&sun(&s.truth)).unwrap().norm())
            .collect();
        after.iter().sum::<f64>() / after.len() as f64
    };
    // The filter fits a rigid-body trajectory to the biased readings and absorbs part of the
    // bias, never more than all of it; without the bias the error is hundreds of times smaller.
    assert!(v.mean_error > 0.2 * bias && v.mean_error < bias, "error {:e}, bias {bias:e}", v.mean_error);
    let clean = monte_carlo(&scn, &m.with_bias_scale(0.0), &fs, &[false], 4, 5, &|| {}).unwrap().remove(0);
    let clean = summarize(&scn, &clean, None).mean_error;
    assert!(clean < 1e-2 * v.mean_error, "noise only {clean:e} vs biased {:e}", v.mean_error);
    assert!((r.mean_error / v.mean_error - 1.0).abs() < 0.02, "{:e} vs {:e}", r.mean_error, v.mean_error);
    assert!(v.nees_mean > 100.0 * v.nees_bounds[1], "an unmodelled bias must show in NEES: {v:?}");
}

#[test]
fn monte_carlo_is_reproducible() {
    let scn = Scenario { duration: 5.0, settle: 1.0, ..Scenario::default() };
    let g = SensorModel::generic();
    let fs = FilterSettings::default();
    let a = monte_carlo(&scn, &g, &fs, &[false], 3, 9, &|| {}).unwrap().remove(0);
    let b = monte_carlo(&scn, &g, &fs, &[false], 3, 9, &|| {}).unwrap().remove(0);
    let c = monte_carlo(&scn, &g, &fs, &[false], 3, 10, &|| {}).unwrap().remove(0);
    assert_eq!(a.runs, b.runs);
    assert_ne!(a.runs, c.runs);
}

#[test]
fn attitude_integration_agrees_with_sun_kinematics() {
    // Second algorithm for ds/dt = -w × s: integrate the attitude R (Ṙ = R [w]×) with exact
    // per-step rotations, then s = Rᵀ s_inertial, on a triaxial tumbling body.
    let body = RigidBody { inertia: Vec3::new(8.0, 12.0, 19.8) };
    let mut x = state(&Vec3::new(0.2, -0.3, 0.5), &Vec3::new(0.3, 0.1, 0.95).normalize());
    let s_inertial = sun(&x);
    let mut r = Rotation3::identity();
    let h = 1e-4;
    for _ in 0..20_000 {
        let w_mid = rates(&propagate(&body, &x, &Vec3::zeros(), 0.5 * h, 1));
        r *= Rotation3::new(w_mid * h);
        x = propagate(&body, &x, &Vec3::zeros(), h, 1);
    }
    let s_att = r.inverse() * s_inertial;
    assert!((s_att - sun(&x)).norm() < 1e-8, "{:e}", (s_att - sun(&x)).norm());
}

// ---------------------------------------------------------------- command line

fn args(out: &std::path::Path) -> EkfArgs {
    EkfArgs {
        sensor: Some("generic".into()),
        nominal: None,
        relative: false,
        dt: 0.1,
        duration: 12.0,
        runs: 2,
        seed: 1,
        out: out.to_path_buf(),
        cases: false,
        settle: 4.0,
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
        frames: false,
        frame_sigma: suncal::ekf::frames::FrameSigma::Repeatability,
        algorithm: suncal::estimate::Algorithm::Nlsq,
        backend: suncal::engine::Backend::Cpu,
    }
}

#[test]
fn cli_rejects_bad_input_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let base = args(dir.path());
    for (a, want) in [
        (EkfArgs { runs: 0, ..base.clone() }, "--runs"),
        (EkfArgs { dt: 0.0, ..base.clone() }, "--dt"),
        (EkfArgs { dt: -1.0, ..base.clone() }, "--dt"),
        (EkfArgs { dt: f64::NAN, ..base.clone() }, "--dt"),
        (EkfArgs { duration: 0.1, ..base.clone() }, "--duration"),
        (EkfArgs { settle: 12.0, ..base.clone() }, "--settle"),
        (EkfArgs { r_scale: 0.0, ..base.clone() }, "--r-scale"),
        (EkfArgs { sigma_deg: Some(-0.1), ..base.clone() }, "--sigma-deg"),
        (EkfArgs { sensor: Some("/nonexistent/map.csv".into()), ..base.clone() }, "/nonexistent/map.csv"),
        (EkfArgs { sensor: Some("/nonexistent/s.toml".into()), ..base.clone() }, "/nonexistent/s.toml"),
        (EkfArgs { sensor: None, ..base.clone() }, "--sensor"),
        (EkfArgs { nominal: Some("x.toml".into()), ..base.clone() }, "--nominal"),
        (EkfArgs { sensor: Some("ss411".into()), sun_zeta_deg: 80.0, ..base.clone() }, "field of view"),
    ] {
        let e = format!("{:#}", run(&a).unwrap_err());
        assert!(e.contains(want) && !e.contains('\n'), "{want}: {e}");
    }
}

#[test]
fn cli_single_case_writes_its_outputs() {
    let dir = tempfile::tempdir().unwrap();
    run(&EkfArgs { sensor: Some("ss411".into()), relative: true, ..args(dir.path()) }).unwrap();
    for f in [
        "summary.json",
        "steps_ss411_relative.csv",
        "err_ss411_relative.png",
        "relx_ss411.png",
        "bias_map.csv",
        "bias_map.png",
    ] {
        assert!(dir.path().join(f).is_file(), "{f} missing");
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap()).unwrap();
    assert!(v["cases"]["ss411"]["relative"]["mean_error"].as_f64().unwrap() > 0.0);
    let csv = std::fs::read_to_string(dir.path().join("steps_ss411_relative.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 121, "header + one row per sample");
    assert!(csv.lines().next().unwrap().starts_with("k,t,w_true_x"));
}

#[test]
fn cli_four_cases_summary_has_the_documented_shape() {
    let dir = tempfile::tempdir().unwrap();
    run(&EkfArgs { cases: true, sensor: None, duration: 6.0, settle: 2.0, ..args(dir.path()) }).unwrap();
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap()).unwrap();
    for kind in ["generic", "ss411"] {
        for obs in ["vector", "relative"] {
            let c = &v["cases"][kind][obs];
            assert!(c["mean_error"].as_f64().unwrap() > 0.0 && c["std"].as_f64().is_some(), "{kind} {obs}: {c}");
        }
    }
    assert!(v["nees_mean"].as_f64().unwrap() > 0.0);
    assert_eq!(v["settle_s"].as_f64().unwrap(), 2.0);
    assert!(v["sweep"].as_array().unwrap().len() > 10);
    for f in ["nees.png", "nis.png", "sweep.csv", "sweep_dt.png", "err_generic_vector.png", "steps_ss411_vector.csv"] {
        assert!(dir.path().join(f).is_file(), "{f} missing");
    }
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}
