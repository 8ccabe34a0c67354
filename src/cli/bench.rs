//! `suncal bench`: throughput of every backend, measured in one run (the report goes to stdout).

use crate::bench::Report;
use crate::engine::Engine;
use crate::gpu::Gpu;

use anyhow::{bail, Result};

/// Benchmarks available to `suncal bench`.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum BenchTarget {
    /// Forward model: sun vectors per second.
    Forward,
    /// Renderer: frames per second, and cost as the sample counts grow.
    Render,
    /// Estimators: frames per second of centroid, NLSQ and profile (CPU twins and GPU) and linear
    /// phase.
    Estimate,
    /// Sweeps: points and frames per second of `suncal sweep` on every backend, against the
    /// same work as separate `render` + `estimate` processes (--n points of 400 frames).
    Sweep,
    /// The image-domain calibration's Jacobian step (derivative renders and stage image_normal)
    /// on the CPU twins and the GPU, --n frames (default 200).
    Image,
    /// The vector-domain calibration's cost and residual vector: evaluations over --n
    /// observations (default 800), the scalar loop against the lanes on each instruction set and
    /// on the pool.
    Calibrate,
    /// Whole processes on one dataset (--dataset): `suncal estimate` (NLSQ lanes and scalar
    /// twin, centroid, linear phase) against the independent numpy implementation (--numpy).
    Numpy,
}

/// Arguments of `suncal bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// What to measure.
    #[arg(value_enum, default_value = "forward")]
    pub what: BenchTarget,
    /// Batch size (sweep: points; default 1000000, sweep 100; numpy: frames of the set rendered
    /// when --dataset is not given, default 100000).
    #[arg(long)]
    pub n: Option<usize>,
    /// Dataset directory of `bench numpy` (frames.npy as `suncal render` writes it); without
    /// it, the usual set of BENCHMARKS.md (--n frames over 40 annuli of the 70 deg field, seed 9)
    /// is rendered into a scratch directory for the run.
    #[arg(long)]
    pub dataset: Option<std::path::PathBuf>,
    /// The numpy reference script of `bench numpy`.
    #[arg(long, default_value = "bench/numpy_ref.py")]
    pub numpy: std::path::PathBuf,
    /// Python interpreter of `bench numpy`.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// What `bench numpy` compares: the estimators on --dataset, `suncal render` against
    /// numpy_render.py (beside --numpy), `suncal calibrate` against numpy_calibrate.py.
    #[arg(long, value_delimiter = ',', default_value = "estimate,render,calibrate")]
    pub parts: Vec<NumpyPart>,
    /// Frames both renderers render in `bench numpy` (the same sun directions).
    #[arg(long = "render-frames", default_value_t = 2000)]
    pub render_frames: usize,
    /// Calibration set of `bench numpy` (frames.npy + truth.csv of sun vectors, e.g. the
    /// `calibration-set` of `suncal demo`); without it, the demo's set (800 frames of its
    /// manufactured sensor, 12 annuli, seed 1) is rendered into a scratch directory for the run.
    #[arg(long = "calibration-set")]
    pub calibration_set: Option<std::path::PathBuf>,
    /// Starting sensor of the `bench numpy` calibration; the embedded default SS-411 when
    /// omitted (written to the bench's scratch directory, so that numpy reads the same file).
    #[arg(long = "calibration-sensor")]
    pub calibration_sensor: Option<std::path::PathBuf>,
}

/// The comparisons of `bench numpy`.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum NumpyPart {
    /// NLSQ (lanes and scalar), centroid and linear phase on --dataset.
    Estimate,
    /// Physically based frames at default quality.
    Render,
    /// Vector-domain calibration (NLSQ peaks, Nelder–Mead, statistics; no bias correction).
    Calibrate,
}

/// Run `suncal bench`. Every adapter is measured, a software one included: a benchmark compares
/// backends, it does not pick one.
pub fn run(args: &BenchArgs) -> Result<()> {
    let n = args.n.unwrap_or(match args.what {
        BenchTarget::Sweep => 100,
        BenchTarget::Image => 200,
        BenchTarget::Calibrate => 800,
        BenchTarget::Numpy => 100_000,
        _ => 1_000_000,
    });
    if n == 0 || n > 100_000_000 {
        bail!("--n must be in 1..=100000000 (got {n})");
    }
    if matches!(args.what, BenchTarget::Image) && n > 20_000 {
        bail!("bench image --n is a count of frames, each rendered 15 times: at most 20000 (got {n})");
    }
    if matches!(args.what, BenchTarget::Calibrate) && n > 1_000_000 {
        bail!("bench calibrate --n is a count of observations, evaluated 200 times on each path: at most 1000000 (got {n})");
    }
    if matches!(args.what, BenchTarget::Numpy) && n > 1_000_000 {
        bail!("bench numpy --n is a count of frames it renders (1.7 kB each on disk), and numpy fits them: at most 1000000 (got {n})");
    }
    if matches!(args.what, BenchTarget::Sweep) && n > 10_000 {
        bail!("bench sweep --n is a count of points: at most 10000 (got {n})");
    }
    super::quiet_mesa();
    // Each line is printed as it is written (a long bench shows its progress; one cut short by a
    // time limit leaves the lines it finished); a closed pipe ends the run after the part.
    let mut closed = None;
    let mut report = Report::new(|line| {
        if closed.is_none() {
            closed = super::emit(format_args!("{line}")).err();
        }
    });
    let ran = bench(args, n, &mut report);
    report.finish();
    if let Some(e) = closed {
        return Err(e.into());
    }
    ran
}

