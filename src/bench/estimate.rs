//! Throughput of the estimators (for `suncal bench`): frames per second and pixel-fits per
//! second (frames × pixels an estimator reads), on noisy rendered frames of the default sensor
//! (an 800-point field set tiled to the batch size), for 10^4, 10^5 and 10^6 frames up to `n`.
//! NLSQ on the CPU twin and, when an adapter exists, on the GPU both end to end (detection,
//! matching, fit, inverse) and kernel only (upload, fits, readback of prepared setups).

use super::Report;
use crate::cpu::simd::Isa;
use crate::detect::Layout;
use crate::engine::Engine;
use crate::estimate::nlsq::{CpuFit, Nlsq};
use crate::estimate::{estimate_frames, prepare, Algorithm, EstimateOptions, FrameContext};
use crate::gpu::Gpu;
use crate::render::run::Renderer;
use crate::render::RenderOptions;
use crate::Sensor;
use std::fmt::Write;
use std::time::Instant;

/// `n` frames: 800 noisy renders of the field tiled (rows repeat every 800).
pub fn bench_frames(sensor: &Sensor, n: usize) -> Vec<f32> {
    let suns: Vec<[f64; 3]> = crate::fieldpoints::annulus_points(800, 12, 70f64.to_radians())
        .map(|p| p.iter().map(|q| q.s0).collect())
        .unwrap_or_default();
    let base = Renderer::new(sensor, RenderOptions::default(), 1).render_cpu(0, &suns).counts;
    let base: Vec<f32> = base.iter().map(|&c| c as f32).collect();
    let px = sensor.pixels as usize;
    (0..n).flat_map(|i| base[(i % 800) * px..(i % 800 + 1) * px].iter().copied()).collect()
}

/// Pixels an estimator reads per frame (NLSQ and profile: their fit windows, measured over
/// the first 800 frames; centroid and linear-phase: their windows at sigma 1.15, four peaks).
fn pixels_used(sensor: &Sensor, alg: Algorithm, frames: &[f32]) -> f64 {
    let px = sensor.pixels as usize;
    let o = EstimateOptions::new(sensor, alg);
    let layout = Layout::new(sensor);
    let windows = |f: &[f32]| -> Option<usize> {
        let prep = prepare(f, &layout, &o, &mut Vec::new()).ok()?;
        let ctx = FrameContext { frame: f, prep: &prep };
        let (lo, hi) = match alg {
            Algorithm::Nlsq => {
                let s = Nlsq::new(layout, &o).setup(&ctx);
                (s.lo, s.hi)
            }
            _ => {
                let s = crate::estimate::profile::Profile::new(sensor, &o).setup(&ctx);
                (s.lo, s.hi)
            }
        };
        Some((0..4).map(|r| (hi[r] - lo[r]) as usize).sum())
    };
    match alg {
        Algorithm::Centroid => 4.0 * 7.0,
        Algorithm::LinearPhase => 4.0 * 11.0,
        Algorithm::Nlsq | Algorithm::Profile => {
            let used: Vec<usize> = frames.chunks(px).take(800).filter_map(windows).collect();
            used.iter().sum::<usize>() as f64 / used.len().max(1) as f64
        }
    }
}

fn line(report: &mut Report<'_>, what: &str, n: usize, secs: f64, pixels: f64) {
    let fps = n as f64 / secs.max(1e-9);
    let _ = writeln!(
        report,
        "  {what:<50} {n:>8} frames {:>9.3} s {fps:>12.0} frames/s {:>10.3e} pixel-fits/s",
        secs,
        fps * pixels
    );
}

/// Every CPU line: centroid, the NLSQ scalar twin then its lanes path on the baseline
/// instruction set and on this CPU's best, linear phase, the same three for the profile fit.
fn runs() -> [(Algorithm, CpuFit); 8] {
    [
        (Algorithm::Centroid, CpuFit::Lanes),
        (Algorithm::Nlsq, CpuFit::Scalar),
        (Algorithm::Nlsq, CpuFit::LanesBaseline),
        (Algorithm::Nlsq, CpuFit::Lanes),
        (Algorithm::LinearPhase, CpuFit::Lanes),
        (Algorithm::Profile, CpuFit::Scalar),
        (Algorithm::Profile, CpuFit::LanesBaseline),
        (Algorithm::Profile, CpuFit::Lanes),
    ]
}

/// Seconds of the NLSQ and profile runs, for the ratios of their lines.
#[derive(Default)]
struct Secs {
    nlsq_scalar: Option<f64>,
    nlsq_baseline: Option<f64>,
    nlsq_lanes: Option<f64>,
    profile_scalar: Option<f64>,
    profile_baseline: Option<f64>,
}

