//! `suncal calibrate`: a dataset with truth in, a calibrated sensor file out, and (with
//! `--report`) a report directory (report.json, FOV error maps before and after, per-frame error
//! vectors).

use super::check_outputs;
use crate::calibrate::params::{parse_params, CalState};
use crate::calibrate::solve::status_meaning;
use crate::calibrate::{
    calibration_pass, observations, report, run_stages, CalibrateError, CalibrationResult, Cost, Domain, Observation,
    PassOptions, SolverKind, StageResult,
};
use crate::dataset::Dataset;
use crate::engine::Backend;
use crate::estimate::width_model::WidthModel;
use crate::estimate::Algorithm;
use crate::io::AtomicFile;
use crate::say;
use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::PathBuf;

/// Arguments of `suncal calibrate`.
#[derive(clap::Args, Debug)]
pub struct CalibrateArgs {
    /// Dataset directory (frames.npy, truth.csv, manifest.json).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Starting sensor (the nominal design). Required for a rendered set, whose manifest holds
    /// the true sensor; a set without a rendered manifest starts from its manifest's sensor.
    #[arg(long)]
    pub sensor: Option<PathBuf>,
    /// Parameters to fit, sensor-file key names and the mounting's
    /// (e.g. rho_x,rho_y,phi,psi,h,n_glass,gap_long,gap_trans,tip_tilt,r1,r2,boresight).
    /// With --stages: the base stage's list (n_glass, gap_long, gap_trans are left out of it and
    /// added by the later stages).
    #[arg(long)]
    pub params: String,
    /// Peak estimator that turns frames into peak positions.
    #[arg(long, value_enum, default_value = "nlsq")]
    pub algorithm: Algorithm,
    /// Outer solver.
    #[arg(long, value_enum, default_value = "nelder-mead")]
    pub solver: SolverKind,
    /// Objective of the Nelder–Mead search (Gauss–Newton always minimises squares).
    #[arg(long, value_enum, default_value = "sum")]
    pub cost: Cost,
    /// Fit against peak positions (vector domain, the thesis) or raw frames (image domain).
    #[arg(long, value_enum, default_value = "vector")]
    pub domain: Domain,
    /// Image domain: the batched normal-equations kernel with Levenberg–Marquardt (default), or
    /// the dense reference (full residual vector, central differences, 25 Gauss–Newton iterations).
    #[arg(long = "image-method", value_enum, default_value = "kernel")]
    pub image_method: crate::calibrate::image::ImageMethod,
    /// Width model for NLSQ (TOML from `suncal width-fit`); constant 1.15 px when omitted.
    #[arg(long = "width-model")]
    pub width_model: Option<PathBuf>,
    /// Run the Table 3.2 stages and print their table: base = --params less n_glass, gap_long and
    /// gap_trans; then + n_glass, + gap_long, + gap_trans, and a last stage with a width model
    /// fitted from the set; each starts from the previous result. Vector domain only (refused with
    /// --domain image).
    #[arg(long)]
    pub stages: bool,
    /// Keep the estimator's bias in the parameters (tune the file to this estimator's peaks, as
    /// the thesis' fit does). By default the vector-domain fit is corrected for it by indirect
    /// inference (the set rendered at the fit and estimated the same way; docs/calibrate.md), so
    /// the parameters are physical and their standard errors are of the noise alone.
    #[arg(long = "no-bias-correction")]
    pub no_bias_correction: bool,
    /// Vector domain: leave out the peak-noise model, the Cramér–Rao bound of the peaks on the
    /// renderer's ideal frames (about 480 renders, a third of a default vector-domain
    /// calibration's CPU), the misfit test against it (chi2/dof) and the noise-model standard
    /// errors. The fit, the sensor file and the residual-scaled standard errors are the same;
    /// report.json says `noise_model: null`. For loops of calibrations that do not read the
    /// misfit test.
    #[arg(long = "no-noise-check")]
    pub no_noise_check: bool,
    /// Engine for NLSQ and rendering.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: Backend,
    /// Calibrated sensor file (complete; every command accepts it).
    #[arg(long)]
    pub out: PathBuf,
    /// Report directory: report.json (shaped like scipy's least_squares result: success, status,
    /// message, nfev, njev, cost and its definition, parameters with standard errors, covariance,
    /// residuals against the noise model, warnings, stages), the FOV error maps before and after
    /// (PNG) and errors.csv (every frame's error vector after calibration: a bias map for
    /// `suncal ekf --sensor`). Without it only the sensor file and the table on stdout are
    /// written (as a tolerance study's loop wants them); the fit and its statistics are the same.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

/// Run `suncal calibrate`.
pub fn run(args: &CalibrateArgs, force: bool) -> Result<()> {
    let specs = parse_params(&args.params)?;
    if args.stages && args.domain == Domain::Image {
        bail!("--stages: the Table 3.2 stages run in the vector domain only; drop --domain image or --stages");
    }
    if args.no_noise_check && args.domain == Domain::Image {
        bail!("--no-noise-check: the image domain's misfit test (pixel chi2) renders nothing; drop the flag");
    }
    let mut outputs = vec![("--out", args.out.as_path())];
    outputs.extend(args.report.as_deref().map(|r| ("--report", r)));
    check_outputs(&outputs, force)?;
    let ds = Dataset::load(&args.dataset, args.sensor.as_deref())?;
    for n in &ds.notes {
        eprintln!("suncal: {n}");
    }
    if ds.sensor_is_manifest && ds.manifest.as_ref().is_some_and(|m| m.render.is_some()) {
        bail!(
            "{}: a rendered set's manifest holds its true sensor; give the starting (nominal) sensor with \
             --sensor FILE (e.g. assets/ss411.toml)",
            args.dataset.display()
        );
    }
    let truths =
        ds.truths.clone().with_context(|| format!("{}: no truth.csv to calibrate against", args.dataset.display()))?;
    let engine = super::engine(args.backend)?;
    let width = match &args.width_model {
        Some(p) => WidthModel::load(p, ds.sensor.pixels)?,
        None => WidthModel::default(),
    };
    let start = CalState::new(ds.sensor.clone());
    let mut opts = PassOptions::new(args.algorithm);
    opts.cost = args.cost;
    opts.solver = args.solver;
    opts.domain = args.domain;
    opts.image_method = args.image_method;
    opts.width = width;
    opts.bias_correction = !args.no_bias_correction;
    opts.noise_check = !args.no_noise_check;
    opts.progress = true;
    if args.stages {
        let fit_width = |state: &CalState| -> Result<WidthModel, CalibrateError> {
            let (_, est) = observations(&ds, &truths, &state.sensor, Algorithm::Centroid, &width, None, &engine)?;
            let samples = crate::widthfit::width_samples(&state.sensor, &ds.frames, &est);
            crate::widthfit::fit_width_model(&samples).map_err(|e| CalibrateError::Invalid(format!("width fit: {e}")))
        };
        let stages = run_stages(&ds, &truths, &start, &specs, &opts, args.width_model.is_some(), &engine, &fit_width)?;
        let last = stages.last().context("no stage ran")?;
        let json: Vec<serde_json::Value> = stages.iter().map(|s| report::stage_json(s, &start)).collect();
        // The report's headline: from the starting sensor to the last stage, on the last stage's frames.
        let mut overall = last.result.clone();
        overall.set_before(&start, &last.obs);
        write_outputs(args, &ds, &start, &overall, &last.obs, json)?;
        for line in stage_table(&stages, &start) {
            say!("{line}");
        }
        return Ok(());
    }
    let (result, obs) = calibration_pass(&ds, &truths, &start, &specs, &opts, &engine)?;
    write_outputs(args, &ds, &start, &result, &obs, Vec::new())
}

/// The Table 3.2 layout: a row per parameter (its fitted value, or `fixed <value>`) and the
/// width, mean and max error rows; a column per stage, after the start's.
pub fn stage_table(stages: &[StageResult], start: &CalState) -> Vec<String> {
    let mut names: Vec<&str> = Vec::new();
    for s in stages {
        for p in &s.specs {
            if !names.contains(&p.name) {
                names.push(p.name);
            }
        }
    }
    let cell = |s: &StageResult, name: &str| -> String {
        if s.specs.iter().any(|p| p.name == name) {
            format!("{:.6e}", s.result.state.get(name))
        } else {
            format!("fixed {:.4e}", s.result.state.get(name))
        }
    };
    let w = 16;
    let mut out =
        vec![format!("calibrate: Table 3.2 stages ({} frames in the last)", stages.last().map_or(0, |s| s.obs.len()))];
    let mut head = format!("  {:<16}{:>w$}", "", "start");
    for s in stages {
        head.push_str(&format!("{:>w$}", s.name));
    }
    out.push(head);
    for name in &names {
        let mut line = format!("  {:<16}{:>w$}", name, format!("{:.6e}", start.get(name)));
        for s in stages {
            line.push_str(&format!("{:>w$}", cell(s, name)));
        }
        out.push(line);
    }
    let mut line = format!("  {:<16}{:>w$}", "sigma (width)", "");
    for s in stages {
        let short = if s.width.starts_with("quartic") {
            "quartic fit"
        } else if s.width.starts_with("constant") {
            "1.15 px"
        } else {
            "given model"
        };
        line.push_str(&format!("{:>w$}", short));
    }
    out.push(line);
    let first_before = stages.first().map(|s| s.result.before);
    for (label, get) in [("mean err [mrad]", 0usize), ("max err [mrad]", 1)] {
        let v = |e: &crate::calibrate::ErrorStats| if get == 0 { e.mean } else { e.max };
        let mut line =
            format!("  {:<16}{:>w$}", label, first_before.map_or(String::new(), |b| format!("{:.4}", v(&b) * 1e3)));
        for s in stages {
            line.push_str(&format!("{:>w$}", format!("{:.4}", v(&s.result.after) * 1e3)));
        }
        out.push(line);
    }
    out
}

fn write_outputs(
    args: &CalibrateArgs,
    ds: &Dataset,
    start: &CalState,
    r: &CalibrationResult,
    obs: &[Observation],
    stages: Vec<serde_json::Value>,
) -> Result<()> {
    let sensor = r.state.to_sensor();
    let text = toml::to_string(&sensor).context("cannot serialise the calibrated sensor")?;
    // The output must be a sensor file every command accepts.
    crate::sensor::parse_sensor(&text, &args.out.display().to_string())?;
    let header = format!(
        "# suncal calibrated sensor: from {} ({} frames), parameters {}\n",
        args.dataset.display(),
        obs.len(),
        r.specs.iter().map(|p| p.name).collect::<Vec<_>>().join(",")
    );
    for w in &r.warnings {
        eprintln!("calibrate: warning: {w}");
    }
    let write_text = |path: &std::path::Path, bytes: &[u8], what: &str| -> Result<()> {
        let mut f = AtomicFile::create(&path.display().to_string())?;
        f.write_all(bytes).with_context(|| format!("cannot write the {what}"))?;
        Ok(f.commit()?)
    };
    let sensor_file = [header.as_bytes(), text.as_bytes()].concat();
    let Some(dir) = &args.report else {
        write_text(&args.out, &sensor_file, "sensor file")?;
        return say_result(r, obs.len());
    };
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let mut report = serde_json::json!({
        "dataset": args.dataset.display().to_string(),
        "sensor_from": ds.sensor_from,
        "algorithm": args.algorithm.name(),
        "cost_option": args.cost,
        "frames_used": obs.len(),
        "frames_total": ds.n_frames,
        "mean_error_rad_before": r.before.mean,
        "mean_error_rad_after": r.after.mean,
    });
    if let (Some(m), serde_json::Value::Object(fit)) = (report.as_object_mut(), report::fit_json(r, start)) {
        m.extend(fit);
        m.insert("stages".into(), serde_json::Value::Array(stages));
    }
    let report_text = serde_json::to_string_pretty(&report)?;
    // Each text output on a thread of its own, beside the maps' drawing: their syncs (a few
    // milliseconds each on a journalling file system) overlap rather than queue.
    let results = std::thread::scope(|s| {
        let texts = [
            s.spawn(|| write_text(&args.out, &sensor_file, "sensor file")),
            s.spawn(|| write_text(&dir.join("report.json"), report_text.as_bytes(), "report")),
            s.spawn(|| write_error_vectors(&dir.join("errors.csv").display().to_string(), start, &r.state, obs)),
        ];
        let maps = fov_maps(dir, start, &r.state, obs);
        let mut all: Vec<Result<()>> =
            texts.into_iter().map(|t| t.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))).collect();
        all.push(maps);
        all
    });
    results.into_iter().collect::<Result<()>>()?;
    say_result(r, obs.len())
}

