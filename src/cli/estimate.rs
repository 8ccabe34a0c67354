//! `suncal estimate`: a dataset directory in, one CSV row per frame out, optionally an accuracy
//! report. A dataset needs only `frames.npy` (uint16 or float32 `[N, pixels]`; a noise-off render's
//! `frames_ideal.npy` is used when there is no `frames.npy`), optionally `truth.csv`
//! (`id,s0x,s0y,s0z`, one row per frame, ids `0..N-1`) and `manifest.json` (its `"sensor"`).

use super::check_outputs;
use crate::dataset::Dataset;
use crate::engine::{Backend, Engine};
use crate::estimate::report::{accuracy, accuracy_of, frame_errors, truth_zetas, write_report};
use crate::estimate::width_model::{WidthModel, DEFAULT_SIGMA_PX, MAX_SIGMA_PX, MIN_SIGMA_PX};
use crate::estimate::{dataset_options, estimate_frames, Algorithm, FrameEstimate, Status};
use crate::io::{num, write_csv};
use crate::say;
use anyhow::{bail, Result};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `suncal estimate`.
// The fields' docs are `--help` text, plain and not markdown: a `[deg]` there is a unit.
#[allow(rustdoc::broken_intra_doc_links)]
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
    /// Engine for NLSQ and profile: a hardware GPU, else the CPU twins (auto); `gpu` also takes a
    /// software adapter. Centroid and linear-phase always run on the CPU.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: Backend,
    /// Constant peak width sigma [px] (default 1.15, the thesis' value).
    #[arg(long)]
    pub sigma: Option<f64>,
    /// Output CSV: id,status,peaks,m_x1,m_x2,m_y1,m_y2,s0x,s0y,s0z,err_rad,iterations,residual_rms (`-` for stdout).
    #[arg(long)]
    pub out: String,
    /// Also write an accuracy report into this directory (needs truth.csv), with the thesis'
    /// Fig 2.4 (a four- against a three-peak frame) and Fig 3.1 (one peak with its fit).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// NLSQ without weights: the thesis' eq 2.27 as printed (every pixel weight 1) instead of the
    /// noise model's inverse variance.
    #[arg(long)]
    pub unweighted: bool,
    /// Profile fit: also fit the strip widths (by default they follow the sensor file's slit
    /// width; the edge softness is always fitted).
    #[arg(long = "free-width")]
    pub free_width: bool,
    /// NLSQ on the CPU: `lanes` (blocks of 8 frames in f32 SIMD lanes, the default) or `scalar`
    /// (the f64 twin frame by frame, the reference).
    #[arg(long = "nlsq-cpu", value_enum, default_value = "lanes")]
    pub nlsq_cpu: crate::estimate::nlsq::CpuFit,
    /// Frames read and fitted per block when streaming (without --report): memory is about
    /// 3 x N x pixels x 4 bytes of frames, and the results of up to 16 blocks waiting to be
    /// written, whatever the dataset's size.
    #[arg(long = "block-frames", default_value_t = STREAM_FRAMES)]
    pub block_frames: usize,
    /// Profile fit on the CPU: `lanes` (blocks of 8 frames in f32 SIMD lanes, the default) or
    /// `scalar` (the f64 twin frame by frame, the reference).
    #[arg(long = "profile-cpu", value_enum, default_value = "lanes")]
    pub profile_cpu: crate::estimate::nlsq::CpuFit,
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

/// The engine: NLSQ and profile honour `--backend`; the CPU-only algorithms say so if a GPU
/// was asked for.
fn engine_for(algorithm: Algorithm, backend: Backend) -> Result<Engine> {
    if algorithm.has_gpu_kernel() {
        return super::engine(backend);
    }
    if backend == Backend::Gpu {
        eprintln!("suncal: {} runs on the CPU (only nlsq and profile have GPU kernels)", algorithm.name());
    }
    Ok(Engine::Cpu)
}

