//! `suncal width-fit`: the chapter-3 peak-width model (eq 3.4 quartic per family) from a dataset.

use super::check_outputs;
use crate::dataset::Dataset;
use crate::engine::Engine;
use crate::estimate::{estimate_frames, Algorithm, EstimateOptions};
use crate::io::AtomicFile;
use crate::say;
use anyhow::{Context, Result};
use std::io::Write;
use std::path::PathBuf;

/// Arguments of `suncal width-fit`.
#[derive(clap::Args, Debug)]
pub struct WidthFitArgs {
    /// Dataset directory.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Sensor; by default the dataset manifest's.
    #[arg(long)]
    pub sensor: Option<PathBuf>,
    /// Width-model TOML to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Plot of widths by array position (PNG); beside --out when omitted.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// Run `suncal width-fit`.
pub fn run(args: &WidthFitArgs, force: bool) -> Result<()> {
    let plot = args.plot.clone().unwrap_or_else(|| args.out.with_extension("png"));
    check_outputs(&[("--out", &args.out), ("--plot", &plot)], force)?;
    let ds = Dataset::load(&args.dataset, args.sensor.as_deref())?;
    for n in &ds.notes {
        eprintln!("suncal: {n}");
    }
    let engine = Engine::Cpu;
    let opts = EstimateOptions::new(&ds.sensor, Algorithm::Centroid);
    let est = estimate_frames(&ds.sensor, &ds.frames, &opts, &engine)?;
    let samples = crate::widthfit::width_samples(&ds.sensor, &ds.frames, &est);
    let model = crate::widthfit::fit_width_model(&samples)?;
    let mut f = AtomicFile::create(&args.out.display().to_string())?;
    f.write_all(model.to_toml().as_bytes()).context("cannot write the width model")?;
    f.commit()?;
    crate::widthfit::plot_widths(&plot, &samples, &model, ds.sensor.pixels)?;
    say!(
        "width-fit: {} peaks; x: sigma = {:.3e}(x-{:.2})^4 + {:.3e}(x-{:.2})^2 + {:.4}; y: sigma = {:.3e}(x-{:.2})^4 + {:.3e}(x-{:.2})^2 + {:.4}",
        samples.len(),
        model.x.a,
        model.x.x0,
        model.x.b,
        model.x.x0,
        model.x.c,
        model.y.a,
        model.y.x0,
        model.y.b,
        model.y.x0,
        model.y.c
    );
    Ok(())
}
