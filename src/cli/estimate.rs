//! `suncal estimate`: a dataset directory in, one CSV row per frame out, optionally an accuracy
//! report. A dataset needs only `frames.npy` (uint16 or float32 `[N, pixels]`; a noise-off render's
//! `frames_ideal.npy` is used when there is no `frames.npy`), optionally `truth.csv`
//! (`id,s0x,s0y,s0z`, one row per frame, ids `0..N-1`) and `manifest.json` (its `"sensor"`).

use super::check_outputs;
use crate::dataset::Dataset;
use crate::engine::{Backend, Engine};
use crate::estimate::report::{accuracy, frame_errors, write_report};
use crate::estimate::width_model::{WidthModel, DEFAULT_SIGMA_PX, MAX_SIGMA_PX, MIN_SIGMA_PX};
use crate::estimate::{estimate_dataset, Algorithm, FrameEstimate, Status};
use crate::io::{num, write_csv};
use crate::say;
use anyhow::{bail, Result};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `suncal estimate`.
#[derive(clap::Args, Debug)]
pub struct EstimateArgs {
    /// Dataset directory: frames.npy (uint16 or float32 [N, pixels]), optional truth.csv and manifest.json.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Super-resolution algorithm.
    #[arg(long, value_enum)]
    pub algorithm: Algorithm,
    /// Peak-width model (TOML, eq 3.4 per logical-peak family); a constant --sigma when omitted.
    #[arg(long = "width-model", conflicts_with = "sigma")]
    pub width_model: Option<PathBuf>,
    /// Sensor file (TOML); overrides the manifest's sensor (the embedded default without either).
    #[arg(long)]
    pub sensor: Option<PathBuf>,
    /// Engine for NLSQ: a hardware GPU, else the CPU twins (auto); `gpu` also takes a software
    /// adapter. Centroid and linear-phase always run on the CPU.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: Backend,
    /// Constant peak width sigma [px] (default 1.15, the thesis' value).
    #[arg(long)]
    pub sigma: Option<f64>,
    /// Output CSV: id,status,peaks,m_x1,m_x2,m_y1,m_y2,s0x,s0y,s0z,err_rad,iterations,residual_rms (`-` for stdout).
    #[arg(long)]
    pub out: String,
    /// Also write an accuracy report into this directory (needs truth.csv).
    #[arg(long)]
    pub report: Option<PathBuf>,
}

pub use crate::estimate::COLUMNS;

/// The width model of the command line: `--width-model FILE` or a constant `--sigma`.
pub fn width_of(args: &EstimateArgs, pixels: u32) -> Result<WidthModel> {
    if let Some(p) = &args.width_model {
        return Ok(WidthModel::load(p, pixels)?);
    }
    let s = args.sigma.unwrap_or(DEFAULT_SIGMA_PX);
    if !(s.is_finite() && (MIN_SIGMA_PX..=MAX_SIGMA_PX).contains(&s)) {
        bail!("--sigma {s}: must be a width in [{MIN_SIGMA_PX}, {MAX_SIGMA_PX}] px");
    }
    Ok(WidthModel::constant(s))
}

/// The engine: NLSQ honours `--backend`; the CPU-only algorithms say so if a GPU was asked for.
fn engine_for(algorithm: Algorithm, backend: Backend) -> Result<Engine> {
    if algorithm == Algorithm::Nlsq {
        return super::engine(backend);
    }
    if backend == Backend::Gpu {
        eprintln!("suncal: {} runs on the CPU (only nlsq has a GPU kernel)", algorithm.name());
    }
    Ok(Engine::Cpu)
}

/// One output row.
fn row(id: usize, r: &FrameEstimate, err: Option<f64>) -> Vec<String> {
    let opt = |v: Option<f64>| v.map(num).unwrap_or_default();
    let mut out = vec![id.to_string(), r.status.as_str().to_string(), r.peaks.to_string()];
    out.extend((0..4).map(|k| opt(r.m.map(|m| m[k]))));
    out.extend((0..3).map(|k| opt(r.s0.map(|s| s[k]))));
    out.push(opt(err));
    out.push(r.iterations.to_string());
    out.push(opt(r.residual_rms));
    out
}

/// Run `suncal estimate`.
pub fn run(args: &EstimateArgs, force: bool) -> Result<()> {
    if args.report.is_some() && !args.dataset.join("truth.csv").exists() && args.dataset.is_dir() {
        bail!("--report needs truth.csv in {}", args.dataset.display());
    }
    let ds = Dataset::load(&args.dataset, args.sensor.as_deref())?;
    let width = width_of(args, ds.sensor.pixels)?;
    let mut outs = vec![("--out", Path::new(&args.out))];
    if let Some(r) = &args.report {
        outs.push(("--report", r.as_path()));
    }
    check_outputs(&outs, force)?;
    for n in &ds.notes {
        eprintln!("suncal: {n}");
    }
    let engine = engine_for(args.algorithm, args.backend)?;
    let t0 = Instant::now();
    let results = estimate_dataset(&ds, args.algorithm, width, &engine)?;
    let secs = t0.elapsed().as_secs_f64();
    let errs = ds.truth.as_ref().map(|t| frame_errors(&results, t));
    let rows = results.iter().enumerate().map(|(i, r)| row(i, r, errs.as_ref().and_then(|e| e[i])));
    write_csv(&args.out, &COLUMNS, rows)?;
    eprintln!(
        "suncal: estimated {} frames of {} with {} in {secs:.2} s ({:.0} frames/s, {})",
        ds.n_frames,
        ds.frames_file.display(),
        args.algorithm.name(),
        ds.n_frames as f64 / secs.max(1e-9),
        engine.name()
    );
    // The summary is a result (stdout), unless the CSV itself went to stdout.
    let to_stdout = args.out != "-";
    let summary = if let Some(truth) = &ds.truth {
        let rep = accuracy(args.algorithm.name(), &results, truth);
        if let Some(dir) = &args.report {
            write_report(dir, &rep, &results, truth)?;
            eprintln!("suncal: accuracy report in {}", dir.display());
        }
        rep.text()
    } else {
        let ok = results.iter().filter(|r| r.status == Status::Ok).count();
        format!("{ok}/{} frames ok (no truth.csv: no errors)\n", results.len())
    };
    if to_stdout {
        say!("{}", summary.trim_end());
    } else {
        eprint!("{summary}");
    }
    Ok(())
}
