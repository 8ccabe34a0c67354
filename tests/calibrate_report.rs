//! What a calibration says about itself: evaluation counts, status, residuals against a noise
//! model (chi2/dof about 1 when the noise is known and the model right, a misfit warning when the
//! model is wrong), identifiability warnings, and report.json / `--stages` / `--domain image`
//! end to end.

use std::process::{Command, Output};
use suncal::calibrate::params::parse_params;
use suncal::calibrate::solve::{STATUS_CONVERGED, VECTOR_CHI2_DOF_MAX};
use suncal::calibrate::{
    calibrate, calibrate_with, CalState, Cost, Observation, PeakNoise, SolveOptions, SolverKind, Truth,
};
use suncal::fieldpoints::annulus_points;
use suncal::Sensor;

fn truth_sensor() -> Sensor {
    let mut s = Sensor::ss411();
    s.rho_x = -5.65e-3;
    s.rho_y = -5.74e-3;
    s.phi = 0.004;
    s.h = 4.06e-3;
    s.gap_long = 35e-6;
    s
}

/// Peak positions of `truth` for 400 annulus points, with Gaussian noise of `sigma` px on each.
fn noisy_observations(truth: &Sensor, sigma: f64, seed: u64) -> Vec<Observation> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    annulus_points(400, 10, 68f64.to_radians())
        .unwrap()
        .iter()
        .filter_map(|p| {
            let mut m = truth.forward(truth.boresight.apply(p.s0)).ok()?.positions();
            for v in &mut m {
                let z: f64 = rng.sample(rand_distr::StandardNormal);
                *v += sigma * z;
            }
            Some(Observation { id: p.id as u64, m, truth: Truth::Sun(p.s0) })
        })
        .collect()
}

#[test]
fn gauss_newton_counts_are_its_iterations() {
    // argmin's Gauss–Newton evaluates the residuals once to start and, per iteration, one
    // Jacobian and one residual vector; the statistics add a Jacobian (2p) and one residual vector.
    let obs = noisy_observations(&truth_sensor(), 0.0, 0);
    let specs = parse_params("rho_x,rho_y,phi,h,gap_long").unwrap();
    let r =
        calibrate(&CalState::new(Sensor::ss411()), &specs, &obs, Cost::SumSq, SolverKind::GaussNewton, false).unwrap();
    let (it, p) = (r.iterations, specs.len() as u64);
    assert!(it > 1, "{it}");
    assert_eq!(r.nfev(), it + 1);
    assert_eq!(r.njev(), it);
    assert_eq!(r.evaluations.model_evaluations, r.nfev() + 2 * p * r.njev() + 2 * p + 1);
    assert_eq!(r.status, STATUS_CONVERGED, "{}", r.message);
    assert!(r.success && r.stop_reason == "Solver converged", "{}", r.message);
    assert!(r.solver.contains("GaussNewton") && r.solver.contains("vector"), "{}", r.solver);
    // The cost is scipy's: half the sum of squared residual components.
    assert!(r.cost >= 0.0 && r.cost < 1e-16, "{}", r.cost);
    assert!(r.message.contains("converged") && r.message.contains("mean error"), "{}", r.message);
    let nm = calibrate(&CalState::new(Sensor::ss411()), &specs[..2], &obs, Cost::Sum, SolverKind::NelderMead, false)
        .unwrap();
    assert!(nm.nfev() > nm.iterations && nm.njev() == 0, "{:?}", nm.evaluations);
    assert!(nm.solver.contains("NelderMead"));
    let sum: f64 = obs.iter().map(|o| nm.state.angle_error(o).unwrap()).sum();
    assert!((nm.cost - sum).abs() < 1e-12 * sum, "cost {} is the sum of angles {sum}", nm.cost);
}

