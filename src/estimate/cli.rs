//! `suncal estimate`: a dataset directory in, one CSV row per frame out, optionally an accuracy
//! report. A dataset needs only `frames.npy` (uint16 or float32 `[N, pixels]`; a noise-off render's
//! `frames_ideal.npy` is used when there is no `frames.npy`), optionally `truth.csv`
//! (`id,s0x,s0y,s0z`, one row per frame, ids `0..N-1`) and `manifest.json` (its `"sensor"`).

use super::report::{accuracy, frame_errors, write_report, AccuracyReport};
use super::width_model::{WidthModel, DEFAULT_SIGMA_PX, MAX_SIGMA_PX, MIN_SIGMA_PX};
use super::{estimate_frames, Algorithm, EstimateOptions, FrameEstimate};
use crate::gpu::{Backend, Engine};
use crate::io::{num, read_csv, write_csv};
use crate::render::dataset::{read_npy, Dtype};
use crate::sensor::{load_sensor, Sensor};
use anyhow::{bail, Context, Result};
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
    /// Engine for NLSQ: a hardware GPU, else the CPU (auto), or as named. Centroid and
    /// linear-phase always run on the CPU.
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

/// The columns of the output CSV.
pub const COLUMNS: [&str; 13] = [
    "id",
    "status",
    "peaks",
    "m_x1",
    "m_x2",
    "m_y1",
    "m_y2",
    "s0x",
    "s0y",
    "s0z",
    "err_rad",
    "iterations",
    "residual_rms",
];

/// A dataset read for estimation.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// Row-major `[frame][pixel]` [ADU].
    pub frames: Vec<f32>,
    pub n_frames: usize,
    pub dtype: Dtype,
    /// The file the frames came from.
    pub frames_file: PathBuf,
    pub sensor: Sensor,
    /// Where the sensor came from (for messages).
    pub sensor_from: String,
    /// Truth sun vector of every frame (row order) in the sensor frame, when truth.csv exists.
    pub truth: Option<Vec<[f64; 3]>>,
}

/// Read a dataset directory; `sensor` overrides the manifest's sensor. Every failure is one line.
pub fn load_dataset(dir: &Path, sensor: Option<&Path>) -> Result<Dataset> {
    if !dir.is_dir() {
        bail!("{}: no such dataset directory", dir.display());
    }
    let frames_file = frames_path(dir)?;
    let npy = read_npy(&frames_file)?;
    let (sensor, sensor_from) = dataset_sensor(dir, sensor)?;
    if npy.cols != sensor.pixels as usize {
        bail!(
            "{}: frames are {} pixels wide but the sensor ({sensor_from}) has {} pixels",
            frames_file.display(),
            npy.cols,
            sensor.pixels
        );
    }
    if npy.rows == 0 {
        bail!("{}: no frames", frames_file.display());
    }
    let truth = read_truth(dir, npy.rows, &sensor)?;
    Ok(Dataset { n_frames: npy.rows, dtype: npy.dtype, frames: npy.data, frames_file, sensor, sensor_from, truth })
}

/// `frames.npy`, else `frames_ideal.npy` (a noise-off render), else an error.
fn frames_path(dir: &Path) -> Result<PathBuf> {
    let noisy = dir.join("frames.npy");
    if noisy.exists() {
        return Ok(noisy);
    }
    let ideal = dir.join("frames_ideal.npy");
    if ideal.exists() {
        eprintln!("suncal: {} has no frames.npy; using frames_ideal.npy (noise-free frames)", dir.display());
        return Ok(ideal);
    }
    bail!("{}: no frames.npy in the dataset directory", dir.display())
}

/// The sensor: `--sensor`, else the manifest's `"sensor"`, else the embedded default.
fn dataset_sensor(dir: &Path, file: Option<&Path>) -> Result<(Sensor, String)> {
    if let Some(p) = file {
        return Ok((load_sensor(p)?, p.display().to_string()));
    }
    let manifest = dir.join("manifest.json");
    if !manifest.exists() {
        eprintln!("suncal: {} has no manifest.json; using the embedded default sensor", dir.display());
        return Ok((Sensor::ss411(), "embedded default".into()));
    }
    let name = manifest.display().to_string();
    let text = std::fs::read_to_string(&manifest).with_context(|| format!("{name}: cannot read"))?;
    let json: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{name}: not valid JSON"))?;
    let Some(value) = json.get("sensor") else {
        bail!("{name}: no \"sensor\" entry (give --sensor FILE)");
    };
    let sensor: Sensor =
        serde_json::from_value(value.clone()).map_err(|e| anyhow::anyhow!("{name}: \"sensor\": {e}"))?;
    crate::sensor::config::validate(&sensor).map_err(|(k, m)| anyhow::anyhow!("{name}: \"sensor\": key `{k}`: {m}"))?;
    Ok((sensor, name))
}