/// The bench `args.what` of size `n`, written into `report`.
fn bench(args: &BenchArgs, n: usize, report: &mut Report<'_>) -> Result<()> {
    use std::fmt::Write as _;
    match args.what {
        BenchTarget::Forward => crate::bench::bench_forward(n, report),
        BenchTarget::Render => crate::bench::bench_render(n, report),
        BenchTarget::Estimate => {
            let engine = Gpu::new().map(Engine::Gpu).unwrap_or(Engine::Cpu);
            crate::bench::estimate::bench_estimate(n, &engine, report)
        }
        BenchTarget::Sweep => bench_sweep(n, report)?,
        BenchTarget::Image => super::bench_image::bench_image(n, report)?,
        BenchTarget::Calibrate => super::bench_calibrate::bench_calibrate(n, report),
        BenchTarget::Numpy => {
            check_numpy_inputs(args)?;
            // Sets the run makes itself (when not given) live here until the bench ends; made
            // only when one is.
            let mut made: Option<Scratch> = None;
            let mut sets = || -> Result<std::path::PathBuf> {
                let scratch = match &mut made {
                    Some(scratch) => scratch,
                    none => none.insert(Scratch::new("sets")?),
                };
                Ok(scratch.0.clone())
            };
            if args.parts.contains(&NumpyPart::Estimate) {
                let ds = match &args.dataset {
                    Some(ds) => ds.clone(),
                    None => usual_set(&sets()?, n, report)?,
                };
                bench_numpy(&ds, &args.numpy, &args.python, report)?;
            } else {
                let _ = writeln!(
                    report,
                    "bench numpy: whole processes, {BEST_OF_TEXT}, {} CPU threads",
                    rayon::current_num_threads()
                );
            }
            if args.parts.contains(&NumpyPart::Render) {
                let _ = write!(report, "{}", bench_numpy_render(args)?);
            }
            if args.parts.contains(&NumpyPart::Calibrate) {
                let set = match &args.calibration_set {
                    Some(set) => set.clone(),
                    None => demo_calibration_set(&sets()?, report)?,
                };
                let _ = write!(report, "{}", bench_numpy_calibrate(args, &set)?);
            }
        }
    }
    Ok(())
}

/// Frames per sweep point in `bench sweep`.
const SWEEP_FRAMES: usize = 400;

/// The spec of `bench sweep`: a grid of `n` signal levels, 400 annulus points, NLSQ.
fn sweep_spec(n: usize) -> String {
    format!(
        "seed = 1\n[points]\ncount = {SWEEP_FRAMES}\nannuli = 8\nfov_deg = 60\n[run]\nalgorithms = [\"nlsq\"]\n\
         [[vary]]\nkey = \"detector.signal_e\"\nfrom = 5000\nto = 40000\nsteps = {n}\n"
    )
}