/// Append one output row (the columns of [`COLUMNS`]) to `buf`, numbers as `crate::io::num` writes them.
fn row(buf: &mut Vec<u8>, id: usize, r: &FrameEstimate, err: Option<f64>) {
    let mut int = itoa::Buffer::new();
    // Finite by the estimators' contract (a NaN would read `NaN`).
    let opt = |buf: &mut Vec<u8>, v: Option<f64>| {
        buf.push(b',');
        if let Some(v) = v {
            crate::io::push_num(buf, v);
        }
    };
    // The integers as `{}` writes them, without the formatting machinery.
    buf.extend_from_slice(int.format(id).as_bytes());
    buf.push(b',');
    buf.extend_from_slice(r.status.as_str().as_bytes());
    buf.push(b',');
    buf.extend_from_slice(int.format(r.peaks).as_bytes());
    for k in 0..4 {
        opt(buf, r.m.map(|m| m[k]));
    }
    for k in 0..3 {
        opt(buf, r.s0.map(|s| s[k]));
    }
    opt(buf, err);
    buf.push(b',');
    buf.extend_from_slice(int.format(r.iterations).as_bytes());
    opt(buf, r.residual_rms);
    buf.push(b'\n');
}

/// The rows of frames `first ..` appended to `buf`, with their errors when there is truth.
fn rows(buf: &mut Vec<u8>, first: usize, results: &[FrameEstimate], errs: Option<&[Option<f64>]>) {
    for (k, r) in results.iter().enumerate() {
        row(buf, first + k, r, errs.and_then(|e| e[k]));
    }
}

/// The estimate CSV, written as blocks of rows arrive: the header, then the rows (no field needs
/// quoting: numbers and status words). Committed (renamed into place) at the end only.
struct CsvOut {
    file: crate::io::AtomicFile,
    name: String,
}

impl CsvOut {
    fn create(path: &str) -> Result<CsvOut> {
        let mut out = CsvOut { file: crate::io::AtomicFile::create(path)?, name: String::new() };
        out.name = out.file.name().to_string();
        out.write(format!("{}\n", COLUMNS.join(",")).as_bytes())?;
        Ok(out)
    }

    fn write(&mut self, bytes: &[u8]) -> Result<()> {
        use std::io::Write as _;
        self.file.write_all(bytes).map_err(|error| crate::io::IoError::Io { file: self.name.clone(), error })?;
        Ok(())
    }

    fn commit(self) -> Result<()> {
        self.file.commit()?;
        Ok(())
    }
}

/// The whole estimate CSV of a run that holds every result (with `--report`), its rows
/// formatted on the pool.
fn write_rows(path: &str, results: &[FrameEstimate], errs: Option<&[Option<f64>]>) -> Result<()> {
    crate::io::write_plain_csv(path, &COLUMNS, results.len(), |buf, i| {
        row(buf, i, &results[i], errs.and_then(|e| e[i]))
    })?;
    Ok(())
}

/// Default frames per block of a streamed run: 4 MiB of f32 frames at 256 pixels (a block is
/// fitted while the next is read and the last is written; small enough to stay in cache).
pub const STREAM_FRAMES: usize = 4096;

/// Frames of a streamed run's first block: fitting starts after a few hundred kilobytes are
/// read, not a whole block.
const FIRST_BLOCK_FRAMES: usize = 1024;

/// What a streamed run keeps of every frame: its status and, with truth, its error and its
/// truth's off-boresight angle; and the written, not yet committed, CSV.
struct Streamed {
    statuses: Vec<Status>,
    errs: Vec<Option<f64>>,
    /// The summary's rings: worked out by the writer once truth.csv is read.
    zetas: Option<Vec<f64>>,
    out: CsvOut,
}

/// A fitted block on its way to the writer: its first frame and results.
type Fitted = (usize, Vec<FrameEstimate>);

/// Fitted blocks that may wait for the writer (about 8 MB of results at the default block): the
/// fit runs on while truth.csv, which the first rows' errors need, is still being parsed.
const WRITER_QUEUE: usize = 16;

