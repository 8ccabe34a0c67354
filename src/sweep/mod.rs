//! Parameter sweeps and Monte Carlo tolerance studies (`suncal sweep`): a spec names the base
//! sensor, the field points, what each point runs and which sensor keys vary how; every point's
//! values, seeds and frame ids are functions of the spec and the point's index alone, so shards
//! of a sweep, run anywhere in any order, merge into the unsharded result byte for byte.
//!
//! Layer: studies, above the workflows (it calibrates) and below the command line.

pub mod design;
pub mod keys;
pub mod report;
pub mod run;
pub mod sensitivity;
pub mod spec;
pub mod store;

use crate::engine::Engine;
use crate::progress::Progress;
use rayon::prelude::*;
use spec::Spec;
use std::path::{Path, PathBuf};
use store::{Counts, Manifest, Record, Shard, SweepDir};
use thiserror::Error;

/// Why a sweep could not run; every message is one line naming the file, entry or shard.
#[derive(Debug, Error)]
pub enum SweepError {
    /// The spec file is unreadable or an entry is wrong.
    #[error("{0}")]
    Spec(String),
    /// Bad arguments or directories (shards, resume, merge).
    #[error("{0}")]
    Input(String),
    /// A file could not be written or read.
    #[error("{0}")]
    Io(String),
    /// A point's frames could not be rendered or estimated.
    #[error(transparent)]
    Render(#[from] crate::render::run::RenderError),
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    #[error(transparent)]
    Calibrate(#[from] crate::calibrate::CalibrateError),
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
}

/// How to run a sweep.
#[derive(Debug, Clone)]
pub struct Options {
    pub out: PathBuf,
    pub shard: Shard,
    pub resume: bool,
    pub force: bool,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct Summary {
    pub manifest: Manifest,
    /// Points evaluated by this run (not those found done).
    pub evaluated: usize,
    /// Whether the tables and plots of the whole design were written (unsharded or merged).
    pub whole: bool,
}

/// The header of `results.csv`: `point`, the keys, the metrics, `status`, `message`.
pub fn columns(spec: &Spec) -> Vec<String> {
    let mut c = vec!["point".to_string()];
    c.extend(spec.vary.iter().map(|v| v.key.clone()));
    c.extend(run::metric_columns(spec));
    c.extend(["status".to_string(), "message".to_string()]);
    c
}

fn manifest(spec: &Spec, shard: Shard, engine: &str, counts: Counts) -> Manifest {
    Manifest {
        kind: store::KIND.into(),
        suncal_version: env!("CARGO_PKG_VERSION").into(),
        spec_hash: spec.hash(),
        seed: spec.seed,
        design: spec::design_name(spec.design).into(),
        keys: spec.vary.iter().map(|v| v.key.clone()).collect(),
        columns: columns(spec),
        shard,
        backend: engine.into(),
        complete: false,
        counts,
        rejected: Vec::new(),
        failed: Vec::new(),
        merged_from: Vec::new(),
        wall_time_s: 0.0,
        spec: serde_json::to_value(spec).unwrap_or_default(),
    }
}

/// Fill the manifest's counts and lists from the records.
fn tally(m: &mut Manifest, recs: &std::collections::BTreeMap<usize, Record>) {
    use run::PointStatus as S;
    m.counts.done = recs.len();
    m.counts.ok = recs.values().filter(|r| r.status == S::Ok).count();
    m.counts.non_physical = recs.values().filter(|r| r.status == S::NonPhysical).count();
    m.counts.failed = recs.values().filter(|r| r.status == S::Failed).count();
    m.rejected = recs.values().filter(|r| r.status == S::NonPhysical).map(|r| (r.point, r.message.clone())).collect();
    m.failed = recs.values().filter(|r| r.status == S::Failed).map(|r| (r.point, r.message.clone())).collect();
    m.complete = m.counts.done == m.counts.here;
}

/// Run (or resume) the points of `opts.shard` of `spec` on `engine`, committing each point as
/// it finishes; when the shard is the whole sweep, write the tables and plots too.
pub fn run_sweep(spec: &Spec, opts: &Options, engine: &Engine, progress: &dyn Progress) -> Result<Summary, SweepError> {
    let t0 = std::time::Instant::now();
    let hash = spec.hash();
    let dir = SweepDir::open(&opts.out, &hash, opts.shard, opts.resume, opts.force)?;
    let values = design::generate(spec);
    let total = values.len();
    let mine: Vec<usize> = (0..total).filter(|&i| opts.shard.contains(i)).collect();
    let counts = Counts { design: total, here: mine.len(), ..Counts::default() };
    let mut m = manifest(spec, opts.shard, engine.name(), counts);
    let done = dir.records(&hash)?;
    // Failed points run again on resume (Basilisk's re-run of failed runs); the others are kept.
    let pending: Vec<usize> =
        mine.iter().copied().filter(|i| done.get(i).is_none_or(|r| r.status == run::PointStatus::Failed)).collect();
    store::write_atomic(&opts.out.join("manifest.json"), &to_json(&m)?)?;
    progress.start(pending.len() as u64, "sweep points");
    let commit = |i: usize, e: run::Evaluated| -> Result<(), SweepError> {
        let rec = Record {
            point: i,
            spec_hash: hash.clone(),
            status: e.status,
            values: values[i].iter().map(|&v| crate::io::num(v)).collect(),
            cells: e.cells,
            message: e.message,
        };
        dir.commit(&rec)
    };
    let structural = spec.vary.iter().any(|v| keys::is_structural(&v.key));
    if engine.gpu().is_some() && !structural {
        // On a GPU many points' frames go into one dispatch, each frame with its own sensor block.
        let per_batch = (crate::stages::render::MAX_CHUNK_FRAMES / spec.frames_per_point().max(1)).max(1);
        for batch in pending.chunks(per_batch) {
            let points: Vec<(usize, &[f64])> = batch.iter().map(|&i| (i, values[i].as_slice())).collect();
            for (i, e) in run::evaluate_batch(spec, &points, engine) {
                commit(i, e)?;
                progress.advance(1);
            }
        }
    } else {
        // On the CPU the points run side by side (each one parallel inside as well).
        pending.par_iter().try_for_each(|&i| {
            commit(i, run::evaluate(spec, i, &values[i], engine))?;
            progress.advance(1);
            Ok::<(), SweepError>(())
        })?;
    }
    progress.finish();
    let recs = dir.records(&hash)?;
    let recs: std::collections::BTreeMap<usize, Record> =
        recs.into_iter().filter(|(i, _)| opts.shard.contains(*i) && *i < total).collect();
    tally(&mut m, &recs);
    m.wall_time_s = t0.elapsed().as_secs_f64();
    let whole = opts.shard.n == 1 && m.complete;
    report::write_tables(&opts.out, &m, &recs, whole)?;
    store::write_atomic(&opts.out.join("manifest.json"), &to_json(&m)?)?;
    Ok(Summary { manifest: m, evaluated: pending.len(), whole })
}

/// Merge complete shard directories into `out` (a new sweep directory, or a sweep replaced with
/// `force`): the records, `results.csv` identical to an unsharded run's, and the tables and plots.
pub fn merge(out: &Path, shards: &[PathBuf], force: bool) -> Result<Summary, SweepError> {
    let t0 = std::time::Instant::now();
    let (first, recs) = store::gather(shards)?;
    for s in shards {
        if same_dir(s, out) {
            return Err(SweepError::Input(format!(
                "{}: --out is one of the shards: merge into a new directory",
                out.display()
            )));
        }
    }
    let dir = SweepDir::open(out, &first.spec_hash, Shard::ALL, false, force)?;
    for r in recs.values() {
        dir.commit(r)?;
    }
    let mut m = first;
    m.shard = Shard::ALL;
    m.counts.here = m.counts.design;
    m.merged_from = shards.iter().map(|s| s.display().to_string()).collect();
    tally(&mut m, &recs);
    m.wall_time_s = t0.elapsed().as_secs_f64();
    report::write_tables(out, &m, &recs, true)?;
    store::write_atomic(&out.join("manifest.json"), &to_json(&m)?)?;
    Ok(Summary { manifest: m, evaluated: 0, whole: true })
}

fn same_dir(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    }
}

fn to_json(m: &Manifest) -> Result<Vec<u8>, SweepError> {
    let mut v = serde_json::to_vec_pretty(m).map_err(|e| SweepError::Io(e.to_string()))?;
    v.push(b'\n');
    Ok(v)
}
