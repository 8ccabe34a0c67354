//! `suncal sweep`: parameter sweeps and Monte Carlo tolerance studies from a TOML spec, in
//! deterministic shards that resume after a kill and merge into the unsharded result.

use super::progress::Reporter;
use crate::engine::Backend;
use crate::say;
use crate::sweep::report::cell;
use crate::sweep::store::{Manifest, Shard};
use crate::sweep::{merge, run_sweep, spec::load_spec, Options, Summary};
use anyhow::{bail, Result};
use std::path::PathBuf;

/// Arguments of `suncal sweep`.
#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
pub struct SweepArgs {
    #[command(subcommand)]
    pub action: Option<SweepAction>,
    /// The sweep spec (TOML; README "Sweeps" and assets/sweeps/ for the keys).
    #[arg(long)]
    pub spec: Option<PathBuf>,
    /// The sweep directory: points/, results.csv, manifest.json, sensitivity.csv, plots/.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Run only shard K of N (points i with i mod N = K - 1); merge the shards with `sweep merge`.
    #[arg(long)]
    pub shard: Option<String>,
    /// Finish an interrupted run in --out (same spec and shard): done points are kept, failed
    /// ones run again.
    #[arg(long)]
    pub resume: bool,
    /// Engine: a hardware GPU, else the CPU twins (auto); `gpu` also takes a software adapter.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: Backend,
}

/// `suncal sweep merge`.
#[derive(clap::Subcommand, Debug)]
pub enum SweepAction {
    /// Merge the complete shards of one spec into one sweep directory.
    Merge(MergeArgs),
}

/// Arguments of `suncal sweep merge`.
#[derive(clap::Args, Debug)]
pub struct MergeArgs {
    /// The merged sweep directory (new, or a sweep replaced with --force).
    #[arg(long)]
    pub out: PathBuf,
    /// The shard directories (every shard K/N of one spec, each complete).
    #[arg(required = true)]
    pub shards: Vec<PathBuf>,
}

/// Run `suncal sweep` or `suncal sweep merge`.
pub fn run(args: &SweepArgs, force: bool) -> Result<()> {
    if let Some(SweepAction::Merge(m)) = &args.action {
        let s = merge(&m.out, &m.shards, force)?;
        eprintln!("suncal: merged {} shards into {}", m.shards.len(), m.out.display());
        return summarise(&s, &m.out);
    }
    let (Some(spec_path), Some(out)) = (&args.spec, &args.out) else {
        bail!("sweep needs --spec FILE and --out DIR (or `sweep merge --out DIR SHARD_DIR...`)");
    };
    let shard = match &args.shard {
        Some(s) => Shard::parse(s)?,
        None => Shard::ALL,
    };
    let spec = load_spec(spec_path)?;
    let total = spec.point_count();
    eprintln!(
        "suncal: sweep {}: {} design, {total} points, {} frames a point, shard {shard}",
        spec_path.display(),
        crate::sweep::spec::design_name(spec.design),
        spec.frames_per_point()
    );
    let engine = super::engine(args.backend)?;
    let opts = Options { out: out.clone(), shard, resume: args.resume, force };
    let s = run_sweep(&spec, &opts, &engine, &Reporter::per_unit())?;
    if !s.whole {
        eprintln!(
            "suncal: shard {shard} written; sensitivity and plots come with `suncal sweep merge --out DIR` of all {} shards",
            shard.n
        );
    }
    summarise(&s, out)
}

/// The summary on stdout: counts, and per RMS metric its range over the points.
fn summarise(s: &Summary, out: &std::path::Path) -> Result<()> {
    let m = &s.manifest;
    let c = m.counts;
    say!(
        "sweep {}: {} of {} points done (shard {}; {} run now): {} ok, {} non-physical (rejected), {} failed",
        out.display(),
        c.done,
        c.here,
        m.shard,
        s.evaluated,
        c.ok,
        c.non_physical,
        c.failed
    );
    let recs = crate::sweep::store::read_records(out, &m.spec_hash)?;
    for metric in m.columns.iter().filter(|c| c.ends_with("_rms_rad")) {
        let mut v: Vec<(f64, usize)> =
            recs.values().map(|r| (cell(m, r, metric), r.point)).filter(|x| x.0.is_finite()).collect();
        if v.is_empty() {
            continue;
        }
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (lo, hi, med) = (v[0], v[v.len() - 1], v[v.len() / 2].0);
        say!(
            "  {metric:<24} min {:.4} mrad (point {})   median {:.4}   max {:.4} mrad (point {})",
            lo.0 * 1e3,
            lo.1,
            med * 1e3,
            hi.0 * 1e3,
            hi.1
        );
    }
    dominant(m, out)?;
    if c.failed > 0 {
        say!("  {} failed points: `--resume` runs them again; reasons in manifest.json", c.failed);
    }
    Ok(())
}

/// For random designs: the key with the largest total Sobol index (or |SRC|) per metric.
fn dominant(m: &Manifest, out: &std::path::Path) -> Result<()> {
    let p = out.join("sensitivity.csv");
    if !p.is_file() {
        return Ok(());
    }
    let t = crate::io::read_csv(&p.display().to_string())?;
    let (cm, ck, ct) = (t.column("metric")?, t.column("key")?, t.column("st")?);
    // The regression with the better fit: on the values, or on the deviations from the base.
    let (cs, cr, cd, cdr) = (t.column("src")?, t.column("src_r2")?, t.column("src_dev")?, t.column("src_dev_r2")?);
    let mut best: std::collections::BTreeMap<String, (f64, String, &str)> = Default::default();
    for r in 0..t.len() {
        let num = |c: usize| t.text(r, c).parse::<f64>().unwrap_or(f64::NAN);
        let (score, what) = match t.text(r, ct).parse::<f64>() {
            Ok(st) => (st, "total Sobol index"),
            Err(_) if num(cdr) > num(cr) => (num(cd).abs(), "|SRC| on |deviation|"),
            Err(_) => (num(cs).abs(), "|SRC|"),
        };
        let e = best.entry(t.text(r, cm).to_string()).or_insert((f64::NEG_INFINITY, String::new(), what));
        if score > e.0 {
            *e = (score, t.text(r, ck).to_string(), what);
        }
    }
    for (metric, (score, key, what)) in best {
        if score.is_finite() && metric.ends_with("_rms_rad") {
            say!("  {metric:<24} driven most by {key} ({what} {score:.3}; sensitivity.csv, {} design)", m.design);
        }
    }
    Ok(())
}