/// Time `suncal sweep` on the CPU twins and on every GPU adapter (a software one on a twentieth
/// of the points), then the same points as separate `render` + `estimate` processes of this
/// binary, and check that both give the same NLSQ rms per point (the frames are the same through
/// `--first-id`).
fn bench_sweep(n: usize, report: &mut Report<'_>) -> Result<()> {
    use crate::sweep::{run_sweep, spec, store::Shard, Options};
    use std::fmt::Write as _;
    use std::time::Instant;
    let tmp = std::env::temp_dir().join(format!("suncal-bench-sweep-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    let result = (|| -> Result<()> {
        let _ = writeln!(
            report,
            "sweep: {n} points x {SWEEP_FRAMES} frames (grid over detector.signal_e, nlsq, default SS-411), end to end"
        );
        let mut run =
            |what: &str, engine: &Engine, points: usize, base: Option<f64>| -> Result<(f64, std::path::PathBuf)> {
                let file = tmp.join(format!("spec-{points}.toml"));
                std::fs::write(&file, sweep_spec(points))?;
                let sp = spec::load_spec(&file)?;
                let out = tmp.join(format!("sweep-{}", what.replace(' ', "-")));
                let t = Instant::now();
                let opts = Options { out: out.clone(), shard: Shard::ALL, resume: false, force: false };
                run_sweep(&sp, &opts, engine, &crate::progress::Silent)?;
                let secs = t.elapsed().as_secs_f64();
                let per_point = secs / points as f64;
                let ratio = base.map(|b| b / per_point).unwrap_or(1.0);
                let _ = writeln!(
                    report,
                    "  {what:<44} {:>8.2} s  {:>7.2} points/s  {:>8.0} frames/s  {ratio:>6.2}x",
                    secs,
                    1.0 / per_point,
                    SWEEP_FRAMES as f64 / per_point
                );
                Ok((per_point, out))
            };
        let (cpu, cpu_dir) =
            run(&format!("suncal sweep, cpu twins ({} threads)", rayon::current_num_threads()), &Engine::Cpu, n, None)?;
        if let Ok(gpu) = Gpu::new() {
            let soft = gpu.is_software();
            let points = if soft { (n / 20).max(2) } else { n };
            let what = format!(
                "suncal sweep, gpu {}{}",
                gpu.describe(),
                if soft { format!(", {points} points") } else { String::new() }
            );
            run(&what, &Engine::Gpu(gpu), points, Some(cpu))?;
        }
        let exe = std::env::current_exe()?;
        let sweep = crate::sweep::spec::load_spec(&tmp.join(format!("spec-{n}.toml")))?;
        let values = crate::sweep::design::generate(&sweep);
        let t = Instant::now();
        let mut worst = 0.0f64;
        for (i, v) in values.iter().enumerate() {
            let sensor = crate::sweep::run::point_sensor(&sweep, v).map_err(|(k, m)| anyhow::anyhow!("{k}: {m}"))?;
            let (sf, ds, est) =
                (tmp.join(format!("s{i}.toml")), tmp.join(format!("d{i}")), tmp.join(format!("e{i}.csv")));
            std::fs::write(&sf, toml::to_string(&sensor)?)?;
            let first = (i * SWEEP_FRAMES).to_string();
            let render =
                ["render", "--points", "400", "--annuli", "8", "--fov-deg", "60", "--seed", "1", "--backend", "cpu"];
            let ok = super::children::status(
                std::process::Command::new(&exe)
                    .args(render)
                    .args(["--first-id", &first, "--sensor"])
                    .arg(&sf)
                    .arg("--out")
                    .arg(&ds)
                    .stderr(std::process::Stdio::null()),
            )?
            .success()
                && super::children::status(
                    std::process::Command::new(&exe)
                        .args(["estimate", "--algorithm", "nlsq", "--backend", "cpu", "--dataset"])
                        .arg(&ds)
                        .arg("--out")
                        .arg(&est)
                        .stdout(std::process::Stdio::null())
                        .stderr(std::process::Stdio::null()),
                )?
                .success();
            if !ok {
                bail!("bench sweep: the separate render + estimate of point {i} failed");
            }
            let t2 = crate::io::read_csv(&est.display().to_string())?;
            let (cs, ce) = (t2.column("status")?, t2.column("err_rad")?);
            let errs: Vec<f64> =
                (0..t2.len()).filter(|&r| t2.text(r, cs) == "ok").filter_map(|r| t2.f64(r, ce).ok()).collect();
            let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len().max(1) as f64).sqrt();
            let recs = crate::sweep::store::read_records(&cpu_dir, &sweep.hash())?;
            let m = crate::sweep::store::read_manifest(&cpu_dir)?
                .ok_or_else(|| anyhow::anyhow!("bench sweep: no manifest"))?;
            if let Some(r) = recs.get(&i) {
                worst = worst.max((crate::sweep::report::cell(&m, r, "nlsq_rms_rad") - rms).abs() / rms);
            }
        }
        let secs = t.elapsed().as_secs_f64();
        let per_point = secs / n as f64;
        let _ = writeln!(
            report,
            "  {:<44} {:>8.2} s  {:>7.2} points/s  {:>8.0} frames/s  {:>6.2}x",
            format!("{n} x (suncal render + suncal estimate), cpu"),
            secs,
            1.0 / per_point,
            SWEEP_FRAMES as f64 / per_point,
            cpu / per_point
        );
        let _ = writeln!(
            report,
            "  same answers: largest relative difference of a point's NLSQ rms, sweep vs separate runs: {worst:.1e}"
        );
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&tmp);
    result
}

