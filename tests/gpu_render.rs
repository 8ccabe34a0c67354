//! GPU renderer (shaders/render.wgsl + shaders/detector.wgsl) against its CPU twins, and the GPU
//! frames' independence of batching. Skips without an adapter unless `SUNCAL_REQUIRE_GPU=1`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use suncal::gpu::render::RenderJob;
use suncal::gpu::{gpu_or_skip, Gpu};
use suncal::render::run::{Frames, Renderer};
use suncal::render::{pack_suns, RenderOptions};
use suncal::sensor::geometry::sun_from_angles;
use suncal::Sensor;

/// Noise-free frames agree to this fraction of full scale.
const TOL_FS: f64 = 1e-4;
/// With noise, at most this fraction of pixels may differ, each by one ADU.
const MAX_OFF_BY_ONE: f64 = 1e-3;

/// A sensor unlike the default: turned, other glass, both chip gaps.
fn perturbed() -> Sensor {
    let mut s = Sensor::ss411();
    s.phi = 0.012;
    s.psi = 0.80;
    s.n_glass = 1.47;
    s.gap_long = 40e-6;
    s.gap_trans = -15e-6;
    s
}

fn full_scale(s: &Sensor) -> f64 {
    ((1u32 << s.detector.adc_bits) - 1) as f64
}

/// `n` sun vectors uniform in solid angle across the 70 deg field, then up to 24 directions
/// where an x and a y peak overlap (3 physical peaks), then a few invalid ones.
fn field(sensor: &Sensor, n: usize, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cos_fov = 70f64.to_radians().cos();
    let mut v: Vec<[f64; 3]> = (0..n)
        .map(|_| {
            let zeta = rng.random_range(cos_fov..1.0f64).acos();
            sun_from_angles(zeta, rng.random_range(0.0..std::f64::consts::TAU))
        })
        .collect();
    let mut three = vec![];
    for zi in 1..70 {
        for ai in 0..720 {
            let s0 = sun_from_angles((zi as f64).to_radians(), (ai as f64 * 0.5).to_radians());
            if sensor.forward(s0).is_ok_and(|p| p.physical_count() == 3) {
                three.push(s0);
            }
        }
    }
    assert!(three.len() >= 24, "only {} three-peak directions", three.len());
    let step = three.len() / 24;
    v.extend(three.iter().step_by(step).take(24));
    v.extend([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]);
    v
}

