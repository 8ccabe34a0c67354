//! The `suncal` command line. Every failure becomes one line on stderr and a non-zero exit.

use crate::fieldpoints::annulus_points;
use crate::io::{num, read_csv, write_csv};
use crate::mounting::LabMounting;
use crate::sensor::geometry::angle_between;
use crate::sensor::{load_sensor, GeometryError, Sensor, PEAK_NAMES};
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

/// Simulate, render and calibrate two-axis slit-mask digital sun sensors (SS-411 class).
#[derive(Parser, Debug)]
#[command(name = "suncal", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Sun vectors → the four logical peak positions (forward model, f64).
    Forward {
        /// Sensor file (TOML); the embedded default SS-411 when omitted.
        #[arg(long)]
        sensor: Option<PathBuf>,
        /// Input CSV with columns id,s0x,s0y,s0z (`-` for stdin).
        #[arg(long)]
        sun: String,
        /// Output CSV: id,m_x1,m_x2,m_y1,m_y2,peaks,status (`-` for stdout).
        #[arg(long)]
        out: String,
    },
    /// Peak positions → sun vectors (inverse model, f64).
    Inverse {
        /// Sensor file (TOML); the embedded default SS-411 when omitted.
        #[arg(long)]
        sensor: Option<PathBuf>,
        /// Input CSV with columns id,m_x1,m_x2,m_y1,m_y2 (`-` for stdin).
        #[arg(long)]
        peaks: String,
        /// Output CSV: id,s0x,s0y,s0z,status (`-` for stdout).
        #[arg(long)]
        out: String,
    },
    /// Calibration field points over the field of view (eq 2.35–2.39).
    Fieldpoints {
        /// Total number of points M, the centre sample included.
        #[arg(long)]
        points: usize,
        /// Number of annuli m.
        #[arg(long)]
        annuli: usize,
        /// Outer edge of the outermost annulus, zeta_max [deg].
        #[arg(long = "fov-deg")]
        fov_deg: f64,
        /// Output CSV: id,s0x,s0y,s0z,zeta_deg,azimuth_deg (`-` for stdout).
        #[arg(long)]
        out: String,
        /// Also write the platform commands that show each point: id,a1_deg,a2_deg,a3_deg.
        #[arg(long = "platform-out")]
        platform_out: Option<String>,
        /// Mounting for the platform commands (the sensor file's [mounting]); ideal when omitted.
        #[arg(long)]
        sensor: Option<PathBuf>,
    },
    /// The main job on the embedded default sensor (grows with every stage of the pipeline).
    Demo,
    /// Benchmarks (throughput of each backend, measured in one run).
    Bench {
        /// What to measure.
        #[arg(value_enum, default_value = "forward")]
        what: BenchTarget,
        /// Batch size.
        #[arg(long, default_value_t = 1_000_000)]
        n: usize,
    },
}

/// Benchmarks available to `suncal bench`.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum BenchTarget {
    Forward,
}

/// The sensor from a file, or the embedded default.
pub fn sensor_or_default(path: &Option<PathBuf>) -> Result<Sensor> {
    match path {
        Some(p) => Ok(load_sensor(p)?),
        None => Ok(Sensor::ss411()),
    }
}

/// Run one parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Forward { sensor, sun, out } => forward(&sensor_or_default(&sensor)?, &sun, &out),
        Command::Inverse { sensor, peaks, out } => inverse(&sensor_or_default(&sensor)?, &peaks, &out),
        Command::Fieldpoints { points, annuli, fov_deg, out, platform_out, sensor } => {
            let mounting = sensor_or_default(&sensor)?.mounting;
            fieldpoints(points, annuli, fov_deg, &out, platform_out.as_deref(), &mounting)
        }
        Command::Demo => demo(),
        Command::Bench { what: BenchTarget::Forward, n } => {
            if n == 0 {
                bail!("--n must be at least 1");
            }
            eprintln!("{}", crate::bench::bench_forward(n));
            Ok(())
        }
    }
}

