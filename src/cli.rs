//! The `suncal` command line. Every failure becomes one line on stderr and a non-zero exit.

use crate::fieldpoints::annulus_points;
use crate::gpu::Backend;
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
    /// Render a synthetic dataset: frames.npy, frames_ideal.npy, truth.csv, manifest.json.
    Render(RenderArgs),
    /// Frames → peaks → sun vectors (centroid, NLSQ, linear phase), with statuses and errors.
    Estimate(crate::estimate::cli::EstimateArgs),
    /// Fit the peak-width model of chapter 3 (eq 3.4 quartic per family) to a dataset.
    WidthFit(crate::calibrate::cli::WidthFitArgs),
    /// Calibrate sensor and mounting parameters against a dataset's truth (vector or image domain).
    Calibrate(crate::calibrate::cli::CalibrateArgs),
    /// Precision test (chapter 4): motion limit, RMS and normalised RMS curves, precision map.
    Precision(crate::precision::cli::PrecisionArgs),
    /// Rate-sensing EKF (chapter 5): one sensor, or the four-case study with --cases.
    Ekf(crate::ekf::cli::EkfArgs),
    /// The main job on the embedded default sensor (grows with every stage of the pipeline).
    Demo {
        /// Where the demo writes its dataset (a temporary directory when omitted).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Engine for the batch stages.
        #[arg(long, value_enum, default_value = "auto")]
        backend: Backend,
    },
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

/// Arguments of `suncal render`.
#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// Sensor file (TOML); the embedded default SS-411 when omitted.
    #[arg(long)]
    pub sensor: Option<PathBuf>,
    /// Annulus field points: total count M (with --annuli and --fov-deg).
    #[arg(long, requires_all = ["annuli", "fov_deg"], conflicts_with_all = ["sun", "platform"])]
    pub points: Option<usize>,
    /// Annulus field points: number of annuli m.
    #[arg(long, requires = "points")]
    pub annuli: Option<usize>,
    /// Annulus field points: zeta_max [deg].
    #[arg(long = "fov-deg", requires = "points")]
    pub fov_deg: Option<f64>,
    /// Sun vectors in the sensor frame: CSV id,s0x,s0y,s0z.
    #[arg(long, conflicts_with = "platform")]
    pub sun: Option<String>,
    /// Lab platform commands: CSV id,a1_deg,a2_deg,a3_deg, seen through the sensor's [mounting].
    #[arg(long)]
    pub platform: Option<String>,
    /// Frames per field point, each with independent noise.
    #[arg(long, default_value_t = 1)]
    pub repeats: usize,
    /// Seed of the noise draws.
    #[arg(long)]
    pub seed: u64,
    /// Random draws on or off (off writes only frames_ideal.npy).
    #[arg(long, value_enum, default_value = "on")]
    pub noise: OnOff,
    /// Direct light only: no stray light, ghost, gain pattern, dark charge or bias.
    #[arg(long = "optics-only")]
    pub optics_only: bool,
    /// Multiply the disc sample counts (convergence checks).
    #[arg(long = "sample-scale", default_value_t = 1)]
    pub sample_scale: u32,
    /// Engine: a hardware GPU, else lavapipe, else the CPU (auto), or as named.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: Backend,
    /// Output dataset directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace an existing output directory.
    #[arg(long)]
    pub force: bool,
    /// Also write frames.png (16-bit greyscale, one row per frame).
    #[arg(long)]
    pub png: bool,
}

/// `on` / `off` switches.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum OnOff {
    On,
    Off,
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn progress(n: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::with_draw_target(Some(n), indicatif::ProgressDrawTarget::stderr());
    let style = indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {per_sec} eta {eta}")
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    bar.set_style(style.progress_chars("=> "));
    bar.set_message(what.to_string());
    bar
}

