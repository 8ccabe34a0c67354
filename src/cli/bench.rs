//! `suncal bench`: throughput of every backend, measured in one run (the report goes to stdout).

use crate::engine::Engine;
use crate::gpu::Gpu;
use crate::say;
use anyhow::{bail, Result};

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

/// Arguments of `suncal bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// What to measure.
    #[arg(value_enum, default_value = "forward")]
    pub what: BenchTarget,
    /// Batch size.
    #[arg(long, default_value_t = 1_000_000)]
    pub n: usize,
}

/// Run `suncal bench`. Every adapter is measured, a software one included: a benchmark compares
/// backends, it does not pick one.
pub fn run(args: &BenchArgs) -> Result<()> {
    if args.n == 0 || args.n > 100_000_000 {
        bail!("--n must be in 1..=100000000 (got {})", args.n);
    }
    super::quiet_mesa();
    let report = match args.what {
        BenchTarget::Forward => crate::bench::bench_forward(args.n),
        BenchTarget::Render => crate::bench::bench_render(args.n),
        BenchTarget::Estimate => {
            let engine = Gpu::new().map(Engine::Gpu).unwrap_or(Engine::Cpu);
            crate::bench::estimate::bench_estimate(args.n, &engine)
        }
    };
    say!("{report}");
    Ok(())
}
