//! The lanes path of the NLSQ stage (f32, 8 frames in lockstep, `cpu::nlsq_lanes`) against the
//! scalar f64 twin (`cpu::nlsq`), the reference: same statuses, positions within [`TOL_PX`].
//!
//! Tolerance: the fits' own scatter on these frames is ~3e-3 px (shot noise, docs/estimate.md);
//! f32 resolves a position near 100 px to ~1e-5 px and the solver stops within 1e-5 px of the
//! minimum, so two correct fits of the same frame differ by a few 1e-6 px. 1e-4 px (3 % of the
//! noise, the GPU kernel's limit too) fails on any real difference in the algorithm while
//! leaving the f32 rounding room.

use suncal::cpu::nlsq::nlsq_main;
use suncal::cpu::nlsq_lanes::{nlsq_lanes_main, LANES};
use suncal::detect::Layout;
use suncal::engine::Engine;
use suncal::estimate::nlsq::{CpuFit, Nlsq};
use suncal::estimate::width_model::{Quartic, WidthModel};
use suncal::estimate::{estimate_frames, prepare, Algorithm, EstimateOptions, FrameContext, Status};
use suncal::fieldpoints::annulus_points;
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::stages::nlsq::{NlsqFrame, NlsqOut, NLSQ_CONVERGED};
use suncal::Sensor;

/// Largest allowed |position_lanes - position_scalar| of a converged fit [px].
const TOL_PX: f64 = 1e-4;

/// Both gaps, so pairs straddle the chip boundary with non-zero offsets.
fn gapped() -> Sensor {
    let mut s = Sensor::ss411();
    s.gap_long = 25e-6;
    s.gap_trans = 12e-6;
    s
}

fn rendered(sensor: &Sensor, n: usize, seed: u64) -> Vec<f32> {
    let suns: Vec<[f64; 3]> = annulus_points(n, 12, 70f64.to_radians()).unwrap().iter().map(|p| p.s0).collect();
    let r = Renderer::new(sensor, RenderOptions { noise: true, optics_only: false, sample_scale: 1 }, seed);
    r.render_cpu(0, &suns).counts.iter().map(|&c| c as f32).collect()
}

/// What the frames hold and how the two paths compare.
#[derive(Debug, Default)]
struct Tally {
    fits: usize,
    converged: usize,
    tied: usize,
    straddling: usize,
    max_dpos: f64,
    max_diter: i64,
}

fn compare(name: &str, sensor: &Sensor, opts: &EstimateOptions, frames: &[f32]) -> Tally {
    let px = sensor.pixels as usize;
    let layout = Layout::new(sensor);
    let nlsq = Nlsq::new(layout, opts);
    let (mut setups, mut packed): (Vec<NlsqFrame>, Vec<f32>) = (Vec::new(), Vec::new());
    for frame in frames.chunks(px) {
        let Ok(prep) = prepare(frame, &layout, opts, &mut Vec::new()) else { continue };
        setups.push(nlsq.setup(&FrameContext { frame, prep: &prep }));
        packed.extend_from_slice(frame);
    }
    let blank = NlsqOut { info: [0, u32::MAX, 0, 0], ..bytemuck::Zeroable::zeroed() };
    let (mut scalar, mut lanes) = (vec![blank; setups.len()], vec![blank; setups.len()]);
    nlsq_main(&nlsq.params, &setups, &packed, &mut scalar);
    nlsq_lanes_main(&nlsq.params, &setups, &packed, &mut lanes);
    let mut t = Tally { fits: setups.len(), ..Default::default() };
    for (i, ((s, l), f)) in scalar.iter().zip(&lanes).zip(&setups).enumerate() {
        assert_eq!(s.status(), l.status(), "{name}: fit {i}: scalar {s:?} vs lanes {l:?}");
        assert_eq!(s.info[2], l.info[2], "{name}: fit {i}: pixels used");
        t.tied += (f.tie != [0, 1, 2, 3]) as usize;
        let chip = layout.chip as u32;
        t.straddling += (0..4).any(|r| f.lo[r] < chip && f.hi[r] > chip) as usize;
        if s.status() != NLSQ_CONVERGED {
            continue;
        }
        t.converged += 1;
        for k in 0..2 {
            let d = (s.pos[k] as f64 - l.pos[k] as f64).abs();
            assert!(d <= TOL_PX, "{name}: fit {i} position {k}: scalar {s:?} vs lanes {l:?}");
            t.max_dpos = t.max_dpos.max(d);
        }
        t.max_diter = t.max_diter.max((s.iterations() as i64 - l.iterations() as i64).abs());
        assert!((s.pos[2] - l.pos[2]).abs() <= 1e-3 * s.pos[2].max(1.0), "{name}: fit {i} residual rms");
    }
    eprintln!(
        "{name}: {} fits ({} tied 3-peak/blended, {} with a window across the chip gap), {} converged, \
         max |dpos| = {:.2e} px, max |d iterations| = {}",
        t.fits, t.tied, t.straddling, t.converged, t.max_dpos, t.max_diter
    );
    t
}

