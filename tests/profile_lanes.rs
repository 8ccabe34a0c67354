//! The lanes path of the profile stage (f32, 8 frames in lockstep, `cpu::profile_lanes`)
//! against the scalar f64 twin (`cpu::profile`), the reference: same statuses and pixel counts,
//! positions within [`TOL_PX`], iteration counts equal but on [`TOL_ITER_PERCENT`] of the fits, on rendered frames with
//! windows across the chip gap and at the array ends, saturated frames and three-peak (tied)
//! frames; and `estimate_frames` through both paths.
//!
//! Tolerances, from f32: a position near 100 px is resolved to ~1e-5 px, the line-spread
//! function's eight edge terms (up to ~6 px² each) cancel to a value ~1, so the model carries an
//! f32 rounding of a few 1e-6 of the flat top, and the solver stops within 1e-5 px of the
//! minimum; two correct fits of one frame differ by a few 1e-6 px. 1e-4 px (3 % of the shot-noise
//! scatter of ~3e-3 px, the GPU kernel's limit too) fails on any real difference in the
//! algorithm. Iterations: a trial whose step is above `TRUST_STEP` is accepted on its cost
//! change; in the last trials of some fits that change is ~1e-4 of the cost (-0.035 on 133 on
//! one frame here), the size of the f32 rounding of the model (~0.025 ADU a pixel from the
//! cancelling edge terms) summed over the window, so the lanes reject a trial the twin accepts
//! and take a few more damped trials to the same minimum: ~2 % of the fits here (positions still
//! within a few 1e-6 px).

use suncal::cpu::nlsq_lanes::LANES;
use suncal::cpu::profile::profile_main;
use suncal::cpu::profile_lanes::profile_lanes_main;
use suncal::detect::Layout;
use suncal::engine::Engine;
use suncal::estimate::nlsq::CpuFit;
use suncal::estimate::profile::Profile;
use suncal::estimate::{estimate_frames, prepare, Algorithm, EstimateOptions, FrameContext, Status};
use suncal::fieldpoints::annulus_points;
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::stages::profile::{ProfileFrame, ProfileOut, PROFILE_CONVERGED};
use suncal::Sensor;

/// Largest allowed |position_lanes - position_scalar| of a converged fit [px].
const TOL_PX: f64 = 1e-4;

/// Most fits, in percent, whose iteration counts may differ.
const TOL_ITER_PERCENT: usize = 3;

/// Both gaps, so windows straddle the chip boundary with non-zero offsets.
fn gapped() -> Sensor {
    let mut s = Sensor::ss411();
    s.gap_long = 25e-6;
    s.gap_trans = 12e-6;
    s
}

