//! Linear phase (thesis §2.3.3, eq 2.28–2.34): the frame is split into an x and a y sub-image
//! (eq 2.32), each compared in the frequency domain with a reference image of its pair from the
//! model (eq 2.33/2.34); the phase of the cross spectrum is linear in frequency with slope set by
//! the shift (eq 2.29/2.30), and a weighted least-squares line through the origin gives it.
//!
//! Per pair: the sub-image (eq 2.32) is the frame less its background and less the other
//! pair's model at its current estimate, inside a window of `window_sigmas × sigma` around each
//! member, zero elsewhere, on an `N`-point grid (64, or the next power of two that holds the pair with room to
//! shift). The reference is the model pair — Gaussians of the width model's sigma at the current
//! estimate, `spacing` apart in chip-1 coordinates (so a pair straddling the chip gap keeps its
//! metric), with amplitudes fitted by linear least squares so unequal peaks do not bias the phase —
//! under the same window (both members always: a blended member's tail still reaches the other's
//! window, at its partner's amplitude). Cross spectrum `C[k] = D[k] conj(R[k])`, phase
//! `psi[k] = -2 pi k alpha / N` (eq 2.30), weights `|R[k]|^2` (the phase noise of bin k scales as
//! `1 / |R[k]|^2` under white noise), unwrapped against the running estimate. The estimate moves
//! by alpha (eq 2.31), and the two pairs take turns (up to `iterations` rounds, until both move
//! less than `tol_px`), each sub-image using the other pair's latest estimate. The fixed point is
//! where data and model agree in phase; on model-matched frames it is the truth (to 1e-7 px in 8
//! rounds), the separation of eq 2.32 removing the bias a neighbouring peak would otherwise cause.
//!
//! Overlap (3-peak case), as §2.3.3 says: the merged physical peak belongs to both sub-images
//! and is used by neither; each pair is located from its other, non-overlapping member alone.
//! The same holds for two resolved peaks closer than `blend_px` (blended). A peak cut by the chip
//! gap or an array end needs nothing special: the reference is sampled at the same pixels.

use super::{Estimator, FrameContext, Refined, Status, Workspace};
use crate::detect::Layout;
use crate::estimate::width_model::WidthModel;
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;

/// Settings of the linear-phase estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearPhaseConfig {
    /// Half-width of each member's window in sigmas.
    pub window_sigmas: f64,
    /// Most rounds (each one FFT pair per family, the reference rebuilt at the new estimate).
    pub iterations: u32,
    /// Stop when both pairs moved less than this in a round \[px\].
    pub tol_px: f64,
    /// Frequencies whose reference power is below this fraction of the largest are left out.
    pub min_power: f64,
}

impl Default for LinearPhaseConfig {
    fn default() -> Self {
        LinearPhaseConfig { window_sigmas: 4.0, iterations: 8, tol_px: 1e-6, min_power: 0.1 }
    }
}

/// FFT plans and buffers, one set per thread.
pub struct FftScratch {
    planner: FftPlanner<f64>,
    data: Vec<Complex<f64>>,
    reference: Vec<Complex<f64>>,
    work: Vec<Complex<f64>>,
}

impl Default for FftScratch {
    fn default() -> Self {
        FftScratch { planner: FftPlanner::new(), data: Vec::new(), reference: Vec::new(), work: Vec::new() }
    }
}

impl FftScratch {
    fn plan(&mut self, n: usize) -> Arc<dyn Fft<f64>> {
        let plan = self.planner.plan_fft_forward(n);
        let z = Complex::new(0.0, 0.0);
        self.data.resize(n, z);
        self.reference.resize(n, z);
        self.work.resize(plan.get_inplace_scratch_len(), z);
        plan
    }
}

/// The linear-phase estimator.
#[derive(Debug, Clone)]
pub struct LinearPhase {
    pub layout: Layout,
    pub width: WidthModel,
    pub config: LinearPhaseConfig,
}

