//! GPU (f32 WGSL) vs CPU twin (f64) parity of the batched NLSQ fit.
//! Skips without an adapter unless `SUNCAL_REQUIRE_GPU=1`.

use rand::SeedableRng;
use suncal::cpu::nlsq::nlsq_main;
use suncal::detect::Layout;
use suncal::engine::Engine;
use suncal::estimate::nlsq::Nlsq;
use suncal::estimate::synth::{self, SynthSpec};
use suncal::estimate::width_model::{Quartic, WidthModel};
use suncal::estimate::{estimate_frames, prepare, Algorithm, EstimateOptions, FrameContext, NoiseModel, Status};
use suncal::fieldpoints::annulus_points;
use suncal::gpu::nlsq::NlsqKernel;
use suncal::gpu::{gpu_or_skip, Gpu};
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::stages::nlsq::{NlsqFrame, NlsqOut, NLSQ_CONVERGED};
use suncal::Sensor;

/// Largest allowed |position_gpu - position_cpu| of a converged fit [px].
const TOL_PX: f64 = 1e-4;

/// A sensor with both gaps, so pairs straddle a chip boundary with a non-zero offset.
fn gapped() -> Sensor {
    let mut s = Sensor::ss411();
    s.gap_long = 25e-6;
    s.gap_trans = 12e-6;
    s
}

fn quartic_widths() -> WidthModel {
    WidthModel {
        x: Quartic { a: 1.3e-8, b: 7.24e-5, c: 0.974, x0: 120.42 },
        y: Quartic { a: 1.0e-8, b: 5e-5, c: 1.05, x0: 110.0 },
    }
}

/// Model-matched noisy frames (quartic widths, a few clipped to show saturation handling).
fn synthetic(sensor: &Sensor, width: WidthModel, n: usize, seed: u64) -> Vec<f32> {
    let layout = Layout::new(sensor);
    let spec = SynthSpec { width, ..SynthSpec::default() };
    let noise = NoiseModel::from_sensor(sensor);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut frames = Vec::new();
    for (i, p) in annulus_points(n, 12, 70f64.to_radians()).unwrap().iter().enumerate() {
        let Ok(t) = synth::truth(sensor, &spec, p.s0) else { continue };
        let mut amp = t.amp;
        if i % 17 == 0 {
            amp = amp.map(|a| a * 1.8); // these frames clip at 4095
        }
        frames.extend(synth::draw(&synth::expected_frame(&layout, &width, t.u, amp, 70.0), &noise, &mut rng));
    }
    frames.iter_mut().for_each(|v| *v = v.min(4095.0));
    frames
}

fn rendered(sensor: &Sensor, n: usize) -> Vec<f32> {
    let suns: Vec<[f64; 3]> = annulus_points(n, 12, 70f64.to_radians()).unwrap().iter().map(|p| p.s0).collect();
    let r = Renderer::new(sensor, RenderOptions { noise: true, optics_only: false, sample_scale: 1 }, 3);
    r.render_cpu(0, &suns).counts.iter().map(|&c| c as f32).collect()
}

/// Setups of every frame that passes detection and matching, and those frames' pixels.
fn setups(sensor: &Sensor, opts: &EstimateOptions, frames: &[f32]) -> (Nlsq, Vec<NlsqFrame>, Vec<f32>) {
    let px = sensor.pixels as usize;
    let layout = Layout::new(sensor);
    let nlsq = Nlsq::new(layout, opts);
    let (mut s, mut f) = (Vec::new(), Vec::new());
    for frame in frames.chunks(px) {
        let Ok(prep) = prepare(frame, &layout, opts, &mut Vec::new()) else { continue };
        s.push(nlsq.setup(&FrameContext { frame, prep: &prep }));
        f.extend_from_slice(frame);
    }
    (nlsq, s, f)
}

#[derive(Debug, Default)]
struct Tally {
    fits: usize,
    converged: usize,
    status_mismatch: usize,
    max_dpos: f64,
    max_diter: i64,
}

