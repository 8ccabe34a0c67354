//! `suncal calibrate`: a dataset with truth in, a calibrated sensor file out, and a report
//! directory (report.json, FOV error maps before and after).

use super::check_outputs;
use crate::calibrate::image::{calibrate_image, ImageObservation};
use crate::calibrate::params::{parse_params, CalState, ParamSpec};
use crate::calibrate::{calibrate, error_stats, observations, CalibrationResult, Cost, Observation, SolverKind, Truth};
use crate::dataset::Dataset;
use crate::engine::{Backend, Engine};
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
    /// Width model for NLSQ (TOML from `suncal width-fit`); constant 1.15 px when omitted.
    #[arg(long = "width-model")]
    pub width_model: Option<PathBuf>,
    /// Run the Table 3.2 stages (base, +n_glass, +gap_long, +gap_trans, +width model) and report each.
    #[arg(long)]
    pub stages: bool,
    /// Engine for NLSQ and rendering.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: Backend,
    /// Calibrated sensor file (complete; every command accepts it).
    #[arg(long)]
    pub out: PathBuf,
    /// Report directory: report.json (parameters with standard errors, correlations, error
    /// statistics, warnings) and the FOV error maps before and after (PNG).
    #[arg(long)]
    pub report: PathBuf,
}

/// Where the calibration residuals live.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Domain {
    Vector,
    Image,
}

/// One calibration pass, re-estimating the peaks once more when a parameter that shapes the
/// peak fit (pair spacing, gaps) moved, then calibrating again from there.
#[allow(clippy::too_many_arguments)]
fn calibrate_pass(
    ds: &Dataset,
    truths: &[Truth],
    start: &CalState,
    specs: &[ParamSpec],
    args: &CalibrateArgs,
    width: &WidthModel,
    engine: &Engine,
) -> Result<(CalibrationResult, Vec<Observation>)> {
    let (obs, _) = observations(ds, truths, &start.sensor, args.algorithm, width, engine)?;
    if obs.len() < 10 {
        bail!("only {} frames gave peak positions: cannot calibrate", obs.len());
    }
    let mut r = calibrate(start, specs, &obs, args.cost, args.solver, true)?;
    let mut obs = obs;
    if specs.iter().any(|p| p.refits_peaks) {
        eprintln!("calibrate: re-fitting peaks with the updated geometry");
        let (again, _) = observations(ds, truths, &r.state.sensor, args.algorithm, width, engine)?;
        r = calibrate(&r.state, specs, &again, args.cost, args.solver, true)?;
        // Before/after on the same frames: the start's errors on the final set.
        r.before = error_stats(start, &again);
        obs = again;
    }
    Ok((r, obs))
}

fn stage_specs(lab: bool) -> Vec<(&'static str, String)> {
    let mount = if lab { "tip_tilt,r1,r2" } else { "rx,ry" };
    let base = format!("rho_x,rho_y,phi,psi,h,{mount}");
    vec![
        ("base", base.clone()),
        ("refraction", format!("{base},n_glass")),
        ("long_gap", format!("{base},n_glass,gap_long")),
        ("trans_gap", format!("{base},n_glass,gap_long,gap_trans")),
        ("width_fit", format!("{base},n_glass,gap_long,gap_trans")),
    ]
}