/// Noisy renders over the field out to 70 deg (peaks at the array ends); every 13th frame twice
/// as bright, so it clips at the saturation level (as tests/gpu_profile.rs).
fn rendered(sensor: &Sensor, n: usize, seed: u64) -> Vec<f32> {
    let suns: Vec<[f64; 3]> = annulus_points(n, 12, 70f64.to_radians()).unwrap().iter().map(|p| p.s0).collect();
    let r = Renderer::new(sensor, RenderOptions::default(), seed);
    let mut bright = sensor.clone();
    bright.detector.signal_e *= 2.0;
    let rb = Renderer::new(&bright, RenderOptions::default(), seed);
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

/// What the frames hold and how the two paths compare.
#[derive(Debug, Default)]
struct Tally {
    fits: usize,
    converged: usize,
    tied: usize,
    straddling: usize,
    saturated: usize,
    max_dpos: f64,
    max_dshape: f64,
    diter: usize,
}

fn fit_both(profile: &Profile, setups: &[ProfileFrame], packed: &[f32]) -> (Vec<ProfileOut>, Vec<ProfileOut>) {
    let blank = ProfileOut { info: [0, u32::MAX, 0, 0], ..bytemuck::Zeroable::zeroed() };
    let (mut scalar, mut lanes) = (vec![blank; setups.len()], vec![blank; setups.len()]);
    profile_main(&profile.params, setups, packed, &mut scalar);
    profile_lanes_main(&profile.params, setups, packed, &mut lanes);
    (scalar, lanes)
}

fn compare(name: &str, sensor: &Sensor, opts: &EstimateOptions, frames: &[f32]) -> Tally {
    let (profile, setups, packed) = setups(sensor, opts, frames);
    let (scalar, lanes) = fit_both(&profile, &setups, &packed);
    let px = sensor.pixels;
    let chip = Layout::new(sensor).chip as u32;
    let sat = opts.saturation_adu as f32;
    let mut t = Tally { fits: setups.len(), ..Default::default() };
    for (i, ((s, l), f)) in scalar.iter().zip(&lanes).zip(&setups).enumerate() {
        assert_eq!(s.status(), l.status(), "{name}: fit {i}: scalar {s:?} vs lanes {l:?}");
        assert_eq!(s.info[2], l.info[2], "{name}: fit {i}: pixels used");
        let row = &packed[i * px as usize..(i + 1) * px as usize];
        t.tied += (f.tie != [0, 1, 2, 3]) as usize;
        t.straddling += (0..4).any(|r| f.lo[r] < chip && f.hi[r] > chip) as usize;
        t.saturated += (0..4).any(|r| row[f.lo[r] as usize..f.hi[r] as usize].iter().any(|&v| v >= sat)) as usize;
        let diter = (s.iterations() as i64 - l.iterations() as i64).abs();

        t.diter += (diter != 0) as usize;
        if s.status() != PROFILE_CONVERGED {
            continue;
        }
        t.converged += 1;
        for k in 0..2 {
            let d = (s.pos[k] as f64 - l.pos[k] as f64).abs();
            assert!(d <= TOL_PX, "{name}: fit {i} position {k}: scalar {s:?} vs lanes {l:?}");
            t.max_dpos = t.max_dpos.max(d);
        }
        for k in 0..4 {
            t.max_dshape = t.max_dshape.max((s.shape[k] as f64 - l.shape[k] as f64).abs());
        }
        assert!((s.pos[2] - l.pos[2]).abs() <= 1e-3 * s.pos[2].max(1.0), "{name}: fit {i} residual rms");
    }
    eprintln!(
        "{name}: {} fits ({} tied, {} across the chip gap, {} saturated), {} converged, \
         max |dpos| = {:.2e} px, max |dshape| = {:.2e} px, {} with another iteration count",
        t.fits, t.tied, t.straddling, t.saturated, t.converged, t.max_dpos, t.max_dshape, t.diter
    );
    assert!(t.diter * 100 <= t.fits * TOL_ITER_PERCENT, "{name}: {} of {} iteration counts differ", t.diter, t.fits);
    // The shape is a nuisance on a flat valley (SHAPE_TOL = 1e-2 px): as the GPU kernel's test.
    assert!(t.max_dshape < 1e-2, "{name}: shape difference {}", t.max_dshape);
    t
}

#[test]
fn lanes_match_the_scalar_twin_on_rendered_frames() {
    let s = gapped();
    let o = EstimateOptions::new(&s, Algorithm::Profile);
    let t = compare("rendered, gaps, softness free", &s, &o, &rendered(&s, 1200, 3));
    assert!(t.converged > 1100 && t.tied > 20 && t.straddling > 20 && t.saturated > 30, "{t:?}");
    let mut o = o;
    o.profile.free_width = true;
    compare("rendered, gaps, width and softness free", &s, &o, &rendered(&s, 400, 4));
    o.profile.free_width = false;
    o.profile.free_softness = false;
    o.profile.weighted = false;
    compare("rendered, gaps, held shape, unweighted", &s, &o, &rendered(&s, 400, 5));
}

/// The field's windows stay 36 px off the array ends: widened here to reach pixel 0 and past
/// the last pixel (clipped by both paths), both paths fit the same windows.
#[test]
fn lanes_match_on_windows_at_the_array_ends() {
    let s = gapped();
    let o = EstimateOptions::new(&s, Algorithm::Profile);
    let frames = rendered(&s, 160, 9);
    let (profile, mut setups, packed) = setups(&s, &o, &frames);
    for f in setups.iter_mut() {
        let used: Vec<usize> = (0..4).filter(|&r| f.hi[r] > f.lo[r]).collect();
        f.lo[used[0]] = 0;
        f.hi[*used.last().unwrap()] = s.pixels + 40;
    }
    let (scalar, lanes) = fit_both(&profile, &setups, &packed);
    let mut converged = 0;
    for (i, (a, b)) in scalar.iter().zip(&lanes).enumerate() {
        assert_eq!(a.status(), b.status(), "fit {i}: scalar {a:?} vs lanes {b:?}");
        assert_eq!(a.info[2], b.info[2], "fit {i}: pixels used");
        if a.status() == PROFILE_CONVERGED {
            converged += 1;
            for k in 0..2 {
                assert!((a.pos[k] as f64 - b.pos[k] as f64).abs() <= TOL_PX, "fit {i}: {a:?} vs {b:?}");
            }
        }
    }
    eprintln!("windows to the array ends: {} fits, {converged} converged, statuses equal", scalar.len());
    assert!(converged * 10 >= scalar.len() * 9);
}

#[test]
fn lanes_handle_partial_blocks_and_failures() {
    // Fewer setups than a block, a block and one more, and a frame with no usable pixel.
    let s = Sensor::ss411();
    let o = EstimateOptions::new(&s, Algorithm::Profile);
    let (profile, mut setups, packed) = setups(&s, &o, &rendered(&s, 40, 7));
    setups[2].hi = [0; 4];
    setups[2].lo = [0; 4];
    for n in [1, 3, LANES, LANES + 1] {
        let (a, b) = fit_both(&profile, &setups[..n], &packed);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.status(), y.status(), "{n}: {x:?} vs {y:?}");
            assert_eq!(x.info[2], y.info[2], "{n}: {x:?} vs {y:?}");
            assert!((x.pos[0] - y.pos[0]).abs() as f64 <= TOL_PX, "{n}: {x:?} vs {y:?}");
        }
    }
}

