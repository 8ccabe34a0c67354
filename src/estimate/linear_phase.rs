//! Linear phase (thesis §2.3.3, eq 2.28–2.34): the frame is split into an x and a y sub-image
//! (eq 2.32), each compared in the frequency domain with a reference image of its pair from the
//! model (eq 2.33/2.34); the phase of the cross spectrum is linear in frequency with slope set by
//! the shift (eq 2.29/2.30), and a weighted least-squares line through the origin gives it.
//!
//! Per pair: the sub-image is the background-subtracted frame inside a window of
//! `window_sigmas × sigma` around each member (cut half-way to the other family's peaks), zero
//! elsewhere, on an `N`-point grid (64, or the next power of two that holds the pair with room to
//! shift). The reference is the model pair — Gaussians of the width model's sigma at the current
//! estimate, `spacing` apart in chip-1 coordinates (so a pair straddling the chip gap keeps its
//! metric), with amplitudes fitted by linear least squares so unequal peaks do not bias the phase —
//! under the same window. Cross spectrum `C[k] = D[k] conj(R[k])`, phase
//! `psi[k] = -2 pi k alpha / N` (eq 2.30), weights `|R[k]|^2` (the phase noise of bin k scales as
//! `1 / |R[k]|^2` under white noise), unwrapped against the running estimate. The estimate moves
//! by alpha (eq 2.31) and the reference is rebuilt (`iterations` passes).
//!
//! Overlap (3-peak case), as §2.3.3 says: the merged physical peak belongs to both sub-images
//! and is used by neither; each pair is located from its other, non-overlapping member alone.

use super::{Estimator, FrameContext, Refined, Status, Workspace};
use crate::detect::Layout;
use crate::estimate::width_model::WidthModel;
use rustfft::num_complex::Complex;
use rustfft::{FftPlanner, Fft};
use std::sync::Arc;

/// Settings of the linear-phase estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearPhaseConfig {
    /// Half-width of each member's window in sigmas.
    pub window_sigmas: f64,
    /// Reference rebuilds (each one FFT pair per family).
    pub iterations: u32,
    /// Frequencies whose reference power is below this fraction of the largest are left out.
    pub min_power: f64,
}

impl Default for LinearPhaseConfig {
    fn default() -> Self {
        LinearPhaseConfig { window_sigmas: 4.0, iterations: 3, min_power: 1e-4 }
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
    k: usize,
    lo: usize,
    hi: usize,
}

/// The phase line fit of one cross spectrum: slope alpha [px] and the weighted rms residual [rad].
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

impl LinearPhase {
    pub fn new(layout: Layout, width: WidthModel, config: LinearPhaseConfig) -> LinearPhase {
        LinearPhase { layout, width, config }
    }

    /// Windows of the non-merged members of family `f`, cut half-way to the other family.
    fn windows(&self, ctx: &FrameContext<'_>, f: usize, sigma: f64, out: &mut [Window; 2]) -> usize {
        let mt = &ctx.prep.matched;
        let m = mt.m(&self.layout);
        let last = (ctx.frame.len() - 1) as f64;
        let half = (self.config.window_sigmas * sigma).ceil();
        let mut n = 0;
        for k in [2 * f, 2 * f + 1] {
            if mt.is_shared(k) {
                continue;
            }
            let c = m[k].round().clamp(0.0, last);
            let (mut lo, mut hi) = ((c - half).max(0.0), (c + half).min(last));
            for (j, &mj) in m.iter().enumerate() {
                if Layout::family(j) == f {
                    continue;
                }
                let mid = 0.5 * (m[k] + mj);
                if mj > m[k] {
                    hi = hi.min(mid.floor());
                } else {
                    lo = lo.max(mid.ceil());
                }
            }
            out[n] = Window { k, lo: lo as usize, hi: hi.max(lo) as usize };
            n += 1;
        }
        n
    }

    /// The model's peak shape at pixel `p` (chip-1 coordinate) for a centre `u`.
    fn shape(p: f64, u: f64, sigma: f64) -> f64 {
        let e = p - u;
        (-0.5 * e * e / (sigma * sigma)).exp()
    }

    /// Locate family `f`: returns the refined first-member coordinate and the last phase rms.
    fn locate(&self, ctx: &FrameContext<'_>, f: usize, fft: &mut FftScratch) -> Result<(f64, f64), Status> {
        let mt = &ctx.prep.matched;
        let (frame, bg) = (ctx.frame, ctx.background());
        let spacing = self.layout.spacing[f];
        let sigma = self.width.family(f).sigma(mt.u[2 * f]);
        let mut wins = [Window { k: 0, lo: 0, hi: 0 }; 2];
        let nw = self.windows(ctx, f, sigma, &mut wins);
        let wins = &wins[..nw];
        if wins.is_empty() {
            return Err(Status::Diverged);
        }
        let n0 = wins.iter().map(|w| w.lo).min().unwrap_or(0);
        let span = wins.iter().map(|w| w.hi).max().unwrap_or(0) - n0 + 1;
        let n = (span + 16).next_power_of_two().max(64);
        let plan = fft.plan(n);
        let mut u1 = mt.u[2 * f];
        let mut rms = 0.0;
        for _ in 0..self.config.iterations.max(1) {
            let centre = |k: usize| if k % 2 == 0 { u1 } else { u1 + spacing };
            let z = Complex::new(0.0, 0.0);
            fft.data.iter_mut().for_each(|c| *c = z);
            fft.reference.iter_mut().for_each(|c| *c = z);
            for w in wins {
                // Linear least-squares amplitude of this member under its window.
                let (mut sdg, mut sgg) = (0.0, 0.0);
                for p in w.lo..=w.hi {
                    let g = Self::shape(self.layout.u_of_pixel(f, p), centre(w.k), sigma);
                    sdg += (frame[p] as f64 - bg) * g;
                    sgg += g * g;
                }
                let a = if sgg > 0.0 { sdg / sgg } else { 0.0 };
                if !(a > 0.0) {
                    return Err(Status::Diverged);
                }
                for p in w.lo..=w.hi {
                    let g = Self::shape(self.layout.u_of_pixel(f, p), centre(w.k), sigma);
                    fft.data[p - n0] = Complex::new(frame[p] as f64 - bg, 0.0);
                    fft.reference[p - n0] = Complex::new(a * g, 0.0);
                }
            }
            plan.process_with_scratch(&mut fft.data, &mut fft.work);
            plan.process_with_scratch(&mut fft.reference, &mut fft.work);
            let fit = phase_slope(&fft.data, &fft.reference, self.config.min_power).ok_or(Status::Diverged)?;
            u1 += fit.alpha;
            rms = fit.rms;
            if (u1 - mt.u[2 * f]).abs() > 3.0 || !u1.is_finite() {
                return Err(Status::Diverged);
            }
        }
        Ok((u1, rms))
    }
}

impl Estimator for LinearPhase {
    fn refine(&self, ctx: &FrameContext<'_>, ws: &mut Workspace) -> Result<Refined, Status> {
        let (ux, rx) = self.locate(ctx, 0, &mut ws.fft)?;
        let (uy, ry) = self.locate(ctx, 1, &mut ws.fft)?;
        let s = self.layout.spacing;
        let rms = (0.5 * (rx * rx + ry * ry)).sqrt();
        Ok(Refined { u: [ux, ux + s[0], uy, uy + s[1]], iterations: 0, residual_rms: Some(rms) })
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