/// The result's summary and parameter table on stdout (`used`: the observations fitted).
fn say_result(r: &CalibrationResult, used: usize) -> Result<()> {
    say!(
        "calibrate: mean error {:.4e} -> {:.4e} rad over {} frames ({} iterations)",
        r.before.mean,
        r.after.mean,
        used,
        r.iterations
    );
    say!(
        "  status {} ({}), nfev {}, njev {}, {}",
        r.status,
        status_meaning(r.status),
        r.evaluations.nfev,
        r.evaluations.njev,
        r.solver
    );
    if let Some(c) = r.residuals.chi2_dof {
        say!("  chi2/dof {c:.3}{}", if r.residuals.misfit { " (model misfit: see the warnings)" } else { "" });
    }
    say!("  parameter         value          std error   std error (noise model)");
    for (k, p) in r.specs.iter().enumerate() {
        let noise = r.std_errors_noise.as_ref().map_or(String::from("-"), |s| format!("{:.3e}", s[k]));
        say!("  {:<12} {:>14.6e}   {:>12.3e}   {:>12}", p.name, r.state.get(p.name), r.std_errors[k], noise);
    }
    Ok(())
}

/// The FOV error maps before and after, on one colour scale (mrad, as every error figure), so
/// they compare at a glance; drawn and encoded side by side (each is a few milliseconds of PNG
/// work).
fn fov_maps(dir: &std::path::Path, start: &CalState, after: &CalState, obs: &[Observation]) -> Result<()> {
    use rayon::prelude::*;
    let maps: Vec<(&str, &str, MapPoints)> =
        [("fov_error_before.png", "before", start), ("fov_error_after.png", "after", after)]
            .into_iter()
            .map(|(file, when, state)| {
                let model = state.model();
                (file, when, obs.par_iter().filter_map(|o| fov_point(&model, o)).collect())
            })
            .collect();
    let all: Vec<(f64, f64, f64)> = maps.iter().flat_map(|m| m.2.iter().copied()).collect();
    let range = crate::plot::value_range(&all);
    maps.par_iter().try_for_each(|(file, when, pts)| {
        let title = format!("Angular error over the FOV {when} calibration ({} frames)", pts.len());
        crate::plot::scatter_map_on(
            dir.join(file),
            &title,
            "zeta cos(azimuth) [deg]",
            "zeta sin(azimuth) [deg]",
            "error [mrad]",
            pts,
            range,
        )
    })?;
    Ok(())
}

