//! The `suncal` command line: one file per command, the only layer that prints or draws
//! progress. Conventions shared by every command:
//! - results a user pipes (summary tables, final numbers) go to stdout, logs and progress to
//!   stderr; when `--out -` puts the data itself on stdout, the summary goes to stderr;
//! - `--out` is the main output, `--report` a directory of human-facing material (summary
//!   files and figures); an existing output is never replaced without `--force`;
//! - `--backend auto` is one rule ([`crate::engine`]), logged once;
//! - errors are one line naming the file, key or row, with a non-zero exit; a closed pipe
//!   (`| head`) ends quietly with exit 0.
#![allow(clippy::print_stdout, clippy::print_stderr)]

pub mod args;
pub mod bench;
pub mod bench_calibrate;
pub mod bench_image;
pub mod calibrate;
pub mod children;
pub mod demo;
pub mod ekf;
pub mod estimate;
pub mod fieldpoints;
pub mod forward;
pub mod inverse;
pub mod precision;
pub mod progress;
pub mod render;
pub mod sweep;
pub mod widthfit;

use crate::engine::{Backend, Engine};
use crate::sensor::{load_sensor, Sensor};
use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Simulate, render and calibrate two-axis slit-mask digital sun sensors (SS-411 class).
///
/// --backend (render, estimate, calibrate, precision, sweep, demo): `auto` runs on a hardware GPU when
/// there is one and on the CPU twins otherwise; a software adapter (lavapipe) only with `gpu`.
#[derive(Parser, Debug)]
#[command(name = "suncal", version, about, long_about = None)]
pub struct Cli {
    /// Replace outputs that already exist (without it, an existing output is an error).
    #[arg(long, global = true)]
    pub force: bool,
    /// Remove the temporaries that killed runs left beside an output (`.NAME.tmp-PID`,
    /// `.NAME.old-PID` whose process is gone); without it they are only reported.
    #[arg(long = "remove-stale", global = true)]
    pub remove_stale: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Sun vectors → the four logical peak positions (forward model, f64).
    Forward(forward::ForwardArgs),
    /// Peak positions → sun vectors (inverse model, f64).
    Inverse(inverse::InverseArgs),
    /// Calibration field points over the field of view (eq 2.35–2.39).
    Fieldpoints(fieldpoints::FieldpointsArgs),
    /// Render a synthetic dataset: frames.npy, frames_ideal.npy, truth.csv, manifest.json.
    Render(render::RenderArgs),
    /// Frames → peaks → sun vectors (centroid, NLSQ, linear phase), with statuses and errors.
    Estimate(estimate::EstimateArgs),
    /// Fit the peak-width model of chapter 3 (eq 3.4 quartic per family) to a dataset.
    WidthFit(widthfit::WidthFitArgs),
    /// Calibrate sensor and mounting parameters against a dataset's truth (vector or image domain).
    Calibrate(calibrate::CalibrateArgs),
    /// Precision test (chapter 4): motion limit, RMS and normalised RMS curves, precision map.
    Precision(precision::PrecisionArgs),
    /// Rate-sensing EKF (chapter 5): one sensor, or the four-case study with --cases.
    Ekf(ekf::EkfArgs),
    /// Parameter sweeps and Monte Carlo tolerance studies (shards, resume, merge, sensitivity).
    Sweep(sweep::SweepArgs),
    /// The main job on the embedded default sensor (grows with every stage of the pipeline).
    Demo(demo::DemoArgs),
    /// Benchmarks (throughput of each backend, measured in one run).
    Bench(bench::BenchArgs),
}

/// Run one parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    let force = cli.force;
    REMOVE_STALE.store(cli.remove_stale, std::sync::atomic::Ordering::SeqCst);
    match cli.command {
        Command::Forward(a) => forward::run(&a, force),
        Command::Inverse(a) => inverse::run(&a, force),
        Command::Fieldpoints(a) => fieldpoints::run(&a, force),
        Command::Render(a) => render::run(&a, force),
        Command::Estimate(a) => estimate::run(&a, force),
        Command::WidthFit(a) => widthfit::run(&a, force),
        Command::Calibrate(a) => calibrate::run(&a, force),
        Command::Precision(a) => precision::run(&a, force),
        Command::Ekf(a) => ekf::run(&a, force),
        Command::Sweep(a) => sweep::run(&a, force),
        Command::Demo(a) => demo::run(&a, force),
        Command::Bench(a) => bench::run(&a),
    }
}

