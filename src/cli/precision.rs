//! `suncal precision`: render the precision set, estimate, test, write CSVs, PNGs (Figs 4.1–4.3,
//! 4.5–4.8) and summary.json; with `--estimate-sensor`, frames rendered with the true sensor are
//! estimated with another (the chapter-4 calibration-bias setting); with `--map`, the same test at
//! a grid of centres across the field of view.

use super::progress::Reporter;
use super::sensor_or_default;
use crate::engine::{Backend, Engine};
use crate::estimate::Algorithm;
use crate::io::{num, write_csv, AtomicFile};
use crate::precision::{
    build_set, error_points, parse_rings, run_test, PrecisionConfig, PrecisionRun, PrecisionSummary, DEFAULT_RINGS,
};
use crate::say;
use crate::Sensor;
use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::PathBuf;

/// Arguments of `suncal precision`.
// The fields' docs are `--help` text, plain and not markdown: a `[deg]` there is a unit.
#[allow(rustdoc::broken_intra_doc_links)]
#[derive(clap::Args, Debug)]
pub struct PrecisionArgs {
    /// Sensor that renders the frames (the true one): a file or a preset (`ss411`, `ss256`);
    /// the embedded SS-411 when omitted.
    #[arg(long)]
    pub sensor: Option<PathBuf>,
    /// Sensor the estimator believes (file or preset), when it is not the true one: the
    /// chapter-4 calibration-bias setting (frames of the true sensor, estimated with a nominal
    /// or calibrated one). Default: the --sensor itself.
    #[arg(long = "estimate-sensor")]
    pub estimate_sensor: Option<PathBuf>,
    /// Centre of the test: off-boresight angle and azimuth [deg], e.g. `20,45`.
    #[arg(long = "center-deg", allow_hyphen_values = true)]
    pub center_deg: String,
    /// Images of the centre point (reference set).
    #[arg(long, default_value_t = 100)]
    pub repeats: usize,
    /// Rings: comma-separated STEP/MAX segments in degrees.
    #[arg(long, default_value = DEFAULT_RINGS)]
    pub rings: String,
    /// Points per ring.
    #[arg(long = "ring-points", default_value_t = 20)]
    pub ring_points: usize,
    /// Zero-offset control rings for the false-alarm rate.
    #[arg(long, default_value_t = 100)]
    pub controls: usize,
    /// Confidence at which motion counts as detected.
    #[arg(long, default_value_t = 0.95)]
    pub confidence: f64,
    /// Platform positioning error, rms per axis [deg].
    #[arg(long = "platform-sigma-deg", default_value_t = 0.0)]
    pub platform_sigma_deg: f64,
    /// Estimator.
    #[arg(long, value_enum, default_value = "nlsq")]
    pub algorithm: Algorithm,
    /// Seed of the render noise and the platform error.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Engine for rendering and NLSQ.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: Backend,
    /// Also run the test at an N×N grid of centres over the field of view (the precision map).
    #[arg(long)]
    pub map: Option<usize>,
    /// Ring offset [deg] at which the map reports the RMS error.
    #[arg(long = "map-offset-deg", default_value_t = 0.1)]
    pub map_offset_deg: f64,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
}

fn parse_center(s: &str) -> Result<(f64, f64)> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let v: Vec<f64> = parts.iter().filter_map(|p| p.parse::<f64>().ok()).filter(|v| v.is_finite()).collect();
    if parts.len() != 2 || v.len() != 2 {
        bail!("--center-deg must be ZETA,AZ in degrees (got `{s}`)");
    }
    Ok((v[0].to_radians(), v[1].to_radians()))
}