/// Read, estimate and write a block at a time: a reader thread keeps one block ahead and a writer
/// thread formats and writes the blocks fitted before, so memory stays flat in the number of
/// frames and reading, fitting and writing overlap. `ds` comes without its truth: the writer
/// parses truth.csv (the errors of its rows need it) while the first blocks are fitted, and a bad
/// truth file fails the run there, before anything is committed. The CSV comes back uncommitted.
fn estimate_streamed(
    args: &EstimateArgs,
    ds: &Dataset,
    source: crate::dataset::npy::FrameSource,
    opts: &crate::estimate::EstimateOptions,
    engine: &Engine,
) -> Result<Streamed> {
    use crate::progress::Progress as _;
    let out = CsvOut::create(&args.out)?;
    let mut statuses = Vec::with_capacity(ds.n_frames);
    let bar = super::progress::Reporter::new();
    bar.start(ds.n_frames as u64, "estimate");
    let mut streamed = std::thread::scope(|scope| -> Result<Streamed> {
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        // Fitted blocks go back to the reader to be filled again: no fresh pages per block.
        let (give_back, returned) = std::sync::mpsc::channel::<Vec<f32>>();
        let block_frames = args.block_frames;
        scope.spawn(move || {
            let mut source = source;
            let mut rows = block_frames.min(FIRST_BLOCK_FRAMES);
            loop {
                let mut buf = returned.try_recv().unwrap_or_default();
                let next = match source.next_rows_into(rows, &mut buf) {
                    Ok(true) => Ok(buf),
                    Ok(false) => break,
                    Err(e) => Err(e),
                };
                rows = block_frames;
                let stop = next.is_err();
                if tx.send(next).is_err() || stop {
                    break;
                }
            }
        });
        let (to_writer, fitted) = std::sync::mpsc::sync_channel::<Fitted>(WRITER_QUEUE);
        // The writer's part of the result: everything but the statuses.
        let writer = scope.spawn(move || -> Result<Streamed> {
            let (mut out, mut buf) = (out, Vec::new());
            let truth = ds.read_truth()?.1;
            // The rings' angles now, while the first blocks are fitted (the summary needs them).
            let zetas = truth.as_deref().map(truth_zetas);
            let mut errs = Vec::new();
            for (first, results) in fitted {
                let e = truth.as_ref().map(|t| frame_errors(&results, &t[first..first + results.len()]));
                buf.clear();
                rows(&mut buf, first, &results, e.as_deref());
                out.write(&buf)?;
                errs.extend(e.into_iter().flatten());
            }
            Ok(Streamed { statuses: Vec::new(), errs, zetas, out })
        });
        let fit = || -> Result<()> {
            let mut first = 0;
            for block in rx {
                let block = block?;
                let results = estimate_frames(&ds.sensor, &block, opts, engine)?;
                let _ = give_back.send(block);
                statuses.extend(results.iter().map(|r| r.status));
                let n = results.len();
                if to_writer.send((first, results)).is_err() {
                    break; // the writer failed: its error is the run's
                }
                first += n;
                bar.advance(n as u64);
            }
            Ok(())
        };
        let fitted = fit();
        drop(to_writer);
        let written = writer.join().map_err(|_| anyhow::anyhow!("the CSV writer panicked"))??;
        fitted.map(|()| written)
    })?;
    bar.finish();
    streamed.statuses = statuses;
    Ok(streamed)
}