/// Benchmarks available to `suncal bench`.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum BenchTarget {
    /// Forward model: sun vectors per second.
    Forward,
    /// Renderer: frames per second, and cost as the sample counts grow.
    Render,
    /// Estimators: frames per second of centroid, NLSQ (CPU twin and GPU) and linear phase.
    Estimate,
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
        Command::Render(args) => crate::render::cli::render(&args),
        Command::Estimate(args) => crate::estimate::cli::run(&args),
        Command::WidthFit(args) => crate::calibrate::cli::width_fit(&args),
        Command::Calibrate(args) => crate::calibrate::cli::run(&args),
        Command::Precision(args) => crate::precision::cli::run(&args),
        Command::Ekf(args) => crate::ekf::cli::run(&args),
        Command::Demo { out, backend } => demo(out, backend),
        Command::Bench { what, n } => {
            if n == 0 {
                bail!("--n must be at least 1");
            }
            let report = match what {
                BenchTarget::Forward => crate::bench::bench_forward(n),
                BenchTarget::Render => crate::bench::bench_render(n),
                BenchTarget::Estimate => {
                    crate::estimate::bench::bench_estimate(n, &crate::render::cli::resolve_engine(Backend::Auto)?)
                }
            };
            println!("{report}");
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

/// Field points → forward → inverse on the default sensor, then an 800-point calibration set.
fn demo(out: Option<PathBuf>, backend: Backend) -> Result<()> {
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
    let tmp = tempdir_for_demo()?;
    let root = out.unwrap_or(tmp);
    std::fs::create_dir_all(&root).with_context(|| format!("{}: cannot create", root.display()))?;
    // A "manufactured" sensor: the nominal SS-411 with deviations of the size the thesis calibrates.
    let truth = demo_truth_sensor();
    let truth_file = root.join("manufactured.toml");
    std::fs::write(&truth_file, toml::to_string(&truth)?)
        .with_context(|| format!("{}: cannot write", truth_file.display()))?;
    let dir = root.join("calibration-set");
    let args = RenderArgs {
        sensor: Some(truth_file),
        points: Some(800),
        annuli: Some(12),
        fov_deg: Some(70.0),
        sun: None,
        platform: None,
        repeats: 1,
        seed: 1,
        noise: OnOff::On,
        optics_only: false,
        sample_scale: 1,
        backend,
        out: dir.clone(),
        force: true,
        png: true,
    };
    crate::render::cli::render(&args)?;
    println!("  rendered an 800-point calibration set of a manufactured sensor into {}", dir.display());
    demo_estimate_and_calibrate(&dir, &root, &truth, backend)
}

/// The nominal sensor with manufacturing deviations (what the demo calibrates back).
fn demo_truth_sensor() -> Sensor {
    let mut s = Sensor::ss411();
    s.rho_x += 4e-5;
    s.rho_y -= 3e-5;
    s.phi = 2e-3;
    s.psi += 3e-3;
    s.h += 5e-5;
    s.n_glass = 1.495;
    s.gap_long = 30e-6;
    s.gap_trans = 10e-6;
    s
}

fn demo_estimate_and_calibrate(
    dir: &std::path::Path,
    root: &std::path::Path,
    truth: &Sensor,
    backend: Backend,
) -> Result<()> {
    use crate::calibrate::{CalState, Cost, SolverKind};
    use crate::estimate::{estimate_frames, Algorithm, EstimateOptions, Status};
    let nominal = Sensor::ss411();
    let ds = crate::estimate::cli::load_dataset(
        dir,
        Some(std::path::Path::new("assets/ss411.toml")).filter(|p| p.exists()),
    )?;
    let ds = crate::estimate::cli::Dataset { sensor: nominal.clone(), ..ds };
    let truths = crate::calibrate::cli::dataset_truths(dir, &ds)?;
    let engine = crate::render::cli::resolve_engine(backend)?;
    println!("  estimates with the nominal sensor (mean / rms angular error):");
    for alg in Algorithm::ALL {
        let est = estimate_frames(&nominal, &ds.frames, &EstimateOptions::new(&nominal, alg), &engine)?;
        let (obs, _) =
            (crate::calibrate::cli::observations(&ds, &truths, &nominal, alg, &Default::default(), &engine)?, ());
        let st = crate::calibrate::error_stats(&CalState::new(nominal.clone()), &obs.0);
        let ok = est.iter().filter(|e| e.status == Status::Ok).count();
        println!(
            "    {:<13} {ok:>4}/{} ok   mean {:.3} mrad   rms {:.3} mrad",
            alg.name(),
            est.len(),
            st.mean * 1e3,
            st.rms * 1e3
        );
    }
    let specs = crate::calibrate::params::parse_params("rho_x,rho_y,phi,psi,h,n_glass,gap_long,gap_trans")?;
    let (obs, _) =
        crate::calibrate::cli::observations(&ds, &truths, &nominal, Algorithm::Nlsq, &Default::default(), &engine)?;
    let r = crate::calibrate::calibrate(
        &CalState::new(nominal.clone()),
        &specs,
        &obs,
        Cost::SumSq,
        SolverKind::GaussNewton,
        false,
    )?;
    let (obs2, _) = crate::calibrate::cli::observations(
        &ds,
        &truths,
        &r.state.sensor,
        Algorithm::Nlsq,
        &Default::default(),
        &engine,
    )?;
    let r = crate::calibrate::calibrate(&r.state, &specs, &obs2, Cost::SumSq, SolverKind::GaussNewton, false)?;
    let before = crate::calibrate::error_stats(&CalState::new(nominal.clone()), &obs2);
    println!(
        "  calibration (NLSQ peaks, Gauss-Newton, 8 parameters): mean error {:.3} -> {:.3} mrad",
        before.mean * 1e3,
        r.after.mean * 1e3
    );
    let want = CalState::new(truth.clone());
    for (k, p) in specs.iter().enumerate() {
        println!(
            "    {:<10} true {:>12.5e}  fitted {:>12.5e}  +- {:.1e}",
            p.name,
            want.get(p.name),
            r.state.get(p.name),
            r.std_errors[k]
        );
    }
    let out = root.join("calibrated.toml");
    std::fs::write(&out, toml::to_string(&r.state.to_sensor())?)
        .with_context(|| format!("{}: cannot write", out.display()))?;
    println!("  calibrated sensor written to {}", out.display());
    Ok(())
}

/// A per-process scratch directory for the demo's outputs.
fn tempdir_for_demo() -> Result<PathBuf> {
    let d = std::env::temp_dir().join(format!("suncal-demo-{}", std::process::id()));
    std::fs::create_dir_all(&d).with_context(|| format!("{}: cannot create", d.display()))?;
    Ok(d)
}