/// One member's window on the frame, `lo..=hi`.
#[derive(Debug, Clone, Copy)]
struct Window {
    lo: usize,
    hi: usize,
}

/// The phase line fit of one cross spectrum: slope alpha \[px\] and the weighted rms residual
/// \[rad\].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseFit {
    pub alpha: f64,
    pub rms: f64,
}

/// Eq 2.30 by weighted least squares through the origin: `C[k] = D[k] conj(R[k])` for
/// `k = 1 .. n/2 - 1`, phase unwrapped against the running estimate, weights `|R[k]|^2` above
/// `min_power` of the largest. `None` without a usable frequency.
pub fn phase_slope(data: &[Complex<f64>], reference: &[Complex<f64>], min_power: f64) -> Option<PhaseFit> {
    let n = data.len();
    let power = |k: usize| reference[k].norm_sqr();
    let top = (1..n / 2).map(power).fold(0.0, f64::max);
    if !(top > 0.0) {
        return None;
    }
    let omega = std::f64::consts::TAU / n as f64;
    let (mut swk2, mut swkp, mut alpha) = (0.0, 0.0, 0.0);
    let mut used = 0;
    for k in 1..n / 2 {
        let w = power(k);
        if w < min_power * top {
            continue;
        }
        let c = data[k] * reference[k].conj();
        let pred = -omega * k as f64 * alpha;
        let psi = pred + wrap(c.arg() - pred);
        swk2 += w * (k * k) as f64;
        swkp += w * k as f64 * psi;
        alpha = -swkp / (swk2 * omega);
        used += 1;
    }
    if used == 0 {
        return None;
    }
    let (mut sw, mut swr2) = (0.0, 0.0);
    for k in 1..n / 2 {
        let w = power(k);
        if w < min_power * top {
            continue;
        }
        let pred = -omega * k as f64 * alpha;
        let r = wrap((data[k] * reference[k].conj()).arg() - pred);
        sw += w;
        swr2 += w * r * r;
    }
    Some(PhaseFit { alpha, rms: (swr2 / sw).sqrt() })
}

/// Angle into `(-pi, pi]`.
fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    a - t * ((a + std::f64::consts::PI) / t).floor()
}

/// The running estimate of both pairs: first-member chip-1 coordinates and amplitudes.
#[derive(Debug, Clone, Copy)]
struct PairState {
    u1: [f64; 2],
    amp: [[f64; 2]; 2],
    sigma: [f64; 2],
}

impl LinearPhase {
    pub fn new(layout: Layout, width: WidthModel, config: LinearPhaseConfig) -> LinearPhase {
        LinearPhase { layout, width, config }
    }

    /// The model's peak shape at pixel `p` (chip-1 coordinate) for a centre `u`.
    fn shape(p: f64, u: f64, sigma: f64) -> f64 {
        let e = p - u;
        (-0.5 * e * e / (sigma * sigma)).exp()
    }

    /// Centre of member `j` (0 or 1) of family `f`.
    fn centre(&self, st: &PairState, f: usize, j: usize) -> f64 {
        st.u1[f] + j as f64 * self.layout.spacing[f]
    }

    /// The other family's model at pixel `k` (what eq 2.32 separates out of the sub-image).
    fn other_model(&self, st: &PairState, f: usize, k: usize) -> f64 {
        let g = 1 - f;
        let p = self.layout.u_of_pixel(g, k);
        (0..2).map(|j| st.amp[g][j] * Self::shape(p, self.centre(st, g, j), st.sigma[g])).sum()
    }

    /// Windows `lo..=hi` of the usable (not blended) members of family `f`, `window_sigmas`
    /// sigmas wide.
    fn windows(&self, ctx: &FrameContext<'_>, f: usize, sigma: f64, out: &mut [Window; 2]) -> usize {
        let mt = &ctx.prep.matched;
        let m = mt.m(&self.layout);
        let last = (ctx.frame.len() - 1) as f64;
        let half = (self.config.window_sigmas * sigma).ceil();
        let mut n = 0;
        for k in [2 * f, 2 * f + 1] {
            if ctx.prep.excluded[k] {
                continue;
            }
            let c = m[k].round().clamp(0.0, last);
            out[n] = Window { lo: (c - half).max(0.0) as usize, hi: (c + half).min(last) as usize };
            n += 1;
        }
        n
    }