/// The points of one FOV map: `(x_deg, y_deg, error_mrad)`.
type MapPoints = Vec<(f64, f64, f64)>;

/// `errors.csv`: every frame's error vector `e = s_est - s_true` after calibration (sensor
/// frame), beside its true direction, so that `suncal ekf --sensor errors.csv` flies the
/// calibrated sensor's residual bias map; the angles before and after [rad]. Frames whose
/// calibrated inverse has no solution are left out.
fn write_error_vectors(path: &str, start: &CalState, after: &CalState, obs: &[Observation]) -> Result<()> {
    use crate::io::push_num;
    let (start, after) = (start.model(), after.model());
    let header =
        ["id", "s0x", "s0y", "s0z", "zeta_deg", "azimuth_deg", "ex", "ey", "ez", "angle_before_rad", "angle_after_rad"];
    // Rows formatted on the pool (the report's serial tail otherwise); a frame without a
    // solution writes nothing.
    crate::io::write_plain_csv(path, &header, obs.len(), |buf, i| {
        let o = &obs[i];
        let t = after.true_sun(&o.truth);
        let Ok(est) = after.inverse().apply(o.m) else { return };
        let zeta = t[0].hypot(t[1]).atan2(t[2]).to_degrees();
        let az = t[1].atan2(t[0]).to_degrees();
        buf.extend_from_slice(itoa::Buffer::new().format(o.id).as_bytes());
        let e = [0, 1, 2].map(|k| est[k] - t[k]);
        for v in t.into_iter().chain([zeta, az]).chain(e) {
            buf.push(b',');
            push_num(buf, v);
        }
        buf.push(b',');
        if let Some(b) = start.angle_error(o) {
            push_num(buf, b);
        }
        buf.push(b',');
        push_num(buf, crate::sensor::geometry::angle_between(t, est));
        buf.push(b'\n');
    })?;
    Ok(())
}

/// One FOV-map point: where the true sun is (zeta cos az, zeta sin az in degrees) and the error [mrad].
fn fov_point(state: &crate::calibrate::StateModel, o: &Observation) -> Option<(f64, f64, f64)> {
    let t = state.true_sun(&o.truth);
    let e = state.angle_error(o)?;
    let zeta = t[0].hypot(t[1]).atan2(t[2]).to_degrees();
    let az = t[1].atan2(t[0]);
    Some((zeta * az.cos(), zeta * az.sin(), e * 1e3))
}