fn forward(sensor: &Sensor, sun: &str, out: &str) -> Result<()> {
    let t = read_csv(sun)?;
    let ids = t.ids()?;
    let suns = t.f64_columns(["s0x", "s0y", "s0z"])?;
    let rows = ids.iter().zip(&suns).map(|(id, &s)| forward_row(*id, sensor.forward(s)));
    write_csv(out, &["id", "m_x1", "m_x2", "m_y1", "m_y2", "peaks", "status"], rows)?;
    Ok(())
}

fn forward_row(id: u64, r: Result<crate::sensor::PeakSet, GeometryError>) -> Vec<String> {
    let mut row = vec![id.to_string()];
    match r {
        Ok(p) => {
            row.extend(p.positions().map(num));
            row.extend([p.physical_count().to_string(), "ok".into()]);
        }
        Err(e) => {
            row.extend(std::iter::repeat_n(String::new(), 4));
            row.extend(["0".into(), e.status().into()]);
        }
    }
    row
}

fn inverse(sensor: &Sensor, peaks: &str, out: &str) -> Result<()> {
    let t = read_csv(peaks)?;
    let ids = t.ids()?;
    let m = t.f64_columns(PEAK_NAMES)?;
    let rows = ids.iter().zip(&m).map(|(id, &m)| {
        let mut row = vec![id.to_string()];
        match sensor.inverse(m) {
            Ok(s) => row.extend(s.map(num).into_iter().chain(["ok".to_string()])),
            Err(e) => row.extend(["", "", ""].map(String::from).into_iter().chain([e.status().to_string()])),
        }
        row
    });
    write_csv(out, &["id", "s0x", "s0y", "s0z", "status"], rows)?;
    Ok(())
}

fn fieldpoints(
    points: usize,
    annuli: usize,
    fov_deg: f64,
    out: &str,
    platform_out: Option<&str>,
    mounting: &LabMounting,
) -> Result<()> {
    if !fov_deg.is_finite() {
        bail!("--fov-deg must be a finite angle in degrees");
    }
    let pts = annulus_points(points, annuli, fov_deg.to_radians())?;
    let rows = pts.iter().map(|p| {
        let mut r = vec![p.id.to_string()];
        r.extend(p.s0.map(num));
        r.extend([num(p.zeta.to_degrees()), num(p.azimuth.to_degrees())]);
        r
    });
    write_csv(out, &["id", "s0x", "s0y", "s0z", "zeta_deg", "azimuth_deg"], rows)?;
    if let Some(path) = platform_out {
        let mut rows = Vec::with_capacity(pts.len());
        for p in &pts {
            let c = mounting
                .command_for(p.s0, 0.0)
                .with_context(|| format!("field point {}: no platform command reaches it", p.id))?;
            rows.push(vec![p.id.to_string(), num(c.a1.to_degrees()), num(c.a2.to_degrees()), num(c.a3.to_degrees())]);
        }
        write_csv(path, &["id", "a1_deg", "a2_deg", "a3_deg"], rows)?;
    }
    Ok(())
}

/// Field points → forward → inverse on the default sensor, with a summary.
fn demo() -> Result<()> {
    let sensor = Sensor::ss411();
    let pts = annulus_points(800, 12, sensor.fov_half_angle())?;
    let mut statuses = std::collections::BTreeMap::<&str, usize>::new();
    let (mut three, mut worst) = (0usize, 0.0f64);
    for p in &pts {
        match sensor.forward(p.s0) {
            Ok(peaks) => {
                *statuses.entry("ok").or_default() += 1;
                three += (peaks.physical_count() == 3) as usize;
                let back = sensor.inverse(peaks.positions())?;
                worst = worst.max(angle_between(p.s0, back));
            }
            Err(e) => *statuses.entry(e.status()).or_default() += 1,
        }
    }
    println!("suncal demo: default sensor (assets/ss411.toml), {} field points, 12 annuli, 70 deg", pts.len());
    for (k, v) in &statuses {
        println!("  status {k:<14} {v}");
    }
    println!("  three-peak images  {three}");
    println!("  round trip (field points -> forward -> inverse): max angle error {worst:.3e} rad");
    Ok(())
}