/// Wall time of one child process [s]; its stdout and stderr are discarded (stderr kept on failure).
fn timed(cmd: &mut std::process::Command) -> Result<f64> {
    let t = std::time::Instant::now();
    let (status, stderr) = super::children::status_and_stderr(cmd.stdout(std::process::Stdio::null()))
        .map_err(|e| anyhow::anyhow!("cannot run {:?}: {e}", cmd.get_program()))?;
    let secs = t.elapsed().as_secs_f64();
    if !status.success() {
        bail!("{:?} failed: {}", cmd.get_program(), String::from_utf8_lossy(&stderr).trim());
    }
    Ok(secs)
}

/// Most runs of one side of a `bench numpy` row ([`best_of_each`]).
const BEST_OF_RUNS: usize = 5;
/// Seconds of runs after which a side stops (once it has two).
const BEST_OF_BUDGET_S: f64 = 10.0;
/// What `bench numpy` says of its timing.
const BEST_OF_TEXT: &str =
    "fastest of 2-5 runs a side, the sides taking turns (until 10 s are spent; 1 past a minute), fresh outputs each";

/// One side of a `bench numpy` row: the outputs its runs write, and a run (its seconds).
struct Side<'a> {
    fresh: &'a [&'a std::path::Path],
    run: &'a mut dyn FnMut() -> Result<f64>,
}

/// The fastest of a few runs of each side, the one the machine's other work disturbed least: up
/// to [`BEST_OF_RUNS`] a side, until it has spent [`BEST_OF_BUDGET_S`], at least two unless its
/// first took over a minute. A short run suffers most from a moment's noise, and costs least to
/// repeat. The sides take turns, run by run, so that the short side's runs spread over the long
/// side's minutes rather than falling in one noisy second, and every side's fastest run comes
/// from the same stretch of the machine's load. The paths of `fresh` are removed before each
/// run, outside its time, so that every run writes its outputs anew: replacing a 16 MB file
/// costs ext4 9-24 ms inside `rename`, which a first run never pays (BENCHMARKS.md, fifteenth
/// round).
fn best_of_each(sides: &mut [Side<'_>]) -> Result<Vec<f64>> {
    // Per side: the fastest run, the seconds spent, and whether it has run enough.
    let mut state = vec![(f64::INFINITY, 0.0, false); sides.len()];
    for run in 0..BEST_OF_RUNS {
        for (side, (best, spent, done)) in sides.iter_mut().zip(state.iter_mut()) {
            if *done {
                continue;
            }
            for path in side.fresh {
                let _ = if path.is_dir() { std::fs::remove_dir_all(path) } else { std::fs::remove_file(path) };
            }
            let secs = (side.run)()?;
            (*best, *spent) = (best.min(secs), *spent + secs);
            *done = (run == 0 && secs > 60.0) || (run > 0 && *spent >= BEST_OF_BUDGET_S);
        }
    }
    Ok(state.into_iter().map(|(best, _, _)| best).collect())
}

/// [`best_of_each`] of one side and another: `(ours, theirs)`.
fn best_of_pair<'a>(ours: Side<'a>, theirs: Side<'a>) -> Result<(f64, f64)> {
    let best = best_of_each(&mut [ours, theirs])?;
    Ok((best[0], best[1]))
}

/// One `bench numpy` row: `n` frames in `ours` seconds against `theirs`, and the ratio.
fn numpy_row(what: &str, n: usize, ours: f64, theirs: f64) -> String {
    format!(
        "  {what:<22} suncal {ours:>8.3} s {:>10.0} frames/s   numpy {theirs:>8.3} s {:>9.0} frames/s   {:>6.1}x",
        n as f64 / ours,
        n as f64 / theirs,
        theirs / ours
    )
}