/// The sensor from a file, a preset name (`ss411`, `ss256`; [`load_sensor`]), or the embedded
/// default SS-411.
pub fn sensor_or_default(path: &Option<PathBuf>) -> Result<Sensor> {
    match path {
        Some(p) => Ok(load_sensor(p)?),
        None => Ok(Sensor::ss411()),
    }
}

/// Resolve `--backend` by the engine's one rule and log the choice once.
pub fn engine(backend: Backend) -> Result<Engine> {
    quiet_mesa();
    let (engine, choice) = Engine::resolve(backend)?;
    eprintln!("suncal: {choice}");
    Ok(engine)
}

/// Mesa's Vulkan loader warns on stderr when `XDG_RUNTIME_DIR` is unset (headless CI, Slurm);
/// a compute-only run needs no runtime directory, so point it at a private one before wgpu starts:
/// one per user, made once and reused (a directory per run would pile up in the temp directory
/// over a cluster's jobs), and only if it is a real directory of ours that no one else can enter.
pub fn quiet_mesa() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
            if let Some(dir) = private_runtime_dir() {
                // SAFETY of the env write: called before any engine thread exists (first use).
                std::env::set_var("XDG_RUNTIME_DIR", &dir);
            }
        }
    });
}

#[cfg(unix)]
fn private_runtime_dir() -> Option<PathBuf> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
    // SAFETY: geteuid has no preconditions and cannot fail.
    let uid = unsafe { libc::geteuid() };
    let dir = std::env::temp_dir().join(format!("suncal-runtime-{uid}"));
    let _ = std::fs::DirBuilder::new().mode(0o700).create(&dir);
    // Not followed through a link, and refused unless ours alone: another user's directory (or a
    // link planted under this name) is not taken.
    let meta = std::fs::symlink_metadata(&dir).ok()?;
    (meta.is_dir() && meta.uid() == uid && meta.permissions().mode() & 0o077 == 0).then_some(dir)
}

#[cfg(not(unix))]
fn private_runtime_dir() -> Option<PathBuf> {
    None
}

/// The global `--remove-stale`, set once by [`run`].
static REMOVE_STALE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Report (or with `--remove-stale` remove) what killed runs left beside `p`.
fn stale_beside(p: &Path) -> Result<()> {
    for s in crate::dataset::stale_temporaries(p) {
        if REMOVE_STALE.load(std::sync::atomic::Ordering::SeqCst) {
            let r = if s.is_dir() { std::fs::remove_dir_all(&s) } else { std::fs::remove_file(&s) };
            r.map_err(|e| anyhow::anyhow!("{}: cannot remove: {e}", s.display()))?;
            eprintln!("suncal: removed {}, left by an interrupted run", s.display());
        } else {
            eprintln!(
                "suncal: {} is left by an interrupted run (its process is gone); --remove-stale removes it",
                s.display()
            );
        }
    }
    Ok(())
}

/// Refuse to replace existing outputs unless `--force`, and refuse two outputs on one path;
/// report the temporaries killed runs left beside each (see `--remove-stale`).
/// `-` (stdout) is never an existing output.
pub fn check_outputs(outputs: &[(&str, &Path)], force: bool) -> Result<()> {
    for (k, (name, p)) in outputs.iter().enumerate() {
        if p.as_os_str() == "-" {
            continue;
        }
        stale_beside(p)?;
        // The folders an output names are made when it is written; a file in their place
        // would fail only then, after the work.
        if let Some(blocked) = p.ancestors().skip(1).find(|a| !a.as_os_str().is_empty() && a.exists()) {
            if !blocked.is_dir() {
                bail!("{}: {name}'s folder {} is not a directory", p.display(), blocked.display());
            }
        }
        for (other, q) in &outputs[k + 1..] {
            if same_path(p, q) {
                bail!("{name} and {other} are the same path ({}): each output needs its own", p.display());
            }
        }
        if let Ok(meta) = std::fs::symlink_metadata(p) {
            // Renaming onto a link would replace the link, not what it points to; writing onto a
            // device or a pipe is never what an output means. Both are refused, even with --force.
            if meta.file_type().is_symlink() {
                bail!("{}: {name} is a symbolic link: give the real path", p.display());
            }
            if !meta.is_file() && !meta.is_dir() {
                bail!("{}: {name} is not a regular file or directory: refusing to replace it", p.display());
            }
            if !force {
                bail!("{}: {name} already exists (use --force to replace it)", p.display());
            }
        }
    }
    Ok(())
}