/// Run `suncal precision`.
pub fn run(args: &PrecisionArgs, force: bool) -> Result<()> {
    let sensor = sensor_or_default(&args.sensor)?;
    let estimate_with = match &args.estimate_sensor {
        Some(p) => crate::sensor::load_sensor(p).with_context(|| "--estimate-sensor")?,
        None => sensor.clone(),
    };
    if !(args.platform_sigma_deg >= 0.0 && args.platform_sigma_deg < 1.0) {
        bail!("--platform-sigma-deg must be in [0, 1)");
    }
    let cfg = PrecisionConfig {
        center: parse_center(&args.center_deg)?,
        repeats: args.repeats,
        rings: parse_rings(&args.rings)?,
        ring_points: args.ring_points,
        controls: args.controls,
        confidence: args.confidence,
        platform_sigma: args.platform_sigma_deg.to_radians(),
        seed: args.seed,
    };
    build_set(&cfg, &sensor)?; // validate before choosing an engine
    if let Some(n) = args.map.filter(|n| !(2..=25).contains(n)) {
        bail!("--map must be in 2..=25, got {n}");
    }
    super::check_outputs(&[("--out", &args.out)], force)?;
    let engine = super::engine(args.backend)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}: cannot create", args.out.display()))?;
    let run = run_test(&sensor, &estimate_with, &cfg, args.algorithm, &engine)?;
    let sum = &run.summary;
    write_rings(&args.out.join("rings.csv"), sum)?;
    plots(&args.out, sum)?;
    error_figures(&args.out, &cfg, &run)?;
    let mut summary = serde_json::to_value(sum)?;
    summary["center_deg"] = serde_json::json!([cfg.center.0.to_degrees(), cfg.center.1.to_degrees()]);
    summary["algorithm"] = serde_json::json!(args.algorithm.name());
    summary["backend"] = serde_json::json!(engine.name());
    summary["estimate_sensor"] = serde_json::json!(args.estimate_sensor.as_ref().map(|p| p.display().to_string()));
    if let Some(n) = args.map {
        summary["map"] = precision_map(&sensor, &estimate_with, &cfg, args, n, &engine)?;
    }
    let mut f = AtomicFile::create(&args.out.join("summary.json").display().to_string())?;
    f.write_all(serde_json::to_string_pretty(&summary)?.as_bytes()).context("summary.json")?;
    f.commit()?;
    match sum.motion_limit_rad {
        Some(l) => say!(
            "precision: motion limit {l:.3e} rad at {:.0}% confidence (interpolated {:.3e}); false alarms {:.1}%",
            100.0 * cfg.confidence,
            sum.motion_limit_interp_rad.unwrap_or(f64::NAN),
            100.0 * sum.false_alarm_rate.unwrap_or(f64::NAN)
        ),
        None => say!("precision: no ring detected motion at {:.0}% confidence", 100.0 * cfg.confidence),
    }
    if let Some(failed) = summary.get("map").and_then(|m| m["failed"].as_array()).filter(|f| !f.is_empty()) {
        say!("precision map: {} centre(s) failed (grey crosses; map.csv and summary.json say why):", failed.len());
        for f in failed {
            say!(
                "  {:.2},{:.2} deg: {}",
                f["x_deg"].as_f64().unwrap_or(f64::NAN),
                f["y_deg"].as_f64().unwrap_or(f64::NAN),
                f["error"].as_str().unwrap_or("")
            );
        }
    }
    Ok(())
}

fn write_rings(path: &std::path::Path, s: &PrecisionSummary) -> Result<()> {
    let header = [
        "offset_rad",
        "offset_deg",
        "n",
        "mean_angle_rad",
        "t",
        "dof",
        "confidence",
        "detected",
        "rms_rad",
        "rms_raw_rad",
        "nrms",
    ];
    let rows = s.rings.iter().map(|r| {
        vec![
            num(r.offset_rad),
            num(r.offset_rad.to_degrees()),
            r.n.to_string(),
            num(r.mean_angle_rad),
            num(r.welch.t),
            num(r.welch.dof),
            num(r.welch.confidence),
            r.detected.to_string(),
            num(r.rms_rad),
            num(r.rms_raw_rad),
            num(r.nrms),
        ]
    });
    write_csv(&path.display().to_string(), &header, rows)?;
    Ok(())
}

fn plots(dir: &std::path::Path, s: &PrecisionSummary) -> Result<()> {
    let pts = |f: &dyn Fn(&crate::precision::RingResult) -> f64| {
        s.rings.iter().map(|r| (r.offset_rad.log10(), f(r))).collect::<Vec<_>>()
    };
    let threshold =
        vec![(s.rings[0].offset_rad.log10(), s.confidence), (s.rings.last().unwrap().offset_rad.log10(), s.confidence)];
    crate::plot::line_plot(
        dir.join("motion_confidence.png"),
        "Confidence that motion occurred (Fig 4.1)",
        "log10 offset [rad]",
        "confidence",
        &[("Welch one-sided", pts(&|r| r.welch.confidence)), ("threshold", threshold)],
        false,
    )?;
    crate::plot::line_plot(
        dir.join("rms.png"),
        "RMS error after bias removal (Figs 4.5-4.6)",
        "log10 offset [rad]",
        "RMS error [rad]",
        &[("bias removed", pts(&|r| r.rms_rad)), ("raw", pts(&|r| r.rms_raw_rad))],
        true,
    )?;
    crate::plot::line_plot(
        dir.join("nrms.png"),
        "Offset-normalised RMS error (Figs 4.7-4.8)",
        "log10 offset [rad]",
        "RMS / offset",
        &[("normalised RMS", pts(&|r| r.nrms))],
        true,
    )?;
    Ok(())
}