#[test]
fn chi2_dof_is_one_when_the_noise_is_known_and_the_model_right() {
    let truth = truth_sensor();
    let sigma = 0.02;
    let obs = noisy_observations(&truth, sigma, 7);
    let specs = parse_params("rho_x,rho_y,phi,h,gap_long").unwrap();
    let mut opts = SolveOptions::new(Cost::SumSq, SolverKind::GaussNewton);
    opts.peak_noise = PeakNoise::PerPeak(sigma);
    let r = calibrate_with(&CalState::new(Sensor::ss411()), &specs, &obs, &opts).unwrap();
    let c = r.residuals.chi2_dof.unwrap();
    // ~790 degrees of freedom: the sd of chi2/dof is 0.05.
    assert!((c - 1.0).abs() < 0.15, "chi2/dof {c}");
    assert!(!r.residuals.misfit && r.warnings.is_empty(), "{:?}", r.warnings);
    let pred = r.residuals.predicted_rms.clone().unwrap();
    for k in 0..2 {
        assert!((r.residuals.rms[k] / pred[k] - 1.0).abs() < 0.2, "{:?} vs {pred:?}", r.residuals.rms);
    }
    // With the model right the scaled and the noise-model standard errors agree.
    let noise = r.std_errors_noise.clone().unwrap();
    for k in 0..specs.len() {
        let q = r.std_errors[k] / noise[k];
        assert!(q > 0.8 && q < 1.25, "{}: {} vs {}", specs[k].name, r.std_errors[k], noise[k]);
    }
}

#[test]
fn a_wrong_model_is_flagged_not_silent() {
    // The truth has a 35 µm gap; fit without it, so the residuals carry the gap's signature.
    let truth = truth_sensor();
    let sigma = 0.02;
    let obs = noisy_observations(&truth, sigma, 8);
    let specs = parse_params("rho_x,rho_y,phi,h").unwrap();
    let mut start = Sensor::ss411();
    start.gap_long = 0.0;
    let mut opts = SolveOptions::new(Cost::SumSq, SolverKind::GaussNewton);
    opts.peak_noise = PeakNoise::PerPeak(sigma);
    let r = calibrate_with(&CalState::new(start), &specs, &obs, &opts).unwrap();
    let c = r.residuals.chi2_dof.unwrap();
    assert!(c > 10.0 * VECTOR_CHI2_DOF_MAX, "chi2/dof {c}");
    assert!(r.residuals.misfit);
    let w = r.warnings.join("; ");
    assert!(w.contains("model misfit") && w.contains("std_error"), "{w}");
    // Without a noise model nothing is compared, and the summary says so by its nulls.
    let plain =
        calibrate(&CalState::new(Sensor::ss411()), &specs, &obs, Cost::SumSq, SolverKind::GaussNewton, false).unwrap();
    assert!(plain.residuals.chi2_dof.is_none() && plain.residuals.noise_model.is_none());
}

#[test]
fn an_unidentifiable_parameter_does_not_hide_the_phi_roll_degeneracy() {
    let obs = noisy_observations(&truth_sensor(), 0.0, 0);
    let specs = parse_params("rho_x,d_x,phi,rz").unwrap();
    let r =
        calibrate(&CalState::new(Sensor::ss411()), &specs, &obs, Cost::SumSq, SolverKind::NelderMead, false).unwrap();
    let w = r.warnings.join("; ");
    assert!(w.contains("`d_x`"), "{w}");
    assert!(w.contains("phi") && w.contains("boresight.rz"), "{w}");
}