fn sensors() -> [(&'static str, Sensor); 2] {
    [("default", Sensor::ss411()), ("perturbed", perturbed())]
}

/// Largest |ideal_gpu - ideal_cpu| in units of full scale.
fn max_ideal_diff(a: &Frames, b: &Frames, fs: f64) -> f64 {
    assert_eq!(a.ideal.len(), b.ideal.len());
    a.ideal.iter().zip(&b.ideal).map(|(&x, &y)| (x as f64 - y as f64).abs() / fs).fold(0.0, f64::max)
}

fn render(gpu: &Gpu, r: &Renderer, first_id: u32, suns: &[[f64; 3]]) -> Result<Frames, suncal::gpu::GpuError> {
    gpu.render_kernel()?.run(gpu, &r.setup(), first_id, &pack_suns(suns))
}

fn gpu_frames(gpu: &Gpu, r: &Renderer, first_id: u32, suns: &[[f64; 3]]) -> Frames {
    render(gpu, r, first_id, suns).expect("GPU render")
}

#[test]
fn noise_free_frames_match_the_cpu_twin() {
    let Some(gpu) = gpu_or_skip("noise_free_frames_match_the_cpu_twin") else { return };
    for (name, sensor) in sensors() {
        let suns = field(&sensor, 160, 1);
        let fs = full_scale(&sensor);
        for optics_only in [false, true] {
            let opts = RenderOptions { noise: false, optics_only, sample_scale: 1 };
            let r = Renderer::new(&sensor, opts, 7);
            let cpu = r.render_cpu(1000, &suns);
            let g = gpu_frames(&gpu, &r, 1000, &suns);
            let worst = max_ideal_diff(&g, &cpu, fs);
            let peak = cpu.ideal.iter().fold(0.0f32, |a, &b| a.max(b)) as f64;
            eprintln!(
                "{name} sensor, optics_only {optics_only}: {} frames, max |d ideal| = {worst:.3e} FS \
                 ({:.3e} ADU; brightest pixel {peak:.0} ADU)",
                suns.len(),
                worst * fs
            );
            assert!(peak > 0.3 * fs, "frames are lit");
            assert!(worst <= TOL_FS, "{name}: {worst:e} of full scale");
        }
    }
}

/// Diffracted noise-free frames agree to this fraction of full scale (0.04 ADU). The twin
/// integrates the Fresnel patterns in f64, the shader in f32: the Fresnel integrals' f32 rational
/// forms are good to a few 1e-7 and a strip integral sums at most a few hundred such terms, all of
/// one sign but for the crossings, so ~1e-6 of a lit pixel is expected; lavapipe measured 2.4e-7
/// FS. The margin of 40 leaves room for hardware GPUs' approximate sin, cos and division.
const TOL_FS_FRESNEL: f64 = 1e-5;

#[test]
fn diffracted_frames_match_the_cpu_twin() {
    let Some(gpu) = gpu_or_skip("diffracted_frames_match_the_cpu_twin") else { return };
    // The default sensor with ghost and stray light, the perturbed one with direct light only.
    for ((name, mut sensor), optics_only) in sensors().into_iter().zip([false, true]) {
        sensor.slits.diffraction = "fresnel".into();
        // 8 random directions, every other three-peak one (strip crossings: 12), 4 invalid ones.
        let all = field(&sensor, 8, 5);
        let suns: Vec<[f64; 3]> =
            all[..8].iter().chain(all[8..32].iter().step_by(2)).chain(&all[32..]).copied().collect();
        let fs = full_scale(&sensor);
        let opts = RenderOptions { noise: false, optics_only, sample_scale: 1 };
        let r = Renderer::new(&sensor, opts, 7);
        let cpu = r.render_cpu(1000, &suns);
        let g = gpu_frames(&gpu, &r, 1000, &suns);
        let worst = max_ideal_diff(&g, &cpu, fs);
        let geometric = {
            let mut s = sensor.clone();
            s.slits.diffraction = "none".into();
            Renderer::new(&s, opts, 7).render_cpu(1000, &suns)
        };
        let effect = max_ideal_diff(&cpu, &geometric, fs);
        eprintln!(
            "{name} sensor, fresnel, optics_only {optics_only}: {} frames, max |d ideal| = {worst:.3e} FS \
             ({:.3e} ADU); diffraction itself changes pixels by up to {effect:.3e} FS",
            suns.len(),
            worst * fs
        );
        assert!(effect > 100.0 * TOL_FS_FRESNEL, "diffraction changes the frames ({effect:e} FS)");
        assert!(worst <= TOL_FS_FRESNEL, "{name}: {worst:e} of full scale");
    }
}

#[test]
fn noisy_counts_match_the_cpu_twin_but_for_rare_rounding() {
    let Some(gpu) = gpu_or_skip("noisy_counts_match_the_cpu_twin_but_for_rare_rounding") else { return };
    let (mut off, mut total) = (0usize, 0usize);
    // Optics only: no dark charge or stray light, so the dim flanks draw from the exact
    // small-mean Poisson branch.
    let optics_only = RenderOptions { optics_only: true, ..RenderOptions::default() };
    let cases = [
        ("default", Sensor::ss411(), RenderOptions::default()),
        ("perturbed", perturbed(), RenderOptions::default()),
        ("perturbed, optics only", perturbed(), optics_only),
    ];
    for (name, sensor, opts) in cases {
        let suns = field(&sensor, 160, 2);
        let r = Renderer::new(&sensor, opts, 99);
        let first = 123_456;
        let (cpu, g) = (r.render_cpu(first, &suns), gpu_frames(&gpu, &r, first, &suns));
        assert_eq!(g.counts.len(), cpu.counts.len());
        let mut n_off = 0;
        for (i, (&a, &b)) in g.counts.iter().zip(&cpu.counts).enumerate() {
            let d = a.abs_diff(b);
            assert!(d <= 1, "{name}: frame {} pixel {}: gpu {a} cpu {b}", i / 256, i % 256);
            n_off += d as usize;
        }
        let fs = full_scale(&sensor);
        eprintln!(
            "{name}, noisy: {n_off} of {} pixels off by one ADU ({:.4}%); max |d ideal| = {:.3e} FS",
            g.counts.len(),
            100.0 * n_off as f64 / g.counts.len() as f64,
            max_ideal_diff(&g, &cpu, fs)
        );
        // The noise is real: counts scatter about the ideal frame.
        let lit = g.ideal.iter().filter(|&&x| x > 50.0).count();
        let scatter = g.counts.iter().zip(&g.ideal).filter(|(&c, &x)| (c as f32 - x).abs() > 1.0).count();
        assert!(scatter > lit / 4, "{name}: only {scatter} noisy pixels of {lit}");
        off += n_off;
        total += g.counts.len();
    }
    let frac = off as f64 / total as f64;
    eprintln!("all: {off} of {total} pixels off by one ({:.4}%)", 100.0 * frac);
    assert!(frac <= MAX_OFF_BY_ONE, "{frac}");
}

#[test]
fn gpu_frames_do_not_depend_on_batching() {
    let Some(gpu) = gpu_or_skip("gpu_frames_do_not_depend_on_batching") else { return };
    let sensor = perturbed();
    let suns = field(&sensor, 72, 3);
    let r = Renderer::new(&sensor, RenderOptions::default(), 5);
    let first = 40;
    let whole = gpu_frames(&gpu, &r, first, &suns);
    let px = sensor.pixels as usize;

    // Another split into calls: frames first.. and first+k.. rendered separately.
    for k in [1, 33, 64] {
        let a = gpu_frames(&gpu, &r, first, &suns[..k]);
        let b = gpu_frames(&gpu, &r, first + k as u32, &suns[k..]);
        assert_eq!(a.counts[..], whole.counts[..k * px], "split at {k}");
        assert_eq!(b.counts[..], whole.counts[k * px..], "split at {k}");
        assert_eq!(a.ideal[..], whole.ideal[..k * px]);
        assert_eq!(b.ideal[..], whole.ideal[k * px..]);
    }

    // Smaller dispatches inside one call.
    let kernel = gpu.render_kernel().unwrap();
    let packed = pack_suns(&suns);
    for chunk in [1, 7, 50] {
        let c = kernel.run_chunked(&gpu, &r.setup(), first, &packed, chunk).unwrap();
        assert_eq!(c, whole, "chunks of {chunk}");
    }

    // A 2-D workgroup grid (width 7: 15 rows, the last one partly past the batch).
    let mut job = RenderJob::new(&gpu, &kernel, &r.setup(), suns.len()).unwrap();
    job.limit_grid_width(7);
    job.set_renderer(&gpu, &r.setup()).unwrap();
    job.upload(&gpu, first, &packed).unwrap();
    job.dispatch(&gpu, true).unwrap();
    let mut out = Frames { counts: vec![], ideal: vec![] };
    job.read_into(&gpu, &mut out).unwrap();
    assert_eq!(out, whole, "2-D grid");

    // The same frames through the engine dispatch the dataset writer uses.
    let engine = suncal::engine::Engine::Gpu(gpu);
    assert_eq!(r.render(&engine, first, &suns).unwrap(), whole);
}

#[test]
fn finer_disc_sampling_matches_too() {
    let Some(gpu) = gpu_or_skip("finer_disc_sampling_matches_too") else { return };
    let sensor = perturbed();
    let suns = field(&sensor, 8, 4);
    // 8 random directions and 4 three-peak ones.
    let suns = &suns[..12];
    // x3: 576 samples in workgroup memory; x4: 1024, beyond it, read from storage.
    for scale in [3, 4] {
        let r = Renderer::new(&sensor, RenderOptions { noise: false, optics_only: false, sample_scale: scale }, 1);
        assert_eq!(r.disc.len() > suncal::stages::render::MAX_DISC_SAMPLES as usize, scale == 4);
        let worst = max_ideal_diff(&gpu_frames(&gpu, &r, 0, suns), &r.render_cpu(0, suns), full_scale(&sensor));
        eprintln!("sample_scale {scale} ({} disc samples): max |d ideal| = {worst:.3e} FS", r.disc.len());
        assert!(worst <= TOL_FS, "{worst:e}");
    }
}

#[test]
fn software_adapters_refuse_what_their_loop_limit_would_cut_short() {
    let Some(gpu) = gpu_or_skip("software_adapters_refuse_what_their_loop_limit_would_cut_short") else { return };
    if !gpu.is_software() {
        eprintln!("hardware adapter: no loop limit to test");
        return;
    }
    // 64 x 64 = 4096 disc samples: ~78k loop iterations an invocation, beyond llvmpipe's 65535.
    let r = Renderer::new(&Sensor::ss411(), RenderOptions { sample_scale: 8, ..RenderOptions::default() }, 1);
    let err = render(&gpu, &r, 0, &[[0.0, 0.0, 1.0]]).unwrap_err().to_string();
    assert!(err.contains("loop iterations"), "{err}");
}

#[test]
fn empty_batches_render_nothing() {
    let Some(gpu) = gpu_or_skip("empty_batches_render_nothing") else { return };
    let r = Renderer::new(&Sensor::ss411(), RenderOptions::default(), 0);
    let f = gpu_frames(&gpu, &r, 0, &[]);
    assert!(f.counts.is_empty() && f.ideal.is_empty());
}

#[test]
fn one_dispatch_of_many_sensors_equals_their_single_renders() {
    let Some(gpu) = gpu_or_skip("one_dispatch_of_many_sensors_equals_their_single_renders") else { return };
    use suncal::stages::render::BatchPart;
    // Three sensors that differ in optics, disc table (sun size), gain pattern and noise.
    let mut wide = perturbed();
    wide.source.angular_diameter_deg = 0.9;
    wide.detector.serial_seed = 7;
    let mut dim = Sensor::ss411();
    dim.detector.signal_e = 9000.0;
    dim.h = 3.6e-3;
    let sensors = [Sensor::ss411(), wide, dim];
    let renderers: Vec<Renderer> = sensors.iter().map(|s| Renderer::new(s, RenderOptions::default(), 21)).collect();
    let setups: Vec<_> = renderers.iter().map(|r| r.setup()).collect();
    let parts = [
        BatchPart { setup: 1, first_id: 1000, frames: 9 },
        BatchPart { setup: 0, first_id: 5, frames: 14 },
        BatchPart { setup: 2, first_id: 77_000, frames: 6 },
        BatchPart { setup: 1, first_id: 40, frames: 3 },
    ];
    // 4 random directions, 24 three-peak ones and 4 invalid ones: 32 frames.
    let suns = field(&sensors[0], 4, 9);
    assert_eq!(suns.len(), 32);
    let engine = suncal::engine::Engine::Gpu(gpu);
    let batched = engine.render_batch(&setups, &parts, &suns).unwrap();
    let cpu = suncal::engine::Engine::Cpu.render_batch(&setups, &parts, &suns).unwrap();
    let px = 256;
    let mut at = 0;
    for p in parts {
        let single = engine.render(&setups[p.setup], p.first_id, &suns[at..at + p.frames]).unwrap();
        let (a, b) = (at * px, (at + p.frames) * px);
        assert_eq!(batched.counts[a..b], single.counts[..], "part {p:?}: batched counts differ from its own render");
        assert_eq!(batched.ideal[a..b], single.ideal[..], "part {p:?}");
        at += p.frames;
    }
    // And the CPU twin of the batch agrees as the single renders do.
    let fs = full_scale(&sensors[0]);
    assert!(max_ideal_diff(&batched, &cpu, fs) < TOL_FS);
    let off = batched.counts.iter().zip(&cpu.counts).filter(|(a, b)| a != b).count();
    assert!(batched.counts.iter().zip(&cpu.counts).all(|(a, b)| a.abs_diff(*b) <= 1));
    assert!((off as f64) <= MAX_OFF_BY_ONE * batched.counts.len() as f64 + 1.0, "{off} pixels off by one");
    // Sensors of different pixel counts cannot share a dispatch.
    let mut small = Sensor::ss411();
    small.pixels = 128;
    let odd = [setups[0].clone(), Renderer::new(&small, RenderOptions::default(), 1).setup()];
    let two = [BatchPart { setup: 0, first_id: 0, frames: 1 }, BatchPart { setup: 1, first_id: 0, frames: 1 }];
    assert!(engine.render_batch(&odd, &two, &suns[..2]).is_err());
}

#[test]
fn dark_patterns_of_a_batch_reach_the_gpu_per_block() {
    let Some(gpu) = gpu_or_skip("dark_patterns_of_a_batch_reach_the_gpu_per_block") else { return };
    use suncal::stages::render::BatchPart;
    // Two sensors of different serial seeds and DSNU in one dispatch, no light: each block must
    // read its own dark pattern (gain_offset + pixels) from the shared gain table.
    let mut a = Sensor::ss411();
    a.detector.dsnu = 0.3;
    let mut b = Sensor::ss411();
    b.detector.serial_seed = 12;
    b.detector.dsnu = 0.05;
    let setups: Vec<_> = [a, b].iter().map(|s| Renderer::new(s, RenderOptions::default(), 4).setup()).collect();
    let parts = [BatchPart { setup: 1, first_id: 0, frames: 2 }, BatchPart { setup: 0, first_id: 9, frames: 3 }];
    let suns = vec![[0.0, 0.0, -1.0]; 5];
    let engine = suncal::engine::Engine::Gpu(gpu);
    let g = engine.render_batch(&setups, &parts, &suns).unwrap();
    let c = suncal::engine::Engine::Cpu.render_batch(&setups, &parts, &suns).unwrap();
    let px = 256;
    for (f, setup) in [1usize, 1, 0, 0, 0].iter().enumerate() {
        let d = &setups[*setup].detector;
        for m in 0..px {
            let want = d.dark_e * setups[*setup].gain[px + m] * d.inv_e_per_adu + d.bias_adu;
            let got = g.ideal[f * px + m];
            assert!((got - want).abs() < 1e-4 * want, "frame {f} pixel {m}: {got} ADU, want {want}");
        }
    }
    assert!(max_ideal_diff(&g, &c, full_scale(&Sensor::ss411())) < TOL_FS);
    assert!(g.counts.iter().zip(&c.counts).all(|(x, y)| x.abs_diff(*y) <= 1));
}