/// `truth.csv`'s sun vectors in frame order and in the sensor frame: ids must be exactly `0..n`
/// (the frame rows). A lab set (platform columns `a1_deg..`) already holds the sun the sensor
/// sees; a sun-vector set holds truth-frame vectors, taken into the sensor frame through the
/// sensor's `[boresight]` alignment (zero by default: the frames coincide).
fn read_truth(dir: &Path, n: usize, sensor: &Sensor) -> Result<Option<Vec<[f64; 3]>>> {
    let path = dir.join("truth.csv");
    if !path.exists() {
        return Ok(None);
    }
    let t = read_csv(&path.display().to_string())?;
    let ids = t.ids()?;
    let suns = t.f64_columns(["s0x", "s0y", "s0z"])?;
    if let Some((row, &id)) = ids.iter().enumerate().find(|(_, &id)| id as usize >= n) {
        bail!("{}: row {}: id {id} has no frame (frames.npy has {n} frames, ids 0..{})", t.file, row + 1, n - 1);
    }
    if ids.len() != n {
        bail!("{}: {} rows but frames.npy has {n} frames: the ids do not match the frames", t.file, ids.len());
    }
    let lab = t.has_column("a1_deg");
    let mut out = vec![[0.0; 3]; n];
    for (&id, s) in ids.iter().zip(suns) {
        out[id as usize] = if lab { s } else { sensor.boresight.apply(s) };
    }
    Ok(Some(out))
}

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
        return Ok(backend.resolve()?);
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

/// Estimate every frame of a loaded dataset.
pub fn estimate_dataset(
    ds: &Dataset,
    algorithm: Algorithm,
    width: WidthModel,
    engine: &Engine,
) -> Result<Vec<FrameEstimate>> {
    let mut opts = EstimateOptions::new(&ds.sensor, algorithm);
    opts.width = width;
    opts.noise.quantised = ds.dtype == Dtype::U16;
    Ok(estimate_frames(&ds.sensor, &ds.frames, &opts, engine)?)
}

/// Run `suncal estimate`.
pub fn run(args: &EstimateArgs) -> Result<()> {
    if args.report.is_some() && !args.dataset.join("truth.csv").exists() && args.dataset.is_dir() {
        bail!("--report needs truth.csv in {}", args.dataset.display());
    }
    let ds = load_dataset(&args.dataset, args.sensor.as_deref())?;
    let width = width_of(args, ds.sensor.pixels)?;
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
    if let Some(truth) = &ds.truth {
        let rep = accuracy(args.algorithm.name(), &results, truth);
        eprint!("{}", rep.text());
        if let Some(dir) = &args.report {
            write_report(dir, &rep, &results, truth)?;
            eprintln!("suncal: accuracy report in {}", dir.display());
        }
    } else {
        let ok = results.iter().filter(|r| r.status == super::Status::Ok).count();
        eprintln!("suncal: {ok}/{} frames ok (no truth.csv: no errors)", results.len());
    }
    Ok(())
}

/// `suncal demo`'s table: estimate the dataset in `dir` with every algorithm (NLSQ on
/// `backend`) and return one line each of error statistics against its truth.
pub fn demo_table(dir: &Path, backend: Backend) -> Result<String> {
    let ds = load_dataset(dir, None)?;
    let Some(truth) = &ds.truth else { bail!("{}: the demo set has no truth.csv", dir.display()) };
    let mut text = String::from("  algorithm     frames ok       mean      rms      p95      max\n");
    for alg in Algorithm::ALL {
        let engine = engine_for(alg, backend)?;
        let results = estimate_dataset(&ds, alg, WidthModel::default(), &engine)?;
        let rep: AccuracyReport = accuracy(alg.name(), &results, truth);
        text.push_str("  ");
        text.push_str(&rep.line());
        text.push('\n');
    }
    Ok(text)
}