/// Run `suncal calibrate`.
pub fn run(args: &CalibrateArgs, force: bool) -> Result<()> {
    let specs = parse_params(&args.params)?;
    check_outputs(&[("--out", &args.out), ("--report", &args.report)], force)?;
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
    let lab = truths.iter().any(|t| matches!(t, Truth::Platform(_)));
    let engine = super::engine(args.backend)?;
    let width = match &args.width_model {
        Some(p) => WidthModel::load(p, ds.sensor.pixels)?,
        None => WidthModel::default(),
    };
    let start = CalState::new(ds.sensor.clone());
    let mut stages = Vec::new();
    let (result, obs) = if args.domain == Domain::Image {
        let (obs, _) = observations(&ds, &truths, &start.sensor, args.algorithm, &width, &engine)?;
        let px = ds.sensor.pixels as usize;
        let frames: Vec<ImageObservation> = truths
            .iter()
            .enumerate()
            .map(|(i, t)| ImageObservation { id: i as u64, truth: *t, frame: ds.frames[i * px..(i + 1) * px].to_vec() })
            .collect();
        (calibrate_image(&start, &specs, &frames, &obs, &engine, true)?, obs)
    } else if args.stages {
        let mut state = start.clone();
        let mut last = None;
        for (name, list) in stage_specs(lab) {
            let sp = parse_params(&list)?;
            let w = if name == "width_fit" {
                let (_, est) = observations(&ds, &truths, &state.sensor, Algorithm::Centroid, &width, &engine)?;
                let samples = crate::widthfit::width_samples(&state.sensor, &ds.frames, &est);
                crate::widthfit::fit_width_model(&samples)?
            } else {
                width
            };
            eprintln!("calibrate: stage {name}: {list}");
            let (r, o) = calibrate_pass(&ds, &truths, &state, &sp, args, &w, &engine)?;
            stages.push(serde_json::json!({"stage": name, "params": list, "mean_error_rad": r.after.mean, "rms_error_rad": r.after.rms, "frames": o.len()}));
            state = r.state.clone();
            last = Some((r, o));
        }
        last.context("no stage ran")?
    } else {
        calibrate_pass(&ds, &truths, &start, &specs, args, &width, &engine)?
    };
    write_outputs(args, &ds, &start, &result, &obs, stages)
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
    let mut f = AtomicFile::create(&args.out.display().to_string())?;
    f.write_all(header.as_bytes())
        .and_then(|_| f.write_all(text.as_bytes()))
        .context("cannot write the sensor file")?;
    f.commit()?;
    let parameters: serde_json::Map<String, serde_json::Value> = r
        .specs
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let se = r.std_errors[k];
            (p.name.to_string(), serde_json::json!({"value": r.state.get(p.name), "start": start.get(p.name), "std_error": if se.is_finite() { Some(se) } else { None }}))
        })
        .collect();
    let report = serde_json::json!({
        "dataset": args.dataset.display().to_string(),
        "sensor_from": ds.sensor_from,
        "domain": format!("{:?}", args.domain).to_lowercase(),
        "algorithm": args.algorithm.name(),
        "solver": args.solver,
        "cost": args.cost,
        "frames_used": obs.len(),
        "frames_total": ds.n_frames,
        "iterations": r.iterations,
        "parameters": parameters,
        "correlations": { "names": r.specs.iter().map(|p| p.name).collect::<Vec<_>>(), "matrix": r.correlations },
        "mean_error_rad_before": r.before.mean,
        "mean_error_rad_after": r.after.mean,
        "before": r.before,
        "after": r.after,
        "warnings": r.warnings,
        "stages": &stages,
    });
    for w in &r.warnings {
        eprintln!("calibrate: warning: {w}");
    }
    let dir = &args.report;
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let mut f = AtomicFile::create(&dir.join("report.json").display().to_string())?;
    f.write_all(serde_json::to_string_pretty(&report)?.as_bytes()).context("cannot write the report")?;
    f.commit()?;
    // Before and after on one colour scale (mrad, as every error figure), so they compare at a glance.
    let maps: Vec<(&str, &str, MapPoints)> =
        [("fov_error_before.png", "before", start), ("fov_error_after.png", "after", &r.state)]
            .into_iter()
            .map(|(file, when, state)| (file, when, obs.iter().filter_map(|o| fov_point(state, o)).collect()))
            .collect();
    let all: Vec<(f64, f64, f64)> = maps.iter().flat_map(|m| m.2.iter().copied()).collect();
    let range = crate::plot::value_range(&all);
    for (file, when, pts) in &maps {
        let title = format!("Angular error over the FOV {when} calibration ({} frames)", pts.len());
        crate::plot::scatter_map_on(
            dir.join(file),
            &title,
            "zeta cos(azimuth) [deg]",
            "zeta sin(azimuth) [deg]",
            "error [mrad]",
            pts,
            range,
        )?;
    }
    say!(
        "calibrate: mean error {:.4e} -> {:.4e} rad over {} frames ({} iterations)",
        r.before.mean,
        r.after.mean,
        obs.len(),
        r.iterations
    );
    if !stages.is_empty() {
        say!("  stage        mean error [rad]   rms error [rad]   frames");
        for st in &stages {
            say!(
                "  {:<12} {:>16.4e}   {:>15.4e}   {:>6}",
                st["stage"].as_str().unwrap_or(""),
                st["mean_error_rad"].as_f64().unwrap_or(f64::NAN),
                st["rms_error_rad"].as_f64().unwrap_or(f64::NAN),
                st["frames"].as_u64().unwrap_or(0)
            );
        }
    }
    say!("  parameter         value          std error");
    for (k, p) in r.specs.iter().enumerate() {
        say!("  {:<12} {:>14.6e}   {:>12.3e}", p.name, r.state.get(p.name), r.std_errors[k]);
    }
    Ok(())
}

/// The points of one FOV map: `(x_deg, y_deg, error_mrad)`.
type MapPoints = Vec<(f64, f64, f64)>;

/// One FOV-map point: where the true sun is (zeta cos az, zeta sin az in degrees) and the error [mrad].
fn fov_point(state: &CalState, o: &Observation) -> Option<(f64, f64, f64)> {
    let t = state.true_sun(&o.truth);
    let e = state.angle_error(o)?;
    let zeta = t[0].hypot(t[1]).atan2(t[2]).to_degrees();
    let az = t[1].atan2(t[0]);
    Some((zeta * az.cos(), zeta * az.sin(), e * 1e3))
}