#[test]
fn estimate_frames_lanes_match_scalar() {
    let s = gapped();
    let frames = rendered(&s, 400, 11);
    let mut o = EstimateOptions::new(&s, Algorithm::Profile);
    assert_eq!(o.profile.cpu, CpuFit::Lanes, "lanes are the default CPU path");
    let lanes = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
    o.profile.cpu = CpuFit::Scalar;
    let scalar = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
    let mut worst: f64 = 0.0;
    for (i, (a, b)) in lanes.iter().zip(&scalar).enumerate() {
        assert_eq!(a.status, b.status, "frame {i}: {a:?} vs {b:?}");
        assert_eq!(a.peaks, b.peaks);
        if let (Some(x), Some(y)) = (a.m, b.m) {
            worst = (0..4).map(|k| (x[k] - y[k]).abs()).fold(worst, f64::max);
        }
    }
    eprintln!("estimate_frames: {} frames, statuses equal, max |dm| = {worst:.2e} px", lanes.len());
    assert!(worst <= TOL_PX);
    assert!(lanes.iter().filter(|e| e.status == Status::Ok).count() > 350);
}

/// The AVX2 + FMA clone of the lanes and the baseline (SSE2) build of the same code give the
/// same bits: no operation contracts to a fused multiply-add and `exp` is one polynomial.
#[test]
fn instruction_sets_agree_bit_for_bit() {
    let s = gapped();
    let frames = rendered(&s, 300, 13);
    for weighted in [true, false] {
        let mut o = EstimateOptions::new(&s, Algorithm::Profile);
        o.profile.weighted = weighted;
        o.profile.cpu = CpuFit::LanesBaseline;
        let base = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
        o.profile.cpu = CpuFit::Lanes;
        let best = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
        assert_eq!(format!("{base:?}"), format!("{best:?}"), "weighted {weighted}");
        assert!(base.iter().filter(|e| e.status == Status::Ok).count() > 300 * 8 / 10);
    }
    if !suncal::cpu::simd::avx2_available() {
        eprintln!("this CPU has no AVX2+FMA: both runs took the baseline");
    }
}