#[test]
fn lanes_match_the_scalar_twin_on_rendered_frames() {
    let s = gapped();
    let o = EstimateOptions::new(&s, Algorithm::Nlsq);
    let t = compare("rendered, gaps, weighted", &s, &o, &rendered(&s, 1200, 3));
    assert!(t.converged > 1100 && t.tied > 20 && t.straddling > 20, "{t:?}");
    let mut o = o;
    o.nlsq.weighted = false;
    compare("rendered, gaps, unweighted", &s, &o, &rendered(&s, 400, 4));
    let mut o = EstimateOptions::new(&s, Algorithm::Nlsq);
    o.width = WidthModel {
        x: Quartic { a: 1.3e-8, b: 7.24e-5, c: 0.974, x0: 120.42 },
        y: Quartic { a: 1.0e-8, b: 5e-5, c: 1.05, x0: 110.0 },
    };
    compare("rendered, gaps, quartic widths", &s, &o, &rendered(&s, 400, 5));
}

#[test]
fn lanes_handle_partial_blocks_and_failures() {
    // Fewer setups than a block, a block and one more, and a frame with no usable pixel.
    let s = Sensor::ss411();
    let o = EstimateOptions::new(&s, Algorithm::Nlsq);
    let frames = rendered(&s, 40, 7);
    let px = s.pixels as usize;
    let layout = Layout::new(&s);
    let nlsq = Nlsq::new(layout, &o);
    let mut setups = Vec::new();
    let mut packed = Vec::new();
    for frame in frames.chunks(px) {
        let Ok(prep) = prepare(frame, &layout, &o, &mut Vec::new()) else { continue };
        setups.push(nlsq.setup(&FrameContext { frame, prep: &prep }));
        packed.extend_from_slice(frame);
    }
    setups[2].hi = [0; 4];
    setups[2].lo = [0; 4];
    for n in [1, 3, LANES, LANES + 1] {
        let blank = NlsqOut { info: [0, u32::MAX, 0, 0], ..bytemuck::Zeroable::zeroed() };
        let (mut a, mut b) = (vec![blank; n], vec![blank; n]);
        nlsq_main(&nlsq.params, &setups[..n], &packed, &mut a);
        nlsq_lanes_main(&nlsq.params, &setups[..n], &packed, &mut b);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.status(), y.status(), "{n}: {x:?} vs {y:?}");
            assert!((x.pos[0] - y.pos[0]).abs() as f64 <= TOL_PX);
        }
    }
}

#[test]
fn estimate_frames_lanes_match_scalar() {
    let s = gapped();
    let frames = rendered(&s, 800, 11);
    let mut o = EstimateOptions::new(&s, Algorithm::Nlsq);
    assert_eq!(o.nlsq.cpu, CpuFit::Lanes, "lanes are the default CPU path");
    let lanes = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
    o.nlsq.cpu = CpuFit::Scalar;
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
    assert!(lanes.iter().filter(|e| e.status == Status::Ok).count() > 700);
}

/// The AVX2 + FMA clone of the lanes and the baseline (SSE2) build of the same code give the
/// same bits: no operation contracts to a fused multiply-add and `exp` is one polynomial.
#[test]
fn instruction_sets_agree_bit_for_bit() {
    let s = gapped();
    let frames = rendered(&s, 600, 13);
    for weighted in [true, false] {
        let mut o = EstimateOptions::new(&s, Algorithm::Nlsq);
        o.nlsq.weighted = weighted;
        o.nlsq.cpu = CpuFit::LanesBaseline;
        let base = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
        o.nlsq.cpu = CpuFit::Lanes;
        let best = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
        assert_eq!(format!("{base:?}"), format!("{best:?}"), "weighted {weighted}");
        assert!(base.iter().filter(|e| e.status == Status::Ok).count() > 600 * 8 / 10);
    }
    if !suncal::cpu::simd::avx2_available() {
        eprintln!("this CPU has no AVX2+FMA: both runs took the baseline");
    }
}

/// A frame's lanes fit does not depend on which frames share its block: the lanes path reorders a
/// chunk's frames to put alike ones together, so the same frames in a shuffled order must give
/// each frame the same bits, for NLSQ and for the profile fit.
#[test]
fn a_frames_fit_does_not_depend_on_its_block_neighbours() {
    let s = gapped();
    let px = s.pixels as usize;
    let frames = rendered(&s, 500, 17);
    let n = frames.len() / px;
    // A fixed shuffle (multiplicative step coprime to n).
    let step = (1..n).rev().find(|k| gcd(*k, n) == 1 && *k < n / 2).unwrap();
    let perm: Vec<usize> = (0..n).map(|i| (i * step + 3) % n).collect();
    let shuffled: Vec<f32> = perm.iter().flat_map(|&i| frames[i * px..(i + 1) * px].iter().copied()).collect();
    for alg in [Algorithm::Nlsq, Algorithm::Profile] {
        let o = EstimateOptions::new(&s, alg);
        let a = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
        let b = estimate_frames(&s, &shuffled, &o, &Engine::Cpu).unwrap();
        for (j, &i) in perm.iter().enumerate() {
            assert_eq!(format!("{:?}", a[i]), format!("{:?}", b[j]), "{alg:?}: frame {i} (shuffled to {j})");
        }
        assert!(a.iter().filter(|e| e.status == Status::Ok).count() > n * 8 / 10, "{alg:?}");
    }
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}