/// Everything `bench numpy` reads, checked before anything is timed: a missing script, an
/// interpreter without numpy or a missing set fails in the first second, not after minutes of
/// the other parts.
fn check_numpy_inputs(args: &BenchArgs) -> Result<()> {
    let has = |part| args.parts.contains(&part);
    if args.n.is_some() && (args.dataset.is_some() || !has(NumpyPart::Estimate)) {
        bail!("bench numpy: --n is the size of the set it renders for the estimators without --dataset; here it is not used");
    }
    let scripts = [
        (NumpyPart::Estimate, args.numpy.clone()),
        (NumpyPart::Render, sibling_script(args, "numpy_render.py")),
        (NumpyPart::Calibrate, sibling_script(args, "numpy_calibrate.py")),
    ];
    for (_, script) in scripts.iter().filter(|(part, _)| has(*part)) {
        if !script.is_file() {
            bail!(
                "bench numpy: no numpy script {} (--numpy names bench/numpy_ref.py, with its siblings beside it)",
                script.display()
            );
        }
    }
    let (probe, _) = super::children::status_and_stderr(
        std::process::Command::new(&args.python).args(["-c", "import numpy"]).stdout(std::process::Stdio::null()),
    )
    .map_err(|e| anyhow::anyhow!("bench numpy: cannot run --python {}: {e}", args.python))?;
    if !probe.success() {
        bail!("bench numpy: --python {} cannot import numpy", args.python);
    }
    let sets = [
        (NumpyPart::Estimate, "--dataset", args.dataset.as_ref()),
        (NumpyPart::Calibrate, "--calibration-set", args.calibration_set.as_ref()),
    ];
    for (_, flag, dir) in sets.iter().filter(|(part, _, _)| has(*part)) {
        if let Some(frames) = dir.map(|d| d.join("frames.npy")).filter(|f| !f.is_file()) {
            bail!("bench numpy: {flag}: no {}", frames.display());
        }
    }
    if let Some(sensor) = args.calibration_sensor.as_ref().filter(|s| has(NumpyPart::Calibrate) && !s.is_file()) {
        bail!("bench numpy: --calibration-sensor: no file {}", sensor.display());
    }
    Ok(())
}

/// A scratch directory of `bench numpy`, removed when dropped, and by the signal handler's
/// clean-up when the bench is interrupted (a rendered set is hundreds of megabytes).
struct Scratch(std::path::PathBuf);

impl Scratch {
    fn new(what: &str) -> Result<Scratch> {
        let dir = std::env::temp_dir().join(format!("suncal-bench-numpy-{what}-{}", std::process::id()));
        crate::io::temps::create_tracked(&dir, || std::fs::create_dir_all(&dir))
            .map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", dir.display()))?;
        Ok(Scratch(dir))
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
        crate::io::temps::untrack(&self.0);
    }
}

/// Render a set with this binary (`suncal render --backend cpu ARGS --out DIR`), saying so first.
fn render_set(dir: &std::path::Path, args: &[&str], what: &str, report: &mut Report<'_>) -> Result<()> {
    use std::fmt::Write as _;
    let _ = writeln!(report, "bench numpy: rendering {what} into {} (render {})", dir.display(), args.join(" "));
    let exe = std::env::current_exe()?;
    timed(std::process::Command::new(&exe).args(["render", "--backend", "cpu"]).args(args).arg("--out").arg(dir))?;
    Ok(())
}

/// `suncal render` arguments of the usual set of BENCHMARKS.md, `n` frames: 40 annuli over the
/// 70 deg field, seed 9 (fewer annuli for a small `n`). What `bench numpy` estimates without
/// `--dataset`, and what its render part renders.
fn usual_set_args(n: usize) -> [String; 8] {
    let annuli = (n / 50).clamp(1, 40);
    ["--points", &n.to_string(), "--annuli", &annuli.to_string(), "--fov-deg", "70", "--seed", "9"].map(String::from)
}

/// The usual set ([`usual_set_args`]) of `n` frames in `scratch`.
fn usual_set(scratch: &std::path::Path, n: usize, report: &mut Report<'_>) -> Result<std::path::PathBuf> {
    if n < 2 {
        bail!("bench numpy --n {n}: the set it renders needs at least 2 frames");
    }
    let dir = scratch.join("estimate-set");
    let args = usual_set_args(n);
    render_set(&dir, &args.each_ref().map(String::as_str), "the usual set (no --dataset)", report)?;
    Ok(dir)
}

/// The calibration set of `suncal demo` ([`super::demo::DEMO_SET`] of its manufactured sensor)
/// in `scratch`: what `bench numpy` calibrates without `--calibration-set`.
fn demo_calibration_set(scratch: &std::path::Path, report: &mut Report<'_>) -> Result<std::path::PathBuf> {
    let sensor = scratch.join("manufactured.toml");
    std::fs::write(&sensor, toml::to_string(&super::demo::demo_truth_sensor())?)
        .map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", sensor.display()))?;
    let dir = scratch.join("calibration-set");
    let d = &super::demo::DEMO_SET;
    let (sensor_arg, points, annuli, fov, seed) = (
        sensor.to_string_lossy(),
        d.points.to_string(),
        d.annuli.to_string(),
        d.fov_deg.to_string(),
        d.seed.to_string(),
    );
    let args = ["--sensor", &sensor_arg, "--points", &points, "--annuli", &annuli, "--fov-deg", &fov, "--seed", &seed];
    render_set(&dir, &args, "the demo's calibration set (no --calibration-set)", report)?;
    Ok(dir)
}

/// The numpy script `name` beside `--numpy`.
fn sibling_script(args: &BenchArgs, name: &str) -> std::path::PathBuf {
    args.numpy.with_file_name(name)
}

