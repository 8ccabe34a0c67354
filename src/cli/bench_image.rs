//! `suncal bench image`: the image-domain calibration's Jacobian step on every backend, measured
//! in one run: the central-difference derivative frames (`2P + 1` full-quality renders of every
//! frame, one batched render) and the `image_normal` stage over them (each frame's `JᵀJ`, `Jᵀr`
//! with its gain and offset eliminated), exactly as `calibrate --domain image` takes them for its
//! last steps and its covariance (`KernelProblem`). Ratios are against the CPU twins.

use crate::bench::Report;
use crate::calibrate::image::noise_weights;
use crate::calibrate::image_lm::{ImageObservation, KernelProblem, NormalSystem};
use crate::calibrate::params::{parse_params, CalState};
use crate::calibrate::solve::Counter;
use crate::calibrate::Truth;
use crate::engine::Engine;
use crate::gpu::Gpu;
use crate::render::run::Renderer;
use crate::render::RenderOptions;
use crate::sensor::geometry::sun_from_angles;
use crate::Sensor;
use anyhow::{anyhow, Result};
use nalgebra::DVector;
use std::fmt::Write;
use std::time::{Duration, Instant};

/// The parameters the benchmark's Jacobian has (an image-domain geometry fit).
const PARAMS: &str = "rho_x,rho_y,h,phi,psi,d_x,d_y";

/// Timed repetitions per backend after one warm-up; the best is reported.
const REPEATS: usize = 3;

/// No further repetition once the timed ones have taken this long (a software adapter's
/// renders take seconds a step).
const ENOUGH: Duration = Duration::from_secs(10);

/// One backend's best times: the derivative renders, the stage, and what the stage gave.
struct Timing {
    render: Duration,
    stage: Duration,
    sys: NormalSystem,
}

/// The report of `bench image` on `n` noisy frames of the default SS-411 over its field.
pub fn bench_image(n: usize, report: &mut Report<'_>) -> Result<()> {
    let sensor = Sensor::ss411();
    let start = CalState::new(sensor.clone());
    let specs = parse_params(PARAMS)?;
    let obs = frames(&sensor, n);
    let weights = noise_weights(&start, &obs);
    let counter = Counter::default();
    let x = DVector::from_vec(start.to_scaled(&specs));
    let renders = (2 * specs.len() + 1) * n;
    let _ = writeln!(
        report,
        "image-domain Jacobian step, {n} frames of {} pixels (default SS-411, noise on), {} parameters ({PARAMS}): \
         {renders} full-quality derivative renders + stage image_normal (with the host's row packing and f64 chi2, as the fit calls it), best of up to {REPEATS} after a warm-up (no repeat after {} s)",
        sensor.pixels,
        specs.len(),
        ENOUGH.as_secs()
    );
    let run = |engine: &Engine| -> Result<Timing> {
        let weights32 = weights.iter().map(|&w| w as f32).collect();
        let p = KernelProblem {
            base: &start,
            specs: &specs,
            obs: &obs,
            weights: &weights,
            weights32,
            engine,
            counter: &counter,
        };
        let mut best: Option<Timing> = None;
        let (mut runs, mut spent) = (0, Duration::ZERO);
        while runs <= REPEATS && (runs < 2 || spent < ENOUGH) {
            let t = Instant::now();
            let d = p.central_derivatives(&x)?.ok_or_else(|| anyhow!("the default sensor is not a valid state"))?;
            let render = t.elapsed();
            let t = Instant::now();
            let sys = p.system(&d.pred, &d.d)?;
            let stage = t.elapsed();
            // The first run builds the pipelines and grows the pools: a warm-up, not timed.
            runs += 1;
            if runs == 1 {
                continue;
            }
            spent += render + stage;
            if best.as_ref().is_none_or(|b| render + stage < b.render + b.stage) {
                best = Some(Timing { render, stage, sys });
            }
        }
        best.ok_or_else(|| anyhow!("no timed run"))
    };
    let threads = rayon::current_num_threads();
    let cpu = run(&Engine::Cpu)?;
    lines(report, &format!("cpu twins (rayon, {threads} threads)"), renders, n, &cpu, &cpu);
    match Gpu::new() {
        Ok(gpu) => {
            let name = gpu.describe();
            match run(&Engine::Gpu(gpu)) {
                Ok(g) => {
                    lines(report, "gpu", renders, n, &g, &cpu);
                    let _ = writeln!(report, "  gpu: {name}; vs the twins: {}", parity(&g.sys, &cpu.sys));
                }
                Err(e) => {
                    let _ = writeln!(report, "  gpu ({name}): failed ({e})");
                }
            }
        }
        Err(e) => {
            let _ = writeln!(report, "  gpu: unavailable ({e})");
        }
    }
    Ok(())
}

/// `n` noisy frames on a golden-angle spiral over 90 % of the field (every frame lit).
fn frames(sensor: &Sensor, n: usize) -> Vec<ImageObservation> {
    let half = 0.9 * sensor.fov_half_angle();
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let suns: Vec<[f64; 3]> =
        (0..n).map(|i| sun_from_angles(half * ((i as f64 + 0.5) / n as f64).sqrt(), i as f64 * golden)).collect();
    let f = Renderer::new(sensor, RenderOptions::default(), 7).render_cpu(0, &suns);
    let px = sensor.pixels as usize;
    suns.iter()
        .enumerate()
        .map(|(i, &s)| ImageObservation {
            id: i as u64,
            truth: Truth::Sun(s),
            frame: f.counts[i * px..(i + 1) * px].iter().map(|&c| c as f32).collect(),
        })
        .collect()
}

/// The three lines of one backend: renders, stage, the step.
fn lines(report: &mut Report<'_>, what: &str, renders: usize, n: usize, t: &Timing, base: &Timing) {
    let parts = [
        ("derivative renders", t.render, base.render, renders),
        ("stage image_normal", t.stage, base.stage, n),
        ("the whole step", t.render + t.stage, base.render + base.stage, n),
    ];
    for (part, d, b, frames) in parts {
        let secs = d.as_secs_f64().max(1e-9);
        let _ = writeln!(
            report,
            "  {:<46} {:>10.3} ms {:>12.0} frames/s {:>8.2}x",
            format!("{what}: {part}"),
            secs * 1e3,
            frames as f64 / secs,
            b.as_secs_f64() / secs
        );
    }
}

/// How far one backend's normal equations lie from the other's: the largest difference of
/// `JᵀJ` relative to its largest diagonal entry, and of `Jᵀr` relative to its norm.
fn parity(a: &NormalSystem, b: &NormalSystem) -> String {
    let scale = (0..b.jtj.nrows()).map(|k| b.jtj[(k, k)].abs()).fold(0.0, f64::max).max(f64::MIN_POSITIVE);
    let jtj = (&a.jtj - &b.jtj).amax() / scale;
    let jtr = (&a.jtr - &b.jtr).norm() / b.jtr.norm().max(f64::MIN_POSITIVE);
    format!(
        "max |d JtJ| {jtj:.2e} of its largest diagonal, |d Jtr| {jtr:.2e} of |Jtr|, chi2 {:.6e} / {:.6e}",
        a.chi2, b.chi2
    )
}