fn compare(gpu: &Gpu, name: &str, sensor: &Sensor, opts: &EstimateOptions, frames: &[f32]) -> Tally {
    let (nlsq, setups, packed) = setups(sensor, opts, frames);
    let kernel = NlsqKernel::new(gpu).expect("nlsq pipeline");
    let g = kernel.run(gpu, &nlsq.params, &setups, &packed, 97).expect("gpu nlsq");
    let mut c = vec![NlsqOut { info: [0, u32::MAX, 0, 0], ..bytemuck::Zeroable::zeroed() }; setups.len()];
    nlsq_main(&nlsq.params, &setups, &packed, &mut c);
    let mut t = Tally { fits: setups.len(), ..Default::default() };
    for (i, (g, c)) in g.iter().zip(&c).enumerate() {
        if g.status() != c.status() {
            t.status_mismatch += 1;
            eprintln!("{name}: fit {i}: gpu {g:?} vs cpu {c:?}");
            continue;
        }
        if c.status() != NLSQ_CONVERGED {
            continue;
        }
        t.converged += 1;
        for k in 0..2 {
            let d = (g.pos[k] as f64 - c.pos[k] as f64).abs();
            assert!(d <= TOL_PX, "{name}: fit {i} position {k}: gpu {} cpu {} ({g:?} vs {c:?})", g.pos[k], c.pos[k]);
            t.max_dpos = t.max_dpos.max(d);
        }
        t.max_diter = t.max_diter.max((g.iterations() as i64 - c.iterations() as i64).abs());
    }
    eprintln!(
        "{name}: {} fits, {} converged on both, max |dpos| = {:.2e} px, max |d iterations| = {}, {} status mismatches",
        t.fits, t.converged, t.max_dpos, t.max_diter, t.status_mismatch
    );
    assert!(t.status_mismatch * 200 <= t.fits, "{name}: {} status mismatches in {}", t.status_mismatch, t.fits);
    t
}

#[test]
fn gpu_matches_cpu_twin() {
    let Some(gpu) = gpu_or_skip("gpu_matches_cpu_twin") else {
        return;
    };
    let s = Sensor::ss411();
    let mut o = EstimateOptions::new(&s, Algorithm::Nlsq);
    let t = compare(&gpu, "rendered, constant sigma", &s, &o, &rendered(&s, 800));
    assert!(t.converged > 790);
    o.nlsq.weighted = false;
    compare(&gpu, "rendered, unweighted", &s, &o, &rendered(&s, 400));
    let g = gapped();
    let mut o = EstimateOptions::new(&g, Algorithm::Nlsq);
    o.width = quartic_widths();
    o.noise.quantised = false;
    let t = compare(&gpu, "gaps, quartic widths, clipped", &g, &o, &synthetic(&g, quartic_widths(), 800, 5));
    assert!(t.converged > 700);
}

#[test]
fn gpu_estimates_match_cpu_estimates() {
    let Some(gpu) = gpu_or_skip("gpu_estimates_match_cpu_estimates") else {
        return;
    };
    let s = gapped();
    let frames = rendered(&s, 600);
    let mut o = EstimateOptions::new(&s, Algorithm::Nlsq);
    // Against the f64 twin, the reference (the lanes path is held to it in tests/nlsq_lanes.rs).
    o.nlsq.cpu = suncal::estimate::nlsq::CpuFit::Scalar;
    let cpu = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
    let engine = Engine::Gpu(gpu);
    let gpu = estimate_frames(&s, &frames, &o, &engine).unwrap();
    // The batched GPU path from detections made once (as a calibration's re-fit takes them):
    // the same results as detecting in it.
    let dets = suncal::estimate::Detections::of(&frames, s.pixels as usize, &o.detect);
    let reused = suncal::estimate::estimate_frames_detected(&s, &frames, Some(&dets), &o, &engine).unwrap();
    assert_eq!(reused, gpu, "the batched path from detections made once");
    let mut worst: f64 = 0.0;
    let mut same = 0;
    for (c, g) in cpu.iter().zip(&gpu) {
        if c.status != g.status {
            continue;
        }
        same += 1;
        if let (Some(a), Some(b)) = (c.m, g.m) {
            worst = (0..4).map(|k| (a[k] - b[k]).abs()).fold(worst, f64::max);
        }
    }
    eprintln!("estimate_frames: {same}/{} statuses agree, max |dm| = {worst:.2e} px", cpu.len());
    assert!(same * 100 >= cpu.len() * 99 && worst <= TOL_PX);
    assert!(cpu.iter().filter(|e| e.status == Status::Ok).count() > 550);
}

#[test]
fn empty_batch_and_chunking() {
    let Some(gpu) = gpu_or_skip("empty_batch_and_chunking") else {
        return;
    };
    let s = Sensor::ss411();
    let o = EstimateOptions::new(&s, Algorithm::Nlsq);
    let (nlsq, setups, packed) = setups(&s, &o, &rendered(&s, 120));
    let kernel = NlsqKernel::new(&gpu).unwrap();
    assert!(kernel.run(&gpu, &nlsq.params, &[], &[], 10).unwrap().is_empty());
    let whole = kernel.run(&gpu, &nlsq.params, &setups, &packed, usize::MAX).unwrap();
    let chunked = kernel.run(&gpu, &nlsq.params, &setups, &packed, 7).unwrap();
    assert_eq!(whole, chunked);
}