/// Run `suncal estimate`.
pub fn run(args: &EstimateArgs, force: bool) -> Result<()> {
    if args.report.is_some() && !args.dataset.join("truth.csv").exists() && args.dataset.is_dir() {
        bail!("--report needs truth.csv in {}", args.dataset.display());
    }
    if args.block_frames == 0 {
        bail!("--block-frames must be at least 1");
    }
    if args.unweighted && args.algorithm != Algorithm::Nlsq {
        bail!("--unweighted applies to --algorithm nlsq only (got {})", args.algorithm.name());
    }
    if args.free_width && args.algorithm != Algorithm::Profile {
        bail!("--free-width applies to --algorithm profile only (got {})", args.algorithm.name());
    }
    // Without --report nothing needs every frame at once: stream (the report's figures and
    // efficiency study need all results, so it loads the set).
    let stream = args.report.is_none();
    let t_load = Instant::now();
    let (mut ds, source) = Dataset::open_without_truth(&args.dataset, args.sensor.as_deref(), stream)?;
    if !stream {
        (ds.truths, ds.truth) = ds.read_truth()?;
    }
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
    let mut opts = dataset_options(&ds, args.algorithm, width);
    opts.nlsq.weighted = !args.unweighted;
    opts.profile.free_width = args.free_width;
    opts.nlsq.cpu = args.nlsq_cpu;
    opts.profile.cpu = args.profile_cpu;
    if stream {
        let t0 = Instant::now();
        let Streamed { statuses, errs, zetas, out } = estimate_streamed(args, &ds, source, &opts, &engine)?;
        // The summary is worked out while the CSV goes to disk, and printed once it is in place.
        let summary = std::thread::scope(|scope| -> Result<String> {
            let commit = scope.spawn(move || out.commit());
            let summary = match &zetas {
                Some(zetas) => accuracy_of(args.algorithm.name(), statuses.iter().copied(), &errs, zetas).text(),
                None => no_truth_summary(statuses.iter().copied()),
            };
            commit.join().map_err(|_| anyhow::anyhow!("the CSV commit panicked"))??;
            Ok(summary)
        })?;
        log_rate(args, &ds, t0.elapsed().as_secs_f64(), &engine, "; read, fit and write overlapped");
        return print_summary(args, &summary);
    }
    ds.frames = source.read_all()?.data;
    let load_s = t_load.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let results = estimate_frames(&ds.sensor, &ds.frames, &opts, &engine)?;
    let secs = t0.elapsed().as_secs_f64();
    let t_write = Instant::now();
    let errs = ds.truth.as_ref().map(|t| frame_errors(&results, t));
    write_rows(&args.out, &results, errs.as_deref())?;
    let write_s = t_write.elapsed().as_secs_f64();
    log_rate(args, &ds, secs, &engine, "");
    eprintln!("suncal: time: load {load_s:.3} s, estimate {secs:.3} s, errors + csv {write_s:.3} s");
    let summary = if let Some(truth) = &ds.truth {
        let rep = accuracy(args.algorithm.name(), &results, truth);
        if let Some(dir) = &args.report {
            write_report(dir, &rep, &results, truth)?;
            thesis_figures(dir, &ds, &results)?;
            let table = efficiency_report(dir, &ds, truth, &engine)?;
            eprintln!("suncal: accuracy report in {}", dir.display());
            rep.text() + "\n" + &table
        } else {
            rep.text()
        }
    } else {
        no_truth_summary(results.iter().map(|r| r.status))
    };
    print_summary(args, &summary)
}

/// The one log line of a run: frames, file, algorithm, time, rate, engine (and `note`).
fn log_rate(args: &EstimateArgs, ds: &Dataset, secs: f64, engine: &Engine, note: &str) {
    eprintln!(
        "suncal: estimated {} frames of {} with {} in {secs:.2} s ({:.0} frames/s, {}{note})",
        ds.n_frames,
        ds.frames_file.display(),
        args.algorithm.name(),
        ds.n_frames as f64 / secs.max(1e-9),
        engine.name()
    );
}

/// The summary without truth: how many frames gave a sun vector.
fn no_truth_summary(statuses: impl Iterator<Item = Status>) -> String {
    let (mut ok, mut all) = (0, 0);
    for s in statuses {
        ok += usize::from(s == Status::Ok);
        all += 1;
    }
    format!("{ok}/{all} frames ok (no truth.csv: no errors)\n")
}

/// The summary is a result (stdout), unless the CSV itself went to stdout.
fn print_summary(args: &EstimateArgs, summary: &str) -> Result<()> {
    if args.out != "-" {
        say!("{}", summary.trim_end());
    } else {
        eprint!("{summary}");
    }
    Ok(())
}

/// Frames of the efficiency study (each needs five renders for its bound).
const EFFICIENCY_FRAMES: usize = 600;