/// `bench numpy` render: `suncal render` of `--render-frames` field points at default quality
/// (noisy and ideal frames, truth, manifest) against numpy_render.py rendering the same sun
/// directions (from that render's truth.csv and manifest), both whole processes, the fastest of
/// a few ([`best_of`]).
fn bench_numpy_render(args: &BenchArgs) -> Result<String> {
    let n = args.render_frames;
    if n == 0 {
        return Ok(String::new());
    }
    if n < 2 {
        bail!("--render-frames {n}: at least 2 (a field of one annulus), or 0 to leave the render out");
    }
    let exe = std::env::current_exe()?;
    let tmp = Scratch::new("render")?;
    let set = tmp.0.join("set");
    let usual = usual_set_args(n);
    let script = sibling_script(args, "numpy_render.py");
    let (np_frames, np_ideal) = (tmp.0.join("np_frames.npy"), tmp.0.join("np_frames_ideal.npy"));
    // Ours first in every turn: numpy renders the truth.csv and manifest our run has just written.
    let (ours, theirs) = best_of_pair(
        Side {
            fresh: &[&set],
            run: &mut || {
                timed(
                    std::process::Command::new(&exe)
                        .args(["--force", "render", "--backend", "cpu"])
                        .args(&usual)
                        .arg("--out")
                        .arg(&set),
                )
            },
        },
        Side {
            fresh: &[&np_frames, &np_ideal],
            run: &mut || {
                timed(
                    std::process::Command::new(&args.python)
                        .arg(&script)
                        .arg("--sensor")
                        .arg(set.join("manifest.json"))
                        .arg("--truth")
                        .arg(set.join("truth.csv"))
                        .arg("--out")
                        .arg(&np_frames)
                        .arg("--ideal-out")
                        .arg(&np_ideal),
                )
            },
        },
    )?;
    Ok(format!("{}   ({n} frames, default quality, noisy + ideal)\n", numpy_row("render (cpu)", n, ours, theirs)))
}

/// `bench numpy` calibration: `suncal calibrate` of `--calibration-set` (vector domain, NLSQ
/// peaks, Nelder–Mead on eq 2.41, rho_x, rho_y, h, phi, psi, no bias correction) against
/// numpy_calibrate.py doing the same, all whole processes, the fastest of a few ([`best_of`]).
/// Three suncal rows: with `--report` (report.json, errors.csv, the two FOV maps), which numpy
/// skips; without it (the sensor file and the table, as numpy writes its fitted parameters); and
/// without it and without the peak-noise model (`--no-noise-check`), which numpy does not
/// compute either: the like-for-like row.
fn bench_numpy_calibrate(args: &BenchArgs, set: &std::path::Path) -> Result<String> {
    let params = "rho_x,rho_y,h,phi,psi";
    let exe = std::env::current_exe()?;
    let tmp = Scratch::new("calibrate")?;
    let sensor = match &args.calibration_sensor {
        Some(path) => path.clone(),
        None => {
            let path = tmp.0.join("ss411.toml");
            std::fs::write(&path, crate::sensor::DEFAULT_SENSOR_TOML)
                .map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", path.display()))?;
            path
        }
    };
    let (out, report_dir) = (tmp.0.join("cal.toml"), tmp.0.join("report"));
    let ours = |report: bool, noise_check: bool| {
        let mut cmd = std::process::Command::new(&exe);
        cmd.args(["--force", "calibrate", "--backend", "cpu", "--no-bias-correction", "--params", params])
            .arg("--sensor")
            .arg(&sensor)
            .arg("--dataset")
            .arg(set)
            .arg("--out")
            .arg(&out);
        if report {
            cmd.arg("--report").arg(&report_dir);
        }
        if !noise_check {
            cmd.arg("--no-noise-check");
        }
        move || timed(&mut cmd)
    };
    let script = sibling_script(args, "numpy_calibrate.py");
    let np_out = tmp.0.join("np_cal.json");
    let mut theirs = || {
        timed(
            std::process::Command::new(&args.python)
                .arg(&script)
                .arg(set)
                .arg("--sensor")
                .arg(&sensor)
                .args(["--params", params, "--out"])
                .arg(&np_out),
        )
    };
    let fresh: [&std::path::Path; 2] = [&out, &report_dir];
    let (mut with_report, mut bare, mut lean) = (ours(true, true), ours(false, true), ours(false, false));
    let best = best_of_each(&mut [
        Side { fresh: &fresh, run: &mut with_report },
        Side { fresh: &fresh, run: &mut bare },
        Side { fresh: &fresh, run: &mut lean },
        Side { fresh: &[&np_out], run: &mut theirs },
    ])?;
    let [with_report, bare, lean, theirs] = [best[0], best[1], best[2], best[3]];
    let frames = crate::dataset::npy::open_npy(&set.join("frames.npy"), true)?.shape().0;
    let what = format!("({frames} frames, {params}, no bias correction");
    Ok(format!(
        "{}   {what}, with --report)\n{}   {what}, no report)\n{}   {what}, no report, no noise model: as numpy)\n",
        numpy_row("calibrate (vector)", frames, with_report, theirs),
        numpy_row("calibrate (no report)", frames, bare, theirs),
        numpy_row("calibrate (lean)", frames, lean, theirs)
    ))
}