#[test]
fn image_domain_chi2_dof_is_one_on_its_own_renderer_and_flags_a_wrong_model() {
    use suncal::calibrate::image::{calibrate_image, ImageObservation};
    use suncal::render::run::Renderer;
    use suncal::render::RenderOptions;
    let truth = truth_sensor();
    let pts = annulus_points(30, 3, 60f64.to_radians()).unwrap();
    let suns: Vec<[f64; 3]> = pts.iter().map(|p| p.s0).collect();
    let frames = Renderer::new(&truth, RenderOptions::default(), 5).render_cpu(0, &suns);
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
    let check = noisy_observations(&truth, 0.0, 0);
    let specs = parse_params("rho_x,h").unwrap();
    let mut start = truth.clone();
    start.rho_x += 2e-5;
    start.h -= 2e-5;
    let r = calibrate_image(&CalState::new(start.clone()), &specs, &obs, &check, &suncal::engine::Engine::Cpu, false)
        .unwrap();
    let c = r.residuals.chi2_dof.unwrap();
    // 30 x 256 pixels: the sd of chi2/dof is 0.016.
    assert!((c - 1.0).abs() < 0.1, "chi2/dof {c}");
    assert!(!r.residuals.misfit && !r.warnings.iter().any(|w| w.contains("misfit")), "{:?}", r.warnings);
    assert!(r.solver.contains("image domain") && !r.solver.contains("NelderMead"), "{}", r.solver);
    // The kernel path: every residual one model evaluation, every Jacobian 2 more (forward
    // differences in rho_x and h on the coarse disc) or 4 more (central ones at full quality, at
    // least one: the covariance's); at least one residual beyond the trial steps.
    let (m, lo, hi) = (r.evaluations.model_evaluations, r.nfev() + 2 * r.njev(), r.nfev() + 4 * r.njev());
    assert!(m > lo && m <= hi && (m - lo) % 2 == 0, "{:?}", r.evaluations);
    assert!(r.nfev() > r.iterations && r.success, "{:?} {}", r.evaluations, r.message);
    // std_error = noise-model std error x sqrt(chi2/dof), exactly.
    let noise = r.std_errors_noise.clone().unwrap();
    for k in 0..2 {
        assert!((r.std_errors[k] / noise[k] - c.sqrt()).abs() < 1e-9, "{} {} {c}", r.std_errors[k], noise[k]);
    }
    // A wrong model: the refractive index off by 0.04 and not fitted.
    start.n_glass = truth.n_glass - 0.04;
    let w = calibrate_image(&CalState::new(start), &specs, &obs, &check, &suncal::engine::Engine::Cpu, false).unwrap();
    let cw = w.residuals.chi2_dof.unwrap();
    assert!(cw > 1.5 && w.residuals.misfit, "chi2/dof {cw}");
    assert!(w.warnings.iter().any(|m| m.contains("model misfit") && m.contains("chi2/dof")), "{:?}", w.warnings);
}

// ---- the command line ----

fn suncal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_suncal")).args(args).output().unwrap()
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// A rendered 120-frame set of a sensor off nominal in rho_x, h and the long gap.
fn rendered_set(dir: &std::path::Path) -> String {
    let truth = include_str!("../assets/ss411.toml")
        .replace("h = 4.0e-3 ", "h = 4.04e-3 ")
        .replace("gap_long = 0.0 ", "gap_long = 25e-6 ");
    std::fs::write(dir.join("truth.toml"), truth).unwrap();
    let set = dir.join("set").to_str().unwrap().to_string();
    let t = dir.join("truth.toml");
    ok(&suncal(&[
        "render",
        "--sensor",
        t.to_str().unwrap(),
        "--points",
        "120",
        "--annuli",
        "5",
        "--fov-deg",
        "64",
        "--seed",
        "3",
        "--backend",
        "cpu",
        "--out",
        &set,
    ]));
    set
}