fn same_path(a: &Path, b: &Path) -> bool {
    if a == b {
        return true;
    }
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

/// Print a line of results on stdout; a closed pipe becomes an error [`main`] ends quietly on.
#[macro_export]
macro_rules! say {
    ($($t:tt)*) => {
        $crate::cli::emit(format_args!($($t)*))?
    };
}

/// Write one line to stdout (see [`say!`]).
pub fn emit(args: std::fmt::Arguments<'_>) -> std::io::Result<()> {
    let mut out = std::io::stdout().lock();
    out.write_fmt(args)?;
    out.write_all(b"\n")
}

/// True when `e` (anywhere in its chain) is a write to a closed pipe.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        if let Some(io) = c.downcast_ref::<std::io::Error>() {
            return io.kind() == std::io::ErrorKind::BrokenPipe;
        }
        if let Some(crate::io::IoError::Io { error, .. }) = c.downcast_ref::<crate::io::IoError>() {
            return error.kind() == std::io::ErrorKind::BrokenPipe;
        }
        false
    })
}

/// The library's `log` lines (solver progress) on stderr; other crates' (wgpu's driver probing)
/// are dropped: what fails reaches the user as the library's error.
struct StderrLog;

impl log::Log for StderrLog {
    fn enabled(&self, m: &log::Metadata<'_>) -> bool {
        m.target().starts_with("suncal") && m.level() <= log::Level::Info
    }
    fn log(&self, r: &log::Record<'_>) {
        if self.enabled(r.metadata()) {
            // One write a line: stderr is unbuffered, so `eprintln!` made a system call of every
            // formatted piece (17 for a solver's progress line, from inside its iterations).
            use std::io::Write as _;
            let line = format!("{}\n", r.args());
            let _ = std::io::stderr().lock().write_all(line.as_bytes());
        }
    }
    fn flush(&self) {}
}

/// SIGINT, SIGTERM (Slurm's time limit) and SIGHUP stop this run's child processes
/// ([`children::stop_all`], the same signal), remove its temporaries (hidden `.NAME.tmp-PID` files
/// and dataset directories, and write locks) and exit with 128 + the signal.
fn clean_up_on_signals() {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP]) else { return };
    std::thread::spawn(move || {
        if let Some(sig) = signals.forever().next() {
            INTERRUPTED.store(true, std::sync::atomic::Ordering::SeqCst);
            children::stop_all(sig);
            let n = crate::io::temps::remove_all();
            eprintln!("suncal: interrupted by signal {sig}; removed {n} temporaries of this run");
            std::process::exit(128 + sig);
        }
    });
}

/// Set by the signal thread: the run's own failures from here on are the interruption's doing.
static INTERRUPTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// The binary's entry point: parse, run, and turn any failure into one line and a non-zero exit.
pub fn main() -> std::process::ExitCode {
    // A bug must still read as one line, never a backtrace; a print into a closed pipe is not one.
    std::panic::set_hook(Box::new(|info| {
        let msg = info.to_string().replace('\n', " ");
        if msg.contains("Broken pipe") || msg.contains("failed printing to stdout") {
            std::process::exit(0);
        }
        eprintln!("suncal: internal error (please report): {msg}");
    }));
    quiet_mesa();
    clean_up_on_signals();
    static LOG: StderrLog = StderrLog;
    if log::set_logger(&LOG).is_ok() {
        log::set_max_level(log::LevelFilter::Info);
    }
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if is_broken_pipe(&e) => std::process::ExitCode::SUCCESS,
        Err(_) if INTERRUPTED.load(std::sync::atomic::Ordering::SeqCst) => loop {
            // The signal thread is removing the temporaries and will exit with 128 + signal.
            std::thread::sleep(std::time::Duration::from_millis(50));
        },
        Err(e) => {
            eprintln!("error: {}", format!("{e:#}").replace('\n', " "));
            std::process::ExitCode::FAILURE
        }
    }
}