/// The label of one CPU line, with its ratios to the runs before it.
fn label(alg: Algorithm, cpu: CpuFit, secs: f64, t: &mut Secs) -> String {
    let ratio = |base: Option<f64>| base.map(|b| b / secs.max(1e-9)).unwrap_or(f64::NAN);
    let (base, best) = (Isa::Baseline.name(), cpu.isa().name());
    match (alg, cpu) {
        (Algorithm::Nlsq, CpuFit::Scalar) => {
            t.nlsq_scalar = Some(secs);
            "nlsq (cpu scalar f64 twin)".to_string()
        }
        (Algorithm::Nlsq, CpuFit::LanesBaseline) => {
            t.nlsq_baseline = Some(secs);
            format!("nlsq (cpu lanes {base}, {:.1}x scalar)", ratio(t.nlsq_scalar))
        }
        (Algorithm::Nlsq, CpuFit::Lanes) => {
            t.nlsq_lanes = Some(secs);
            format!(
                "nlsq (cpu lanes {best}, {:.1}x scalar, {:.2}x {base})",
                ratio(t.nlsq_scalar),
                ratio(t.nlsq_baseline)
            )
        }
        (Algorithm::Profile, CpuFit::Scalar) => {
            t.profile_scalar = Some(secs);
            format!("profile (cpu scalar f64 twin, {:.2}x nlsq scalar)", ratio(t.nlsq_scalar))
        }
        (Algorithm::Profile, CpuFit::LanesBaseline) => {
            t.profile_baseline = Some(secs);
            format!("profile (cpu lanes {base}, {:.1}x scalar)", ratio(t.profile_scalar))
        }
        (Algorithm::Profile, CpuFit::Lanes) => format!(
            "profile (cpu lanes {best}, {:.1}x scalar, {:.2}x {base}, {:.2}x nlsq lanes)",
            ratio(t.profile_scalar),
            ratio(t.profile_baseline),
            ratio(t.nlsq_lanes)
        ),
        _ => format!("{} (cpu)", alg.name()),
    }
}

/// The throughput report for batches of 10^4, 10^5, 10^6 frames (those up to `n`); the GPU
/// lines when `engine` is a GPU, written into `report`.
pub fn bench_estimate(n: usize, engine: &Engine, report: &mut Report<'_>) {
    let sensor = Sensor::ss411();
    let sizes: Vec<usize> = [10_000usize, 100_000, 1_000_000].into_iter().filter(|&s| s <= n.max(10_000)).collect();
    let top = *sizes.last().unwrap_or(&10_000);
    let frames = bench_frames(&sensor, top);
    let px = sensor.pixels as usize;
    let threads = rayon::current_num_threads();
    let _ = writeln!(
        report,
        "suncal bench estimate: default sensor, noisy rendered frames, {threads} CPU threads, lanes on {} (baseline {}; CPU has AVX2+FMA: {})",
        Isa::current().name(),
        Isa::Baseline.name(),
        crate::cpu::simd::avx2_available()
    );
    for &size in &sizes {
        let batch = &frames[..size * px];
        let mut secs_of = Secs::default();
        for (alg, cpu) in runs() {
            let mut o = EstimateOptions::new(&sensor, alg);
            o.nlsq.cpu = cpu;
            o.profile.cpu = cpu;
            let pixels = pixels_used(&sensor, alg, batch);
            let t = Instant::now();
            let r = estimate_frames(&sensor, batch, &o, &Engine::Cpu);
            let secs = t.elapsed().as_secs_f64();
            std::hint::black_box(r.ok());
            let what = label(alg, cpu, secs, &mut secs_of);
            line(report, &what, size, secs, pixels);
        }
        if let Engine::Gpu(gpu) = engine {
            gpu_lines(report, &sensor, gpu, engine, batch, size);
        }
    }
}

/// NLSQ on the GPU: end to end, and the kernel alone on prepared setups.
fn gpu_lines(report: &mut Report<'_>, sensor: &Sensor, gpu: &Gpu, engine: &Engine, batch: &[f32], size: usize) {
    let px = sensor.pixels as usize;
    let o = EstimateOptions::new(sensor, Algorithm::Nlsq);
    let pixels = pixels_used(sensor, Algorithm::Nlsq, batch);
    let t = Instant::now();
    let r = estimate_frames(sensor, batch, &o, engine);
    let secs = t.elapsed().as_secs_f64();
    match r {
        Ok(_) => line(report, &format!("nlsq (gpu {}, end to end)", gpu.info.name), size, secs, pixels),
        Err(e) => {
            let _ = writeln!(report, "  nlsq (gpu): {e}");
            return;
        }
    }
    let op = EstimateOptions::new(sensor, Algorithm::Profile);
    let t = Instant::now();
    let r = estimate_frames(sensor, batch, &op, engine);
    let secs = t.elapsed().as_secs_f64();
    if r.is_ok() {
        let pixels = pixels_used(sensor, Algorithm::Profile, batch);
        line(report, &format!("profile (gpu {}, end to end)", gpu.info.name), size, secs, pixels);
    }
    let layout = Layout::new(sensor);
    let nlsq = Nlsq::new(layout, &o);
    let (mut setups, mut packed) = (Vec::with_capacity(size), Vec::with_capacity(batch.len()));
    for f in batch.chunks(px) {
        if let Ok(prep) = prepare(f, &layout, &o, &mut Vec::new()) {
            setups.push(nlsq.setup(&FrameContext { frame: f, prep: &prep }));
            packed.extend_from_slice(f);
        }
    }
    let Ok(kernel) = gpu.nlsq_kernel() else { return };
    let t = Instant::now();
    let r = kernel.run(gpu, &nlsq.params, &setups, &packed, usize::MAX);
    let secs = t.elapsed().as_secs_f64();
    if r.is_ok() {
        line(report, "nlsq (gpu kernel: upload, fit, readback)", setups.len(), secs, pixels);
    }
}
