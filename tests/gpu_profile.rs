//! GPU (f32 WGSL, rational erfc) vs CPU twin (f64, accurate erfc) parity of the batched
//! profile-matched fit. Skips without an adapter unless `SUNCAL_REQUIRE_GPU=1`.

use suncal::cpu::profile::profile_main;
use suncal::detect::Layout;
use suncal::engine::Engine;
use suncal::estimate::profile::Profile;
use suncal::estimate::{estimate_frames, prepare, Algorithm, EstimateOptions, FrameContext, Status};
use suncal::fieldpoints::annulus_points;
use suncal::gpu::{gpu_or_skip, Gpu, ProfileKernel};
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::stages::profile::{ProfileFrame, ProfileOut, PROFILE_CONVERGED};
use suncal::Sensor;

/// Largest allowed |position_gpu - position_cpu| of a converged fit [px]: f32 sums of ~50
/// pixels resolve a position to ~1e-5 px, a tenth of the noise-limited precision (~3e-3 px)
/// divided by 30.
const TOL_PX: f64 = 1e-4;

fn gapped() -> Sensor {
    let mut s = Sensor::ss411();
    s.gap_long = 25e-6;
    s.gap_trans = 12e-6;
    s
}

/// Noisy renders over the field; every 13th frame twice as bright, so it clips at 4095.
fn rendered(sensor: &Sensor, n: usize) -> Vec<f32> {
    let suns: Vec<[f64; 3]> = annulus_points(n, 12, 70f64.to_radians()).unwrap().iter().map(|p| p.s0).collect();
    let r = Renderer::new(sensor, RenderOptions::default(), 3);
    let mut bright = sensor.clone();
    bright.detector.signal_e *= 2.0;
    let rb = Renderer::new(&bright, RenderOptions::default(), 3);
    let (a, b) = (r.render_cpu(0, &suns).counts, rb.render_cpu(0, &suns).counts);
    let px = sensor.pixels as usize;
    (0..suns.len())
        .flat_map(|i| {
            let src = if i % 13 == 0 { &b } else { &a };
            src[i * px..(i + 1) * px].iter().map(|&c| c as f32).collect::<Vec<_>>()
        })
        .collect()
}

fn setups(sensor: &Sensor, opts: &EstimateOptions, frames: &[f32]) -> (Profile, Vec<ProfileFrame>, Vec<f32>) {
    let px = sensor.pixels as usize;
    let layout = Layout::new(sensor);
    let profile = Profile::new(sensor, opts);
    let (mut s, mut f) = (Vec::new(), Vec::new());
    for frame in frames.chunks(px) {
        let Ok(prep) = prepare(frame, &layout, opts, &mut Vec::new()) else { continue };
        s.push(profile.setup(&FrameContext { frame, prep: &prep }));
        f.extend_from_slice(frame);
    }
    (profile, s, f)
}

fn compare(gpu: &Gpu, name: &str, sensor: &Sensor, opts: &EstimateOptions, frames: &[f32]) -> usize {
    let (profile, setups, packed) = setups(sensor, opts, frames);
    let kernel = ProfileKernel::new(gpu, "profile.wgsl", suncal::stages::profile::PROFILE_WGSL).unwrap();
    let px = sensor.pixels as usize;
    let g = kernel.run(gpu, &profile.params, px, &setups, &packed, 97).expect("gpu profile");
    let mut c = vec![ProfileOut { info: [0, u32::MAX, 0, 0], ..bytemuck::Zeroable::zeroed() }; setups.len()];
    profile_main(&profile.params, &setups, &packed, &mut c);
    let (mut converged, mut mismatch, mut max_dpos, mut max_dshape) = (0, 0, 0.0f64, 0.0f64);
    for (i, (g, c)) in g.iter().zip(&c).enumerate() {
        if g.status() != c.status() {
            mismatch += 1;
            eprintln!("{name}: fit {i}: gpu {g:?} vs cpu {c:?}");
            continue;
        }
        if c.status() != PROFILE_CONVERGED {
            continue;
        }
        converged += 1;
        for k in 0..2 {
            let d = (g.pos[k] as f64 - c.pos[k] as f64).abs();
            assert!(d <= TOL_PX, "{name}: fit {i} position {k}: gpu {g:?} cpu {c:?}");
            max_dpos = max_dpos.max(d);
        }
        for k in 0..4 {
            max_dshape = max_dshape.max((g.shape[k] as f64 - c.shape[k] as f64).abs());
        }
    }
    eprintln!(
        "{name}: {} fits, {converged} converged on both, max |dpos| {max_dpos:.2e} px, max |dshape| {max_dshape:.2e} px, {mismatch} status mismatches",
        setups.len()
    );
    // Shapes are less well determined than positions (flat directions of the cost): 1e-2 px.
    assert!(max_dshape < 1e-2, "{name}: shape difference {max_dshape}");
    assert!(mismatch * 200 <= setups.len(), "{name}: {mismatch} status mismatches in {}", setups.len());
    converged
}

#[test]
fn gpu_matches_cpu_twin() {
    let Some(gpu) = gpu_or_skip("profile gpu_matches_cpu_twin") else {
        return;
    };
    let s = Sensor::ss411();
    let mut o = EstimateOptions::new(&s, Algorithm::Profile);
    assert!(compare(&gpu, "rendered, softness free", &s, &o, &rendered(&s, 600)) > 560);
    o.profile.free_width = true;
    assert!(compare(&gpu, "rendered, width and softness free", &s, &o, &rendered(&s, 600)) > 560);
    o.profile.free_width = false;
    o.profile.free_softness = false;
    o.profile.weighted = false;
    compare(&gpu, "rendered, held shape, unweighted", &s, &o, &rendered(&s, 300));
    let g = gapped();
    let o = EstimateOptions::new(&g, Algorithm::Profile);
    compare(&gpu, "gaps", &g, &o, &rendered(&g, 600));
}

#[test]
fn gpu_estimates_match_cpu_estimates_and_chunking_is_invisible() {
    let Some(gpu) = gpu_or_skip("profile gpu_estimates_match_cpu_estimates") else {
        return;
    };
    let s = gapped();
    let frames = rendered(&s, 400);
    let o = EstimateOptions::new(&s, Algorithm::Profile);
    let cpu = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
    let (profile, setups, packed) = setups(&s, &o, &frames);
    let kernel = ProfileKernel::new(&gpu, "profile.wgsl", suncal::stages::profile::PROFILE_WGSL).unwrap();
    assert!(kernel.run(&gpu, &profile.params, 256, &[], &[], 10).unwrap().is_empty());
    let whole = kernel.run(&gpu, &profile.params, 256, &setups, &packed, usize::MAX).unwrap();
    assert_eq!(whole, kernel.run(&gpu, &profile.params, 256, &setups, &packed, 7).unwrap());
    let gpu = estimate_frames(&s, &frames, &o, &Engine::Gpu(gpu)).unwrap();
    let (mut same, mut worst) = (0, 0.0f64);
    for (c, g) in cpu.iter().zip(&gpu) {
        if c.status == g.status {
            same += 1;
            if let (Some(a), Some(b)) = (c.m, g.m) {
                worst = (0..4).map(|k| (a[k] - b[k]).abs()).fold(worst, f64::max);
            }
        }
    }
    eprintln!("estimate_frames: {same}/{} statuses agree, max |dm| = {worst:.2e} px", cpu.len());
    assert!(same * 100 >= cpu.len() * 99 && worst <= TOL_PX);
    assert!(cpu.iter().filter(|e| e.status == Status::Ok).count() > 350);
}