/// `bench numpy`: each estimator as a whole `suncal estimate` process of this binary and as a
/// whole process of the numpy script on the same dataset, the fastest of a few ([`best_of_each`]),
/// in one run; the ratios are numpy time over suncal time. The script is given the dataset's
/// layout and noise model. Where the dataset has a truth.csv, each lanes row has a twin on the
/// same frames without it ([`no_truth_view`]): suncal then reads what the script reads, and
/// writes no angular errors, which the script does not compute.
fn bench_numpy(ds: &std::path::Path, script: &std::path::Path, python: &str, report: &mut Report<'_>) -> Result<()> {
    use crate::detect::Layout;
    use crate::estimate::{dataset_options, width_model::WidthModel, Algorithm};
    use std::fmt::Write as _;
    let data = crate::dataset::Dataset::load(ds, None)?;
    let n = data.n_frames;
    let layout = Layout::new(&data.sensor);
    let opts = dataset_options(&data, Algorithm::Nlsq, WidthModel::default());
    let noise = &opts.noise;
    // `--key=value`: the offsets may be negative, which argparse would take for an option.
    let layout_args = [
        format!("--spacing={},{}", layout.spacing[0], layout.spacing[1]),
        format!("--delta={},{}", layout.delta[0], layout.delta[1]),
        format!("--chip={}", layout.chip),
        format!(
            "--noise={},{},{},{}",
            1.0 / noise.e_per_adu,
            noise.floor_variance(),
            noise.bias_adu,
            opts.saturation_adu
        ),
        format!("--sigma={}", crate::estimate::width_model::DEFAULT_SIGMA_PX),
    ];
    drop(data);
    let exe = std::env::current_exe()?;
    let scratch = Scratch::new("estimate")?;
    let tmp = &scratch.0;
    let (simd, cpu_avx2) = (crate::cpu::simd::Isa::current().name(), crate::cpu::simd::avx2_available());
    let _ = writeln!(
        report,
        "bench numpy: {n} frames of {}, whole processes, {BEST_OF_TEXT}, {} CPU threads; lanes on {simd} (CPU has AVX2+FMA: {cpu_avx2})",
        ds.display(),
        rayon::current_num_threads()
    );
    let _ = writeln!(report, "  numpy script arguments: {}", layout_args.join(" "));
    // numpy_ref.py reads no truth.csv and computes no errors: the same frames and manifest
    // without it give the rows that do what numpy does (where the dataset has a truth).
    let bare = match ds.join("truth.csv").exists() {
        true => Some(no_truth_view(ds, &tmp.join("no-truth"))?),
        false => None,
    };
    // The algorithm (as both tools name it) and suncal's CPU path.
    let runs: [(&str, &str); 4] =
        [("nlsq", "lanes"), ("nlsq", "scalar"), ("centroid", "lanes"), ("linear-phase", "lanes")];
    for (alg, cpu) in runs {
        let (out, out_bare, np_out) = (tmp.join("est.csv"), tmp.join("est-no-truth.csv"), tmp.join("np.csv"));
        let ours = |dataset: &std::path::Path, out: &std::path::Path| {
            let mut cmd = std::process::Command::new(&exe);
            cmd.args(["--force", "estimate", "--backend", "cpu", "--algorithm", alg, "--nlsq-cpu", cpu])
                .arg("--dataset")
                .arg(dataset)
                .arg("--out")
                .arg(out);
            move || timed(&mut cmd)
        };
        let mut theirs = || {
            timed(
                std::process::Command::new(python)
                    .arg(script)
                    .arg(ds)
                    .args(["--algorithm", alg])
                    .args(&layout_args)
                    .arg("--out")
                    .arg(&np_out),
            )
        };
        let what = if alg == "nlsq" { format!("nlsq ({cpu})") } else { alg.to_string() };
        let mut with_truth = ours(ds, &out);
        // The scalar row is the reference the lanes are measured against; it needs no twin.
        match bare.as_deref().filter(|_| cpu == "lanes") {
            Some(bare) => {
                let mut without = ours(bare, &out_bare);
                let best = best_of_each(&mut [
                    Side { fresh: &[&out], run: &mut with_truth },
                    Side { fresh: &[&out_bare], run: &mut without },
                    Side { fresh: &[&np_out], run: &mut theirs },
                ])?;
                let _ = writeln!(report, "{}", numpy_row(&what, n, best[0], best[2]));
                let _ = writeln!(
                    report,
                    "{}   (no truth.csv: as numpy)",
                    numpy_row(&format!("{what}, no truth"), n, best[1], best[2])
                );
            }
            None => {
                let (o, t) = best_of_pair(
                    Side { fresh: &[&out], run: &mut with_truth },
                    Side { fresh: &[&np_out], run: &mut theirs },
                )?;
                let _ = writeln!(report, "{}", numpy_row(&what, n, o, t));
            }
        }
    }
    Ok(())
}