/// Every estimator against the rendered-shape Cramér–Rao bound over the field of view
/// (`estimate::efficiency`): `efficiency.csv`, `efficiency.png` in the report directory, and
/// the table for the summary.
fn efficiency_report(dir: &Path, ds: &Dataset, truth: &[[f64; 3]], engine: &Engine) -> Result<String> {
    use crate::estimate::efficiency::{field_efficiency, table};
    let quantised = ds.dtype == crate::dataset::npy::Dtype::U16;
    let algs = Algorithm::ALL;
    let bins = field_efficiency(&ds.sensor, &ds.frames, truth, quantised, &algs, engine, EFFICIENCY_FRAMES)?;
    let rows = bins.iter().map(|b| {
        vec![
            b.algorithm.clone(),
            num(b.zeta_lo_deg),
            num(b.zeta_hi_deg),
            b.n.to_string(),
            num(b.rms_px),
            num(b.bound_px),
            num(b.efficiency),
        ]
    });
    let header = ["algorithm", "zeta_lo_deg", "zeta_hi_deg", "n", "rms_px", "bound_px", "rms_over_bound"];
    write_csv(&dir.join("efficiency.csv").display().to_string(), &header, rows)?;
    let series: Vec<(String, Vec<(f64, f64)>)> = algs
        .iter()
        .map(|a| {
            let pts = bins
                .iter()
                .filter(|b| b.algorithm == a.name() && b.n > 0 && !b.overall)
                .map(|b| (0.5 * (b.zeta_lo_deg + b.zeta_hi_deg), b.efficiency))
                .collect();
            (a.name().to_string(), pts)
        })
        .collect();
    let named: Vec<(&str, Vec<(f64, f64)>)> = series.iter().map(|(n, p)| (n.as_str(), p.clone())).collect();
    crate::plot::line_plot(
        dir.join("efficiency.png"),
        "Estimator rms error over the Cramér–Rao bound of the rendered peak shape",
        "sun angle off the boresight [deg]",
        "rms pair-position error / bound (1 = efficient)",
        &named,
        false,
    )?;
    Ok(table(&bins, &algs))
}

