//! `suncal ekf`: one case or the four-case study, with per-step CSV, `summary.json` and PNG
//! plots (like thesis Figs 5.1–5.6) written atomically into `--out`.
//!
//! - `args`: the arguments and their checks.
//! - `geometry`: the geometry-fed cases (one case, the four-case study, the sweep).
//! - `frames`: `--frames`, the filter fed by estimated frames beside its geometry-fed twin.
//! - `out`: what every case writes and prints.

mod args;
mod frames;
mod geometry;
mod out;

use anyhow::{bail, Context, Result};
pub use args::{setup, EkfArgs};
use out::Out;

/// Run `suncal ekf`.
pub fn run(args: &EkfArgs, force: bool) -> Result<()> {
    let (scn, fs) = setup(args)?;
    if !args.cases && args.sensor.is_none() {
        bail!("give --sensor generic|ss411|FILE, or --cases for the four-case study");
    }
    crate::cli::check_outputs(&[("--out", &args.out)], force)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create the output directory", args.out.display()))?;
    let out = Out(args.out.clone());
    if args.frames {
        frames::run_frames(args, &scn, &fs, &out)
    } else if args.cases {
        geometry::run_cases(args, &scn, &fs, &out)
    } else {
        geometry::run_single(args, &scn, &fs, &out)
    }
}