/// `dir`: the dataset `ds` without its truth.csv (its frames.npy and manifest.json linked, not
/// copied), for the estimator rows that read what numpy_ref.py reads.
fn no_truth_view(ds: &std::path::Path, dir: &std::path::Path) -> Result<std::path::PathBuf> {
    std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", dir.display()))?;
    for name in ["frames.npy", "manifest.json"] {
        let (from, to) = (ds.join(name), dir.join(name));
        if !from.exists() {
            continue;
        }
        let from = std::fs::canonicalize(&from).map_err(|e| anyhow::anyhow!("{}: {e}", from.display()))?;
        #[cfg(unix)]
        let linked = std::os::unix::fs::symlink(&from, &to);
        #[cfg(not(unix))]
        let linked = std::fs::copy(&from, &to).map(|_| ());
        linked.map_err(|e| anyhow::anyhow!("{}: cannot link {}: {e}", to.display(), from.display()))?;
    }
    Ok(dir.to_path_buf())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The view has the dataset's frames and manifest, byte for byte, and no truth.csv.
    #[test]
    fn the_no_truth_view_holds_the_frames_and_manifest_only() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dir.path().join("set");
        std::fs::create_dir(&ds).unwrap();
        for (name, text) in [("frames.npy", "frames"), ("manifest.json", "{}"), ("truth.csv", "id\n")] {
            std::fs::write(ds.join(name), text).unwrap();
        }
        let view = no_truth_view(&ds, &dir.path().join("view")).unwrap();
        assert_eq!(std::fs::read(view.join("frames.npy")).unwrap(), b"frames");
        assert_eq!(std::fs::read(view.join("manifest.json")).unwrap(), b"{}");
        assert!(!view.join("truth.csv").exists());
    }

    /// Runs the policy takes for runs of a given length, each starting without the last one's
    /// outputs, and the sides taking turns.
    #[test]
    fn best_of_each_repeats_short_runs_takes_turns_and_starts_each_fresh() {
        let runs = |secs: &[f64]| {
            let mut k = 0;
            let best = best_of_each(&mut [Side {
                fresh: &[],
                run: &mut || {
                    k += 1;
                    Ok(secs[(k - 1).min(secs.len() - 1)])
                },
            }])
            .unwrap();
            (k, best[0])
        };
        assert_eq!(runs(&[0.03, 0.02, 0.05]), (5, 0.02), "short runs: all five");
        assert_eq!(runs(&[6.0, 5.0]), (2, 5.0), "two runs spend the budget");
        assert_eq!(runs(&[3.0, 4.0, 2.5, 9.0]), (4, 2.5), "until ten seconds are spent");
        assert_eq!(runs(&[61.0, 1.0]), (1, 61.0), "one run past a minute");
        // A short side and a long one: turns while both run, then the short side's last runs.
        let order = std::cell::RefCell::new(String::new());
        let mut short = || {
            order.borrow_mut().push('s');
            Ok(0.01)
        };
        let mut long = || {
            order.borrow_mut().push('L');
            Ok(6.0)
        };
        let (s, l) = best_of_pair(Side { fresh: &[], run: &mut short }, Side { fresh: &[], run: &mut long }).unwrap();
        assert_eq!((order.borrow().as_str(), s, l), ("sLsLsss", 0.01, 6.0));
        let dir = tempfile::tempdir().unwrap();
        let (file, folder) = (dir.path().join("out.csv"), dir.path().join("report"));
        let mut seen = Vec::new();
        best_of_each(&mut [Side {
            fresh: &[&file, &folder],
            run: &mut || {
                seen.push(file.exists() || folder.exists());
                std::fs::write(&file, "x")?;
                std::fs::create_dir_all(folder.join("inner"))?;
                Ok(0.01)
            },
        }])
        .unwrap();
        assert_eq!(seen, [false; BEST_OF_RUNS], "every run starts without the outputs");
    }
}