/// Figs 4.2 and 4.3: every ring frame's estimate minus truth in the tangent plane at its truth
/// [mrad], before and after its ring's best-rotation bias removal, and `errors.csv` with the
/// same points in rad.
fn error_figures(dir: &std::path::Path, cfg: &PrecisionConfig, run: &PrecisionRun) -> Result<()> {
    let pts = error_points(cfg, &run.set, &run.est);
    if pts.is_empty() {
        return Ok(());
    }
    let rms = |f: &dyn Fn(&crate::precision::ErrorPoint) -> [f64; 2]| {
        (pts.iter().map(|p| f(p)[0].powi(2) + f(p)[1].powi(2)).sum::<f64>() / pts.len() as f64).sqrt()
    };
    let (rb, ra) = (rms(&|p| p.before), rms(&|p| p.after));
    let mrad = |f: &dyn Fn(&crate::precision::ErrorPoint) -> [f64; 2]| -> Vec<(f64, f64)> {
        pts.iter().map(|p| (1e3 * f(p)[0], 1e3 * f(p)[1])).collect()
    };
    let label = |what: &str, r: f64| format!("{what}: {} ring frames, rms {:.3} mrad", pts.len(), 1e3 * r);
    crate::plot::scatter_plot(
        dir.join("errors_before.png"),
        "Estimate minus truth before bias removal (Fig 4.2)",
        "tangent e1 [mrad]",
        "tangent e2 [mrad]",
        &[(&label("before bias removal", rb), mrad(&|p| p.before))],
        false,
    )?;
    crate::plot::scatter_plot(
        dir.join("errors_after.png"),
        "Estimate minus truth after bias removal (Fig 4.3)",
        "tangent e1 [mrad]",
        "tangent e2 [mrad]",
        &[(&label("after per-ring best rotation", ra), mrad(&|p| p.after))],
        false,
    )?;
    let rows = pts.iter().map(|p| {
        vec![
            p.ring.to_string(),
            num(cfg.rings[p.ring]),
            num(p.before[0]),
            num(p.before[1]),
            num(p.after[0]),
            num(p.after[1]),
        ]
    });
    write_csv(
        &dir.join("errors.csv").display().to_string(),
        &["ring", "offset_rad", "before_e1_rad", "before_e2_rad", "after_e1_rad", "after_e2_rad"],
        rows,
    )?;
    Ok(())
}

/// The precision map: the test at an n×n grid over the field of view (points outside it are
/// skipped), each centre with fresh noise, as motion-limit and RMS-at-offset maps; failed
/// centres stay on the maps as grey crosses and are listed.
fn precision_map(
    sensor: &Sensor,
    estimate_with: &Sensor,
    base: &PrecisionConfig,
    args: &PrecisionArgs,
    n: usize,
    engine: &Engine,
) -> Result<serde_json::Value> {
    let at = args.map_offset_deg.to_radians();
    let k_at = base
        .rings
        .iter()
        .enumerate()
        .min_by(|a, b| (a.1 - at).abs().total_cmp(&(b.1 - at).abs()))
        .map(|(k, _)| k)
        .unwrap_or(0);
    let bar = Reporter::new();
    let cells = crate::precision::precision_map(sensor, estimate_with, base, args.algorithm, engine, n, k_at, &bar)?;
    let value = |c: &crate::precision::MapCell| match &c.result {
        Ok((ml, rms)) => (ml.unwrap_or(f64::NAN), *rms),
        Err(_) => (f64::NAN, f64::NAN),
    };
    let out = &args.out;
    let ml: Vec<(f64, f64, f64)> = cells.iter().map(|c| (c.x_deg, c.y_deg, 1e3 * value(c).0)).collect();
    let rms: Vec<(f64, f64, f64)> = cells.iter().map(|c| (c.x_deg, c.y_deg, 1e3 * value(c).1)).collect();
    crate::plot::scatter_map(
        out.join("map_motion_limit.png"),
        "Smallest detectable motion over the FOV (interpolated; grey: failed)",
        "zeta cos(az) [deg]",
        "zeta sin(az) [deg]",
        "motion limit [mrad]",
        &ml,
    )?;
    crate::plot::scatter_map(
        out.join("map_rms.png"),
        &format!("RMS error at the {:.2e} rad offset over the FOV (grey: failed)", base.rings[k_at]),
        "zeta cos(az) [deg]",
        "zeta sin(az) [deg]",
        "RMS error [mrad]",
        &rms,
    )?;
    let rows = cells.iter().map(|c| {
        let (ml, rms) = value(c);
        let err = c.result.as_ref().err().map(|e| e.replace(',', ";")).unwrap_or_default();
        vec![num(c.x_deg), num(c.y_deg), c.seed.to_string(), num(ml), num(rms), err]
    });
    write_csv(
        &out.join("map.csv").display().to_string(),
        &["x_deg", "y_deg", "seed", "motion_limit_rad", "rms_rad", "error"],
        rows,
    )?;
    let failed: Vec<serde_json::Value> = cells
        .iter()
        .filter_map(|c| {
            let e = c.result.as_ref().err()?;
            Some(serde_json::json!({"x_deg": c.x_deg, "y_deg": c.y_deg, "seed": c.seed, "error": e}))
        })
        .collect();
    Ok(serde_json::json!({"grid": n, "centres": cells.len(), "failed": failed, "rms_offset_rad": base.rings[k_at]}))
}
