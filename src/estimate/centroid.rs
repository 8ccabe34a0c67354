//! First-order centroid (thesis §2.3.1, eq 2.15–2.16 in one dimension): each logical peak's
//! position is the intensity-weighted mean pixel position over a window around its coarse
//! position, after subtracting the frame's background.
//!
//! The window is centred on the pixel nearest the current estimate and reaches
//! `window_sigmas × sigma` (at least 2 px) either side; it stops half-way to a neighbouring
//! peak of the other family, and is re-centred (at most twice) when the centroid moves to
//! another pixel. Pixel positions are chip-1 coordinates, so a window that crosses the chip gap
//! stays metric. A logical peak blended with one of the other family (merged into one maximum,
//! the 3-peak case, or closer than `blend_px`), or cut by a non-negligible chip gap or an array
//! end (part of its light falls between the chips or off the array), takes its pair partner's
//! position plus or minus the spacing, as §2.3.3 does for linear-phase; a pair with neither member
//! usable is `in_gap`, `off_array` or `diverged`.
//!
//! Known bias: the window truncates the peak's tails (sampled Gaussians of sigma 1.15 px in ±3 px
//! windows: 0.0085 px rms, 0.073 px at worst over the field), a neighbour's tail leaks in, and both
//! grow with the width (with Table 3.1's quartic, 4.7 px wide at the array ends, 0.02 px rms and
//! 0.17 px at worst): the centroid does not model the peak shape.

use super::{Estimator, FrameContext, Refined, Status, Workspace};
use crate::cpu::simd::Isa;
use crate::detect::Layout;
use crate::estimate::width_model::WidthModel;

/// Window settings of the centroid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CentroidConfig {
    /// Half-width of the window in peak sigmas (at least 2 px).
    pub window_sigmas: f64,
}

impl Default for CentroidConfig {
    fn default() -> Self {
        CentroidConfig { window_sigmas: 2.6 }
    }
}

/// The centroid estimator.
#[derive(Debug, Clone)]
pub struct Centroid {
    pub layout: Layout,
    pub width: WidthModel,
    pub config: CentroidConfig,
}

impl Centroid {
    pub fn new(layout: Layout, width: WidthModel, config: CentroidConfig) -> Centroid {
        Centroid { layout, width, config }
    }

    /// Eq 2.15 over pixels `lo..=hi`: `sum u(k) (I_k - b) / sum (I_k - b)` in chip-1
    /// coordinates of family `f`; `None` when the window holds no signal.
    #[inline(always)]
    pub fn window_centroid(&self, frame: &[f32], bg: f64, f: usize, lo: usize, hi: usize) -> Option<f64> {
        let (mut s, mut sk) = (0.0, 0.0);
        // `Layout::u_of_pixel` with the pixel index counted in f64 (exact): a `usize` to `f64`
        // conversion is five instructions on x86-64, the count one.
        let (chip, delta) = (self.layout.chip, self.layout.delta[f]);
        let mut kf = lo as f64;
        for (k, &v) in frame.iter().enumerate().take(hi + 1).skip(lo) {
            let w = v as f64 - bg;
            s += w;
            sk += w * (kf + if k >= chip { delta } else { 0.0 });
            kf += 1.0;
        }
        (s > 0.0).then(|| sk / s)
    }

    /// The window `[lo, hi]` around pixel `c` for logical peak `k`, cut half-way to the other
    /// family's peaks (`m` holds the current pixel coordinates of all four; `skip` marks the
    /// same family's, a spacing apart).
    #[inline(always)]
    fn window(&self, k: usize, c: usize, half: usize, m: &[f64; 4], skip: &[bool; 4], len: usize) -> (usize, usize) {
        let (mut lo, mut hi) = (c.saturating_sub(half) as f64, (c + half).min(len - 1) as f64);
        for (j, &mj) in m.iter().enumerate() {
            if j == k || skip[j] {
                continue;
            }
            let mid = 0.5 * (m[k] + mj);
            if mj > m[k] {
                hi = hi.min(mid.floor());
            } else {
                lo = lo.max(mid.ceil());
            }
        }
        (lo.max(0.0) as usize, hi.max(lo) as usize)
    }
}

impl Estimator for Centroid {
    fn refine(&self, ctx: &FrameContext<'_>, _ws: &mut Workspace) -> Result<Refined, Status> {
        refine_on(Isa::current(), self, ctx)
    }
}