#[test]
fn report_json_stages_and_image_domain_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let set = rendered_set(dir.path());
    let d = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    // `suncal calibrate` on the set with `extra`, writing NAME.toml and the report directory NAME.
    let cal = |extra: &[&str], name: &str| -> Output {
        let (toml, rep) = (d(&format!("{name}.toml")), d(name));
        let mut a = vec!["calibrate", "--dataset", &set, "--sensor", "assets/ss411.toml", "--backend", "cpu"];
        a.extend(extra);
        a.extend(["--out", &toml, "--report", &rep]);
        suncal(&a)
    };

    // Vector domain, Gauss–Newton: the least_squares-shaped fields.
    let a = ["--params", "rho_x,rho_y,h,gap_long", "--solver", "gauss-newton"];
    let name = "v";
    let out = ok(&cal(&a, name));
    assert!(out.contains("nfev") && out.contains("status"), "{out}");
    let rep = json(&dir.path().join("v/report.json"));
    assert!(rep["success"].is_boolean() && rep["status"].is_i64() && rep["message"].is_string(), "{rep}");
    assert!(rep["status_meaning"].as_str().unwrap().len() > 10);
    assert!(rep["stop_reason"].is_string() && rep["solver"].as_str().unwrap().contains("GaussNewton"));
    // Gauss–Newton over its passes: one residual vector to start each, then a Jacobian and a
    // residual vector per iteration.
    let (it, passes) = (rep["iterations"].as_u64().unwrap(), rep["passes"].as_u64().unwrap());
    assert_eq!(passes, 2, "gap_long shapes the peak fit: re-fitted");
    assert_eq!(rep["nfev"].as_u64().unwrap(), it + passes, "{rep}");
    assert_eq!(rep["njev"].as_u64().unwrap(), it, "{rep}");
    assert!(rep["cost"].is_f64() && rep["cost_definition"].as_str().unwrap().contains("0.5"), "{rep}");
    let h = &rep["parameters"]["h"];
    for k in ["value", "start", "std_error", "std_error_noise_model"] {
        assert!(h[k].is_f64(), "{k}: {h}");
    }
    assert_eq!(h["unit"], "m");
    assert_eq!(rep["parameters"]["rho_x"]["unit"], "m");
    assert_eq!(rep["covariance"]["matrix"].as_array().unwrap().len(), 4);
    let se = h["std_error"].as_f64().unwrap();
    let cov_h = rep["covariance"]["matrix"][2][2].as_f64().unwrap();
    assert!((cov_h.sqrt() / se - 1.0).abs() < 1e-9, "{cov_h} vs {se}");
    let res = &rep["residuals"];
    assert_eq!(res["rms"].as_array().unwrap().len(), 2);
    assert!(res["chi2_dof"].as_f64().unwrap() > 0.0 && res["noise_model"].as_str().unwrap().contains("Cramer-Rao"));
    assert_eq!(rep["domain"], "vector");
    assert!(rep["warnings"].is_array() && rep["stages"].as_array().unwrap().is_empty());
    // A misfit flag and a misfit warning go together.
    let flagged = rep["warnings"].as_array().unwrap().iter().any(|w| w.as_str().unwrap().contains("model misfit"));
    assert_eq!(flagged, res["misfit"].as_bool().unwrap(), "{rep}");

    // --stages honours --params (the base stage) and prints the Table 3.2 table.
    let a = ["--params", "rho_x,rho_y,h,gap_long", "--solver", "gauss-newton", "--stages"];
    let name = "s";
    let out = ok(&cal(&a, name));
    for col in
        ["start", "base", "refraction", "long_gap", "trans_gap", "width_fit", "mean err [mrad]", "max err [mrad]"]
    {
        assert!(out.contains(col), "{col} not in: {out}");
    }
    let table = out.split("Table 3.2 stages").nth(1).unwrap();
    let row = |name: &str| table.lines().find(|l| l.trim_start().starts_with(name));
    let gap_row = row("gap_long ").unwrap();
    assert_eq!(gap_row.matches("fixed").count(), 2, "gap_long is fixed in base and refraction: {gap_row}");
    assert_eq!(row("gap_trans ").unwrap().matches("fixed").count(), 3, "{table}");
    assert!(row("rho_x ").is_some() && row("phi ").is_none(), "only --params and the table's additions: {table}");
    let rep = json(&dir.path().join("s/report.json"));
    let stages = rep["stages"].as_array().unwrap();
    let names: Vec<&str> = stages.iter().map(|s| s["stage"].as_str().unwrap()).collect();
    assert_eq!(names, ["base", "refraction", "long_gap", "trans_gap", "width_fit"]);
    assert_eq!(stages[0]["params"], "rho_x,rho_y,h");
    assert_eq!(stages[2]["params"], "rho_x,rho_y,h,n_glass,gap_long");
    assert_eq!(stages[4]["width"], "quartic fit (eq 3.4)");
    // The table's numbers are the JSON's: the last stage's mean error in mrad.
    let mean_row = out.lines().find(|l| l.trim_start().starts_with("mean err")).unwrap();
    let last: f64 = mean_row.split_whitespace().last().unwrap().parse().unwrap();
    assert!((last - stages[4]["mean_error_rad"].as_f64().unwrap() * 1e3).abs() < 1e-4, "{mean_row}");
    assert_eq!(rep["mean_error_rad_after"], stages[4]["mean_error_rad"]);
    // The headline runs from the starting sensor (the table's start column) to the last stage.
    let start_row = out.lines().find(|l| l.trim_start().starts_with("mean err")).unwrap();
    let first: f64 = start_row.split_whitespace().nth(3).unwrap().parse().unwrap();
    assert!(rep["mean_error_rad_before"].as_f64().unwrap() > 5.0 * stages[4]["mean_error_rad"].as_f64().unwrap());
    assert!(first > 5.0 * last, "{start_row}");
    // Adding the gap the truth has must help.
    assert!(stages[2]["mean_error_rad"].as_f64().unwrap() < 0.5 * stages[1]["mean_error_rad"].as_f64().unwrap());

    // --stages with --domain image: refused in one line naming the flag.
    let a = ["--params", "rho_x,h", "--stages", "--domain", "image"];
    let name = "x";
    let o = cal(&a, name);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.trim_end().lines().count() == 1 && err.contains("--stages"), "{err}");
    assert!(!dir.path().join("x.toml").exists());

    // Image domain end to end: what ran, chi2/dof on frames of this renderer, and an `after`
    // that is what `suncal estimate` gives with the calibrated file.
    let a = ["--params", "rho_x,h", "--domain", "image"];
    let name = "i";
    ok(&cal(&a, name));
    let rep = json(&dir.path().join("i/report.json"));
    let solver = rep["solver"].as_str().unwrap();
    assert!(solver.contains("Levenberg-Marquardt") && solver.contains("image domain"), "{solver}");
    assert_eq!(rep["domain"], "image");
    let c = rep["residuals"]["chi2_dof"].as_f64().unwrap();
    // rho_x and h fitted, the gap left at the nominal 0 against a 25 µm truth: a misfit.
    assert!(c > 1.5 && rep["residuals"]["misfit"] == true, "chi2/dof {c}");
    assert!(rep["warnings"].as_array().unwrap().iter().any(|w| w.as_str().unwrap().contains("model misfit")));
    assert!(rep["parameters"]["h"]["std_error_noise_model"].is_f64());
    ok(&suncal(&[
        "estimate",
        "--dataset",
        &set,
        "--sensor",
        &d("i.toml"),
        "--algorithm",
        "nlsq",
        "--backend",
        "cpu",
        "--out",
        &d("est.csv"),
    ]));
    let csv = std::fs::read_to_string(d("est.csv")).unwrap();
    let head: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let (st, er) =
        (head.iter().position(|h| *h == "status").unwrap(), head.iter().position(|h| *h == "err_rad").unwrap());
    let errs: Vec<f64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|c| c[st] == "ok")
        .map(|c| c[er].parse().unwrap())
        .collect();
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    let after = rep["after"]["mean"].as_f64().unwrap();
    assert_eq!(rep["after"]["count"].as_u64().unwrap() as usize, errs.len());
    assert!((mean - after).abs() < 1e-6 * after, "estimate with the calibrated file: {mean}, report: {after}");
}