    /// Linear least-squares amplitudes of both members of family `f` on its sub-image (frame
    /// minus background minus the other family) over the union of its windows: a 2×2 system,
    /// or one amplitude for both when a member is blended (its light still reaches the windows,
    /// so the model keeps it, at its partner's amplitude).
    fn amplitudes(&self, ctx: &FrameContext<'_>, st: &mut PairState, f: usize, wins: &[Window]) {
        let (frame, bg) = (ctx.frame, ctx.background());
        let (lo, hi) = (wins.iter().map(|w| w.lo).min().unwrap_or(0), wins.iter().map(|w| w.hi).max().unwrap_or(0));
        let (mut a, mut b) = ([[0.0; 2]; 2], [0.0; 2]);
        for p in (lo..=hi).filter(|p| wins.iter().any(|w| (w.lo..=w.hi).contains(p))) {
            let up = self.layout.u_of_pixel(f, p);
            let g = [0, 1].map(|j| Self::shape(up, self.centre(st, f, j), st.sigma[f]));
            let d = frame[p] as f64 - bg - self.other_model(st, f, p);
            for i in 0..2 {
                b[i] += d * g[i];
                for j in 0..2 {
                    a[i][j] += g[i] * g[j];
                }
            }
        }
        let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
        if wins.len() == 2 && det > 1e-9 * a[0][0] * a[1][1] {
            st.amp[f] = [(b[0] * a[1][1] - b[1] * a[0][1]) / det, (b[1] * a[0][0] - b[0] * a[1][0]) / det];
        } else {
            let s2 = a[0][0] + 2.0 * a[0][1] + a[1][1];
            let one = if s2 > 0.0 { (b[0] + b[1]) / s2 } else { 0.0 };
            st.amp[f] = [one; 2];
        }
    }

    /// One linear-phase step for family `f`: sub-image and reference on the union of the
    /// windows, FFT, phase slope; moves `st.u1[f]` by alpha and returns the phase rms.
    fn step(
        &self,
        ctx: &FrameContext<'_>,
        st: &mut PairState,
        f: usize,
        wins: &[Window],
        fft: &mut FftScratch,
    ) -> Result<f64, Status> {
        let (frame, bg) = (ctx.frame, ctx.background());
        // The width model follows the current estimate (eq 3.4 at the first peak's position).
        for g in 0..2 {
            st.sigma[g] = self.width.family(g).sigma(st.u1[g]);
        }
        self.amplitudes(ctx, st, f, wins);
        if st.amp[f].iter().any(|a| !(*a > 0.0)) {
            return Err(Status::Diverged);
        }
        let n0 = wins.iter().map(|w| w.lo).min().unwrap_or(0);
        let span = wins.iter().map(|w| w.hi).max().unwrap_or(0) - n0 + 1;
        let n = (span + 16).next_power_of_two().max(64);
        let plan = fft.plan(n);
        let z = Complex::new(0.0, 0.0);
        fft.data.iter_mut().for_each(|c| *c = z);
        fft.reference.iter_mut().for_each(|c| *c = z);
        for p in n0..n0 + span {
            if !wins.iter().any(|w| (w.lo..=w.hi).contains(&p)) {
                continue;
            }
            let up = self.layout.u_of_pixel(f, p);
            let r: f64 = (0..2).map(|j| st.amp[f][j] * Self::shape(up, self.centre(st, f, j), st.sigma[f])).sum();
            fft.data[p - n0] = Complex::new(frame[p] as f64 - bg - self.other_model(st, f, p), 0.0);
            fft.reference[p - n0] = Complex::new(r, 0.0);
        }
        plan.process_with_scratch(&mut fft.data, &mut fft.work);
        plan.process_with_scratch(&mut fft.reference, &mut fft.work);
        let fit = phase_slope(&fft.data, &fft.reference, self.config.min_power).ok_or(Status::Diverged)?;
        st.u1[f] += fit.alpha;
        Ok(fit.rms)
    }
}