/// Figs 2.4 and 3.1 of the thesis from the dataset's own frames, into the report directory:
/// `fig2_4_peaks.png` (the first four-peak and the first three-peak frame that gave a sun
/// vector, counts against pixel; the three-peak one lifted so that no peak hides another),
/// `fig3_1_peak_fit.png` (the first isolated peak of such a frame, less the frame's median
/// background, with its eq 3.1 Gaussian fit, `crate::peakfit`) and
/// `fig3_1_residual.png` (data minus fit). A kind of frame the dataset lacks is said in the
/// title, not invented.
fn thesis_figures(dir: &Path, ds: &Dataset, results: &[FrameEstimate]) -> Result<()> {
    let px = ds.sensor.pixels as usize;
    let frame = |i: usize| -> Vec<f64> { ds.frames[i * px..(i + 1) * px].iter().map(|&v| v as f64).collect() };
    let first = |n: usize| results.iter().position(|r| r.status == Status::Ok && r.peaks == n);
    let profile = |i: usize| -> Vec<(f64, f64)> { frame(i).iter().enumerate().map(|(k, &v)| (k as f64, v)).collect() };
    let (four, three) = (first(4), first(3));
    // The three-peak frame is lifted by the four-peak frame's maximum so that no peak hides another.
    let lift = four.map(|i| frame(i).iter().cloned().fold(0.0, f64::max).ceil()).unwrap_or(0.0);
    let mut series = Vec::new();
    let mut names = Vec::new();
    if let Some(i) = four {
        names.push(format!("4 peaks (frame {i})"));
        series.push(profile(i));
    }
    if let Some(i) = three {
        names.push(if lift > 0.0 {
            format!("3 peaks (frame {i}), lifted by {lift} ADU")
        } else {
            format!("3 peaks (frame {i})")
        });
        series.push(profile(i).into_iter().map(|(x, y)| (x, y + lift)).collect());
    }
    let missing: Vec<String> = [(4, four), (3, three)]
        .iter()
        .filter(|(_, i)| i.is_none())
        .map(|(n, _)| format!("no {n}-peak frame in this dataset"))
        .collect();
    if series.is_empty() {
        eprintln!("suncal: no Fig 2.4 / 3.1: no frame with a sun vector");
        return Ok(());
    }
    let title = if missing.is_empty() {
        "Four-peak versus three-peak frame (Fig 2.4)".to_string()
    } else {
        format!("Four-peak versus three-peak frame (Fig 2.4; {})", missing.join(", "))
    };
    let named: Vec<(&str, Vec<(f64, f64)>)> = names.iter().map(|n| n.as_str()).zip(series).collect();
    crate::plot::line_plot(dir.join("fig2_4_peaks.png"), &title, "pixel", "counts [ADU]", &named, false)?;
    // Fig 3.1: an isolated peak (9 px from any other, 5 px from the array ends and the chip gap).
    let edge = ds.sensor.chip_pixels() as f64 - 0.5;
    let pick = results.iter().enumerate().filter(|(_, r)| r.status == Status::Ok).find_map(|(i, r)| {
        let m = r.m?;
        (0..4)
            .find(|&k| {
                let c = m[k];
                m.iter().enumerate().all(|(j, &o)| j == k || (o - c).abs() > 9.0)
                    && c > 5.0
                    && c < px as f64 - 6.0
                    && (c - edge).abs() > 5.0
            })
            .map(|k| (i, k, m[k]))
    });
    let Some((i, k, c)) = pick else {
        eprintln!("suncal: no Fig 3.1: no isolated peak in a frame with a sun vector");
        return Ok(());
    };
    // Eq 3.1 as the thesis fits it: a Gaussian over the frame less its background (the median,
    // as NLSQ holds it), over the peak's pixels +-5.
    let mut f = frame(i);
    let mut sorted = f.clone();
    sorted.sort_by(f64::total_cmp);
    let bg = sorted[sorted.len() / 2];
    f.iter_mut().for_each(|v| *v -= bg);
    let (lo, hi) = ((c.round() as usize).saturating_sub(5), (c.round() as usize + 5).min(px - 1));
    let Some(g) = crate::peakfit::fit_gaussian(&f, lo, hi, false) else {
        eprintln!("suncal: no Fig 3.1: the Gaussian fit of frame {i} peak {k} diverged");
        return Ok(());
    };
    let model = |x: f64| g.amplitude * (-(x - g.centre).powi(2) / (2.0 * g.sigma * g.sigma)).exp() + g.background;
    let data: Vec<(f64, f64)> = (lo..=hi).map(|j| (j as f64, f[j])).collect();
    let curve: Vec<(f64, f64)> =
        (0..=200).map(|t| lo as f64 + (hi - lo) as f64 * t as f64 / 200.0).map(|x| (x, model(x))).collect();
    let name = crate::sensor::PEAK_NAMES[k];
    let fit_label = format!("eq 3.1 Gaussian fit: centre {:.3} px, sigma {:.3} px", g.centre, g.sigma);
    let data_label = format!("frame less its median background {bg} ADU (pixel values joined)");
    crate::plot::line_plot(
        dir.join("fig3_1_peak_fit.png"),
        &format!("Image peak {name} of frame {i} with its curve fit (Fig 3.1)"),
        "pixel",
        "counts above background [ADU]",
        &[(&data_label, data.clone()), (&fit_label, curve)],
        false,
    )?;
    let resid: Vec<(f64, f64)> = data.iter().map(|&(x, y)| (x, y - model(x))).collect();
    crate::plot::scatter_plot(
        dir.join("fig3_1_residual.png"),
        &format!("Residual of the Fig 3.1 fit (rms {:.2} ADU)", g.rms),
        "pixel",
        "frame minus fit [ADU]",
        &[("residual", resid)],
        false,
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A row's numbers are the shortest round trip of each value, as ryu writes it (so, as
    /// `{v:?}` reads back): on values across the whole range, including those past 1e16 where
    /// the faster formatter spells the exponent differently, and every one parses back exactly.
    #[test]
    fn row_numbers_are_ryus_shortest_round_trip() {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for case in 0..20_000 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let v = match case % 3 {
                0 => f64::from_bits(x >> 2), // any positive finite exponent
                1 => ((x >> 11) as f64 / 9.007_199_254_740_992e15 - 0.5) * 300.0,
                _ => -f64::from_bits(x >> 2) * 1e-200,
            };
            let r = FrameEstimate {
                status: Status::Ok,
                peaks: 4,
                m: Some([v, -v, 1e16, 1.5e-7]),
                s0: Some([v * 0.5, 0.0, -0.0]),
                iterations: 3,
                residual_rms: Some(v.abs()),
            };
            let mut buf = Vec::new();
            row(&mut buf, case, &r, Some(v * 2.0));
            let text = String::from_utf8(buf).unwrap();
            let cells: Vec<&str> = text.trim_end().split(',').collect();
            let want = [v, -v, 1e16, 1.5e-7, v * 0.5, 0.0, -0.0, v * 2.0];
            let at = [3, 4, 5, 6, 7, 8, 9, 10];
            for (k, &c) in at.iter().enumerate() {
                assert_eq!(cells[c], ryu::Buffer::new().format(want[k]), "case {case}: {text}");
                assert_eq!(cells[c].parse::<f64>().unwrap().to_bits(), want[k].to_bits(), "case {case}");
            }
            assert_eq!(cells[12], ryu::Buffer::new().format(v.abs()));
        }
    }
}
