//! `suncal precision`: render the precision set, estimate, test, write CSVs, PNGs and summary.json;
//! with `--map`, the same test at a grid of centres across the field of view.

use super::progress::Reporter;
use super::sensor_or_default;
use crate::engine::{Backend, Engine};
use crate::estimate::Algorithm;
use crate::io::{num, write_csv, AtomicFile};
use crate::precision::{build_set, parse_rings, run_test, PrecisionConfig, PrecisionSummary, DEFAULT_RINGS};
use crate::progress::Progress;
use crate::say;
use crate::Sensor;
use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::PathBuf;

/// Arguments of `suncal precision`.
#[derive(clap::Args, Debug)]
pub struct PrecisionArgs {
    /// Sensor file; the embedded default SS-411 when omitted.
    #[arg(long)]
    pub sensor: Option<PathBuf>,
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
    super::check_outputs(&[("--out", &args.out)], force)?;
    let engine = super::engine(args.backend)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}: cannot create", args.out.display()))?;
    let sum = run_test(&sensor, &cfg, args.algorithm, &engine)?;
    write_rings(&args.out.join("rings.csv"), &sum)?;
    plots(&args.out, &sum)?;
    let mut summary = serde_json::to_value(&sum)?;
    summary["center_deg"] = serde_json::json!([cfg.center.0.to_degrees(), cfg.center.1.to_degrees()]);
    summary["algorithm"] = serde_json::json!(args.algorithm.name());
    summary["backend"] = serde_json::json!(engine.name());
    if let Some(n) = args.map {
        summary["map"] = precision_map(&sensor, &cfg, args, n, &engine)?;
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

/// The precision map: the test at an n×n grid over the field of view (points outside it are
/// skipped), as motion-limit and RMS-at-offset maps.
fn precision_map(
    sensor: &Sensor,
    base: &PrecisionConfig,
    args: &PrecisionArgs,
    n: usize,
    engine: &Engine,
) -> Result<serde_json::Value> {
    if !(2..=25).contains(&n) {
        bail!("--map must be in 2..=25");
    }
    let lim = sensor.fov_half_angle().to_degrees() * 0.95;
    let at = args.map_offset_deg.to_radians();
    let k_at = base
        .rings
        .iter()
        .enumerate()
        .min_by(|a, b| (a.1 - at).abs().total_cmp(&(b.1 - at).abs()))
        .map(|(k, _)| k)
        .unwrap_or(0);
    let mut cells = Vec::new();
    let mut failed = Vec::new();
    let bar = Reporter::new();
    bar.start((n * n) as u64, "precision map");
    for i in 0..n {
        for j in 0..n {
            bar.advance(1);
            let (x, y) = (-lim + 2.0 * lim * i as f64 / (n - 1) as f64, -lim + 2.0 * lim * j as f64 / (n - 1) as f64);
            let zeta = x.hypot(y);
            if zeta > lim {
                continue;
            }
            let cfg = PrecisionConfig { center: (zeta.to_radians(), y.atan2(x)), controls: 0, ..base.clone() };
            // Every centre gets its own noise draws; a centre whose test fails stays on the map
            // (as a grey cross) and is counted, never dropped silently.
            let seed = base.seed.wrapping_add(1 + (i * n + j) as u64);
            let cfg = PrecisionConfig { seed, ..cfg };
            match run_test(sensor, &cfg, args.algorithm, engine) {
                Ok(s) => cells.push((x, y, s.motion_limit_interp_rad.unwrap_or(f64::NAN), s.rings[k_at].rms_rad)),
                Err(e) => {
                    failed.push(serde_json::json!({"x_deg": x, "y_deg": y, "error": format!("{e:#}")}));
                    cells.push((x, y, f64::NAN, f64::NAN));
                }
            }
        }
    }
    bar.finish();
    let out = &args.out;
    let ml: Vec<(f64, f64, f64)> = cells.iter().map(|c| (c.0, c.1, c.2)).collect();
    let rms: Vec<(f64, f64, f64)> = cells.iter().map(|c| (c.0, c.1, c.3)).collect();
    crate::plot::scatter_map(
        out.join("map_motion_limit.png"),
        "Smallest detectable motion over the FOV (interpolated)",
        "zeta cos(az) [deg]",
        "zeta sin(az) [deg]",
        "motion limit [rad]",
        &ml,
    )?;
    crate::plot::scatter_map(
        out.join("map_rms.png"),
        &format!("RMS error at the {:.2e} rad offset over the FOV", base.rings[k_at]),
        "zeta cos(az) [deg]",
        "zeta sin(az) [deg]",
        "RMS error [rad]",
        &rms,
    )?;
    let rows = cells.iter().map(|c| vec![num(c.0), num(c.1), num(c.2), num(c.3)]);
    write_csv(&out.join("map.csv").display().to_string(), &["x_deg", "y_deg", "motion_limit_rad", "rms_rad"], rows)?;
    Ok(serde_json::json!({"grid": n, "centres": cells.len(), "failed": failed, "rms_offset_rad": base.rings[k_at]}))
}