impl Estimator for LinearPhase {
    fn refine(&self, ctx: &FrameContext<'_>, ws: &mut Workspace) -> Result<Refined, Status> {
        let mt = &ctx.prep.matched;
        let sigma = [0, 1].map(|f| self.width.family(f).sigma(mt.u[2 * f]));
        let mut st = PairState { u1: [mt.u[0], mt.u[2]], amp: [[0.0; 2]; 2], sigma };
        let mut wins = [[Window { lo: 0, hi: 0 }; 2]; 2];
        let mut nw = [0; 2];
        for f in 0..2 {
            nw[f] = self.windows(ctx, f, sigma[f], &mut wins[f]);
            if nw[f] == 0 {
                return Err(ctx.prep.unusable());
            }
        }
        // Start from the raw frame: amplitudes of both families with the other one absent.
        for f in 0..2 {
            self.amplitudes(ctx, &mut st, f, &wins[f][..nw[f]]);
        }
        let mut rms = [0.0; 2];
        let mut rounds = 0;
        while rounds < self.config.iterations.max(1) {
            rounds += 1;
            let before = st.u1;
            for f in 0..2 {
                rms[f] = self.step(ctx, &mut st, f, &wins[f][..nw[f]], &mut ws.fft)?;
                if (st.u1[f] - mt.u[2 * f]).abs() > 3.0 || !st.u1[f].is_finite() {
                    return Err(Status::Diverged);
                }
            }
            if (0..2).all(|f| (st.u1[f] - before[f]).abs() < self.config.tol_px) {
                break;
            }
        }
        let s = self.layout.spacing;
        let (ux, uy) = (st.u1[0], st.u1[1]);
        let rms = (0.5 * (rms[0] * rms[0] + rms[1] * rms[1])).sqrt();
        Ok(Refined { u: [ux, ux + s[0], uy, uy + s[1]], iterations: rounds, residual_rms: Some(rms) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A known sub-pixel shift of a sampled Gaussian pair: the phase slope recovers it.
    #[test]
    fn phase_slope_recovers_a_shift() {
        let n = 64;
        let pair = |c: f64| -> Vec<Complex<f64>> {
            (0..n)
                .map(|i| {
                    let g = |u: f64| (-0.5 * ((i as f64 - u) / 1.15).powi(2)).exp();
                    Complex::new(1000.0 * g(c) + 800.0 * g(c + 11.13), 0.0)
                })
                .collect()
        };
        let mut planner = FftPlanner::new();
        let plan = planner.plan_fft_forward(n);
        for shift in [-0.7, -0.25, 0.0, 0.13, 0.49, 1.3] {
            let mut d = pair(20.0 + shift);
            // The reference has the data's amplitudes (the estimator fits them).
            let mut r = pair(20.0);
            plan.process(&mut d);
            plan.process(&mut r);
            let fit = phase_slope(&d, &r, 1e-6).unwrap();
            // A sub-pixel shift of a *sampled* Gaussian is a linear phase only up to aliasing.
            assert!((fit.alpha - shift).abs() < 2e-3, "{shift}: {fit:?}");
        }
        let zero = vec![Complex::new(0.0, 0.0); n];
        assert!(phase_slope(&zero, &zero, 1e-6).is_none());
    }

    #[test]
    fn wrap_is_into_minus_pi_pi() {
        use std::f64::consts::PI;
        for a in [-7.0, -PI, -1.0, 0.0, 1.0, PI, 4.0, 10.0] {
            let w = wrap(a);
            let turns = (a - w) / std::f64::consts::TAU;
            assert!(w > -PI - 1e-12 && w <= PI + 1e-12 && (turns - turns.round()).abs() < 1e-9, "{a} -> {w}");
        }
    }
}