crate::cpu::simd::dispatch! {
    /// [`Centroid`]'s refinement compiled for `isa`. On AVX2 its roundings (`round`, `floor`,
    /// `ceil`, a few tens a frame) are single instructions instead of libm calls; nothing is
    /// fused, so the positions are the same on both (`refinement_is_the_same_on_both_instruction_sets`).
    fn refine_on(c: &Centroid, ctx: &FrameContext<'_>) -> Result<Refined, Status> {
        c.refine_frame(ctx)
    }
}

impl Centroid {
    /// Eq 2.15–2.16 for the four logical peaks, with the module's window, re-centring and
    /// partner rules; inlined into each instruction set's [`refine_on`].
    #[inline(always)]
    fn refine_frame(&self, ctx: &FrameContext<'_>) -> Result<Refined, Status> {
        let mt = &ctx.prep.matched;
        let (frame, bg) = (ctx.frame, ctx.background());
        let mut u = mt.u;
        let mut m = mt.m(&self.layout);
        for k in 0..4 {
            if ctx.prep.excluded[k] {
                continue;
            }
            let f = Layout::family(k);
            let sigma = self.width.family(f).sigma(mt.u[2 * f]);
            let half = (self.config.window_sigmas * sigma).ceil().max(2.0) as usize;
            let skip: [bool; 4] = std::array::from_fn(|j| Layout::family(j) == f);
            let mut c = m[k].round().clamp(0.0, (frame.len() - 1) as f64) as usize;
            for _ in 0..3 {
                let (lo, hi) = self.window(k, c, half, &m, &skip, frame.len());
                let uk = self.window_centroid(frame, bg, f, lo, hi).ok_or(Status::Diverged)?;
                u[k] = uk;
                m[k] = self.layout.m_of_u(f, uk).unwrap_or(uk);
                let next = m[k].round().clamp(0.0, (frame.len() - 1) as f64) as usize;
                if next == c {
                    break;
                }
                c = next;
            }
            if (u[k] - mt.u[k]).abs() > 2.0 * half as f64 {
                return Err(Status::Diverged);
            }
        }
        for k in (0..4).filter(|&k| ctx.prep.excluded[k]) {
            if ctx.prep.excluded[k ^ 1] {
                return Err(ctx.prep.unusable());
            }
            let s = self.layout.spacing[Layout::family(k)];
            u[k] = if k % 2 == 0 { u[k + 1] - s } else { u[k - 1] + s };
        }
        Ok(Refined { u, iterations: 0, residual_rms: None })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::synth::{draw, expected_frame, truth, SynthSpec};
    use crate::estimate::{prepare, EstimateOptions, NoiseModel};
    use crate::sensor::Sensor;
    use rand::SeedableRng;

    /// The AVX2 clone of the refinement gives the baseline's positions to the bit (and the same
    /// failures), on noisy frames over the field of view.
    #[test]
    fn refinement_is_the_same_on_both_instruction_sets() {
        // (Without AVX2 both calls run the baseline; CI's machines have it.)
        let sensor = Sensor::ss411();
        let opts = EstimateOptions::new(&sensor, crate::estimate::Algorithm::Centroid);
        let layout = Layout::new(&sensor);
        let c = Centroid::new(layout, opts.width, opts.centroid);
        let spec = SynthSpec::default();
        let noise = NoiseModel::from_sensor(&sensor);
        let mut rng = rand::rngs::StdRng::seed_from_u64(17);
        let (mut refined, mut failed) = (0, 0);
        for i in 0..400 {
            let (a, b) = (i as f64 * 0.61, 0.9 * (i as f64 / 400.0));
            let s0 = [b * a.cos(), b * a.sin(), 1.0];
            let Ok(t) = truth(&sensor, &spec, s0) else { continue };
            let expected = expected_frame(&layout, &spec.width, t.u, t.amp, spec.background_adu);
            let frame = draw(&expected, &noise, &mut rng);
            let Ok(prep) = prepare(&frame, &layout, &opts, &mut Vec::new()) else { continue };
            let ctx = FrameContext { frame: &frame, prep: &prep };
            let [x, y] = [Isa::Baseline, Isa::Avx2].map(|isa| refine_on(isa, &c, &ctx));
            match (&x, &y) {
                (Ok(x), Ok(y)) => assert_eq!(x.u.map(f64::to_bits), y.u.map(f64::to_bits), "frame {i}"),
                _ => assert_eq!(x.as_ref().err(), y.as_ref().err(), "frame {i}"),
            }
            (refined, failed) = (refined + x.is_ok() as usize, failed + x.is_err() as usize);
        }
        assert!(refined > 300, "refined {refined}, failed {failed}");
    }
}
