//! `suncal calibrate` and `suncal width-fit`.

use super::image::{calibrate_image, ImageObservation};
use super::params::{parse_params, CalState, ParamSpec};
use super::{calibrate, error_stats, CalibrationResult, Cost, Observation, SolverKind, Truth};
use crate::estimate::cli::{load_dataset, Dataset};
use crate::estimate::width_model::WidthModel;
use crate::estimate::{estimate_frames, Algorithm, EstimateOptions, FrameEstimate, Status};
use crate::gpu::{Backend, Engine};
use crate::io::{read_csv, AtomicFile};
use crate::mounting::PlatformCommand;
use crate::Sensor;
use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Arguments of `suncal calibrate`.
#[derive(clap::Args, Debug)]
pub struct CalibrateArgs {
    /// Dataset directory (frames.npy, truth.csv, manifest.json).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Starting sensor; by default the dataset manifest's.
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
    /// Report (JSON): parameters with standard errors, correlations, error statistics, warnings.
    #[arg(long)]
    pub report: PathBuf,
    /// Also write FOV error maps before/after (PNG) into this directory.
    #[arg(long)]
    pub plots: Option<PathBuf>,
}

/// Where the calibration residuals live.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Domain {
    Vector,
    Image,
}

/// Arguments of `suncal width-fit`.
#[derive(clap::Args, Debug)]
pub struct WidthFitArgs {
    /// Dataset directory.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Sensor; by default the dataset manifest's.
    #[arg(long)]
    pub sensor: Option<PathBuf>,
    /// Width-model TOML to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Plot of widths by array position (PNG); beside --out when omitted.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// The truths of a dataset: platform commands when truth.csv has them, else sun vectors.
pub fn dataset_truths(dir: &Path, ds: &Dataset) -> Result<Vec<Truth>> {
    let path = dir.join("truth.csv");
    let t = read_csv(path.to_str().unwrap_or_default())?;
    if t.len() != ds.n_frames {
        bail!("{}: {} rows for {} frames", t.file, t.len(), ds.n_frames);
    }
    if t.has_column("a1_deg") {
        let c = t.f64_columns(["a1_deg", "a2_deg", "a3_deg"])?;
        return Ok(c
            .iter()
            .map(|a| {
                Truth::Platform(PlatformCommand { a1: a[0].to_radians(), a2: a[1].to_radians(), a3: a[2].to_radians() })
            })
            .collect());
    }
    let s = t.f64_columns(["s0x", "s0y", "s0z"])?;
    Ok(s.into_iter().map(Truth::Sun).collect())
}

/// Peak positions of every frame under `sensor` (frames whose estimate failed are left out).
pub fn observations(
    ds: &Dataset,
    truths: &[Truth],
    sensor: &Sensor,
    algorithm: Algorithm,
    width: &WidthModel,
    engine: &Engine,
) -> Result<(Vec<Observation>, Vec<FrameEstimate>)> {
    let mut opts = EstimateOptions::new(sensor, algorithm);
    opts.width = *width;
    let est = estimate_frames(sensor, &ds.frames, &opts, engine)?;
    let obs = est
        .iter()
        .zip(truths)
        .enumerate()
        .filter_map(|(i, (e, t))| match (e.status, e.m) {
            (Status::Ok, Some(m)) => Some(Observation { id: i as u64, m, truth: *t }),
            _ => None,
        })
        .collect();
    Ok((obs, est))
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
pub fn run(args: &CalibrateArgs) -> Result<()> {
    let ds = load_dataset(&args.dataset, args.sensor.as_deref())?;
    let truths = dataset_truths(&args.dataset, &ds)?;
    let lab = truths.iter().any(|t| matches!(t, Truth::Platform(_)));
    let specs = parse_params(&args.params)?;
    let engine = crate::render::cli::resolve_engine(args.backend)?;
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
        "stages": stages,
    });
    for w in &r.warnings {
        eprintln!("calibrate: warning: {w}");
    }
    let mut f = AtomicFile::create(&args.report.display().to_string())?;
    f.write_all(serde_json::to_string_pretty(&report)?.as_bytes()).context("cannot write the report")?;
    f.commit()?;
    if let Some(dir) = &args.plots {
        std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
        for (name, state) in [("fov_error_before.png", start), ("fov_error_after.png", &r.state)] {
            let pts: Vec<(f64, f64, f64)> = obs.iter().filter_map(|o| fov_point(state, o)).collect();
            crate::plot::scatter_map(
                dir.join(name),
                name.trim_end_matches(".png"),
                "zeta cos(az) [deg]",
                "zeta sin(az) [deg]",
                "error [rad]",
                &pts,
            )?;
        }
    }
    eprintln!(
        "calibrate: mean error {:.4e} -> {:.4e} rad over {} frames ({} iterations)",
        r.before.mean,
        r.after.mean,
        obs.len(),
        r.iterations
    );
    Ok(())
}

/// One FOV-map point: where the true sun is (zeta cos az, zeta sin az in degrees) and the error.
fn fov_point(state: &CalState, o: &Observation) -> Option<(f64, f64, f64)> {
    let t = state.true_sun(&o.truth);
    let e = state.angle_error(o)?;
    let zeta = t[0].hypot(t[1]).atan2(t[2]).to_degrees();
    let az = t[1].atan2(t[0]);
    Some((zeta * az.cos(), zeta * az.sin(), e))
}

/// Run `suncal width-fit`.
pub fn width_fit(args: &WidthFitArgs) -> Result<()> {
    let ds = load_dataset(&args.dataset, args.sensor.as_deref())?;
    let engine = Engine::Cpu;
    let opts = EstimateOptions::new(&ds.sensor, Algorithm::Centroid);
    let est = estimate_frames(&ds.sensor, &ds.frames, &opts, &engine)?;
    let samples = crate::widthfit::width_samples(&ds.sensor, &ds.frames, &est);
    let model = crate::widthfit::fit_width_model(&samples)?;
    let mut f = AtomicFile::create(&args.out.display().to_string())?;
    f.write_all(model.to_toml().as_bytes()).context("cannot write the width model")?;
    f.commit()?;
    let plot = args.plot.clone().unwrap_or_else(|| args.out.with_extension("png"));
    crate::widthfit::plot_widths(&plot, &samples, &model, ds.sensor.pixels)?;
    eprintln!(
        "width-fit: {} peaks; x: sigma = {:.3e}(x-{:.2})^4 + {:.3e}(x-{:.2})^2 + {:.4}; y: sigma = {:.3e}(x-{:.2})^4 + {:.3e}(x-{:.2})^2 + {:.4}",
        samples.len(),
        model.x.a,
        model.x.x0,
        model.x.b,
        model.x.x0,
        model.x.c,
        model.y.a,
        model.y.x0,
        model.y.b,
        model.y.x0,
        model.y.c
    );
    Ok(())
}
