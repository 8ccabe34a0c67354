//! Cramér–Rao lower bound for the peak positions (after Winick 1986, the pixelated Gaussian
//! spot, here the 1-D four-peak image model of eq 2.17–2.19).
//!
//! Pixel k's count is Poisson electrons of its expected signal plus Gaussian read noise; with
//! Snyder's approximation (read noise as a shifted Poisson of mean `read^2`) the log-likelihood's
//! Fisher information is, for parameters theta = `[a1, a2, a3, a4, u_x1, u_y1]` (eq 2.20, the
//! pair spacings fixed, the background known),
//!
//! `F_ij = sum_k (d mu_k / d theta_i)(d mu_k / d theta_j) / var_k`,
//! `var_k = max(mu_k - bias, 0) / g + (read / g)^2 (+ 1/12 for integer counts)` [ADU],
//!
//! and `var(u_f1) >= (F^-1)_ff`. The derivatives are central differences of
//! [`synth::expected_frame`], so the bound shares no code with the NLSQ's analytic Jacobian.
//! A pair's position bound is also the bound for any unbiased estimator of the pair's mean
//! position `(u_f1 + u_f2 - S_f) / 2`, which is all the sun vector depends on (eq 2.5/2.6).

use super::synth::{self, SynthSpec};
use super::width_model::WidthModel;
use super::{estimate_frame, Algorithm, EstimateOptions, NoiseModel, Workspace};
use crate::detect::Layout;
use crate::sensor::Sensor;
use nalgebra::{Matrix6, Vector6};
use rand::SeedableRng;
use rayon::prelude::*;

/// Fisher information of `[a1..a4, u_x1, u_y1]` for the model frame at `u1 = [u_x1, u_y1]`.
pub fn fisher(layout: &Layout, width: &WidthModel, u1: [f64; 2], amp: [f64; 4], bg: f64, noise: &NoiseModel) -> Matrix6<f64> {
    let frame = |t: &[f64; 6]| {
        let u = [t[4], t[4] + layout.spacing[0], t[5], t[5] + layout.spacing[1]];
        synth::expected_frame(layout, width, u, [t[0], t[1], t[2], t[3]], bg)
    };
    let theta = [amp[0], amp[1], amp[2], amp[3], u1[0], u1[1]];
    let mu = frame(&theta);
    let grads: Vec<Vec<f64>> = (0..6)
        .map(|i| {
            let h = if i < 4 { 1e-3 * theta[i].abs().max(1.0) } else { 1e-4 };
            let (mut p, mut m) = (theta, theta);
            p[i] += h;
            m[i] -= h;
            let (fp, fm) = (frame(&p), frame(&m));
            fp.iter().zip(&fm).map(|(a, b)| (a - b) / (2.0 * h)).collect()
        })
        .collect();
    let mut f = Matrix6::zeros();
    for k in 0..mu.len() {
        let w = 1.0 / noise.variance(mu[k]);
        let d = Vector6::from_fn(|i, _| grads[i][k]);
        f += d * d.transpose() * w;
    }
    f
}

/// The bound's standard deviations `[sd(u_x1), sd(u_y1)]` [px]; `None` if F is singular.
pub fn position_bound(layout: &Layout, width: &WidthModel, u1: [f64; 2], amp: [f64; 4], bg: f64, noise: &NoiseModel) -> Option<[f64; 2]> {
    let inv = fisher(layout, width, u1, amp, bg, noise).try_inverse()?;
    (inv[(4, 4)] > 0.0 && inv[(5, 5)] > 0.0).then(|| [inv[(4, 4)].sqrt(), inv[(5, 5)].sqrt()])
}

/// One estimator's accuracy on model-matched frames against the bound.
#[derive(Debug, Clone, PartialEq)]
pub struct EfficiencyRow {
    pub algorithm: Algorithm,
    /// Frames with status ok (of all drawn).
    pub frames: usize,
    pub drawn: usize,
    /// RMS error of the pair positions `[x, y]` [px].
    pub rms_px: [f64; 2],
    /// Mean error (bias) of the pair positions over all frames [px].
    pub bias_px: [f64; 2],
    /// RMS of the per-frame bound over the same frames [px].
    pub bound_px: [f64; 2],
    /// `sqrt(sum err^2 / sum bound^2)` over both families: 1 is efficient.
    pub efficiency: f64,
    /// The same with each point's own mean error removed (spread over the repeats only): the
    /// noise part, free of the estimator's position-dependent bias.
    pub noise_efficiency: f64,
}

/// The pair position `(u_f1 + u_f2 - S_f) / 2` of family `f`.
pub fn pair_position(u: &[f64; 4], layout: &Layout, f: usize) -> f64 {
    0.5 * (u[2 * f] + u[2 * f + 1] - layout.spacing[f])
}

/// Sums of one algorithm's errors: per family, over frames.
#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    n: usize,
    e: [f64; 2],
    e2: [f64; 2],
    b2: [f64; 2],
    /// Within-point sum of squares and its bound-weighted degrees of freedom.
    within: f64,
    dof_b2: f64,
}

impl Sums {
    fn add(&mut self, o: &Sums) {
        self.n += o.n;
        for f in 0..2 {
            self.e[f] += o.e[f];
            self.e2[f] += o.e2[f];
            self.b2[f] += o.b2[f];
        }
        self.within += o.within;
        self.dof_b2 += o.dof_b2;
    }
}

/// Model-matched frames (the estimators' own Gaussian model at `spec`'s width, with `noise`)
/// at every sun vector of `suns`, `repeats` draws each; every algorithm of `algorithms`
/// estimates them on the CPU, and its pair-position errors are compared with the bound.
/// Frames with a merged x/y peak are skipped (their bound depends on how an estimator
/// constrains the merged amplitudes).
pub fn model_matched_study(
    sensor: &Sensor,
    spec: &SynthSpec,
    noise: &NoiseModel,
    suns: &[[f64; 3]],
    repeats: usize,
    seed: u64,
    algorithms: &[Algorithm],
) -> Vec<EfficiencyRow> {
    let layout = Layout::new(sensor);
    let opts: Vec<EstimateOptions> = algorithms
        .iter()
        .map(|&a| EstimateOptions { width: spec.width, noise: *noise, ..EstimateOptions::new(sensor, a) })
        .collect();
    let ests: Vec<_> = opts.iter().map(|o| super::estimator(sensor, o)).collect();
    let zero = vec![Sums::default(); algorithms.len()];
    let mut drawn = 0;
    let per_point: Vec<Vec<Sums>> = suns
        .par_iter()
        .enumerate()
        .map(|(i, &s0)| {
            let mut acc = zero.clone();
            let Ok(t) = synth::truth(sensor, spec, s0) else { return acc };
            if sensor.forward(s0).map(|p| p.physical_count()).unwrap_or(0) != 4 {
                return acc;
            }
            let Some(bound) = position_bound(&layout, &spec.width, [t.u[0], t.u[2]], t.amp, spec.background_adu, noise) else {
                return acc;
            };
            let expected = synth::expected_frame(&layout, &spec.width, t.u, t.amp, spec.background_adu);
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
            let mut ws = Workspace::default();
            for _ in 0..repeats {
                let frame = synth::draw(&expected, noise, &mut rng);
                for (a, (o, e)) in opts.iter().zip(&ests).enumerate() {
                    let r = estimate_frame(sensor, &layout, e.as_ref(), o, &frame, &mut ws);
                    let Some(m) = r.m.filter(|_| r.status == super::Status::Ok) else { continue };
                    let u: [f64; 4] = std::array::from_fn(|k| layout.u_of_m(Layout::family(k), m[k]));
                    acc[a].n += 1;
                    for f in 0..2 {
                        let err = pair_position(&u, &layout, f) - t.u[2 * f];
                        acc[a].e[f] += err;
                        acc[a].e2[f] += err * err;
                        acc[a].b2[f] += bound[f] * bound[f];
                    }
                }
            }
            for s in acc.iter_mut().filter(|s| s.n > 1) {
                let n = s.n as f64;
                s.within = (0..2).map(|f| s.e2[f] - s.e[f] * s.e[f] / n).sum();
                s.dof_b2 = (0..2).map(|f| s.b2[f] / n * (n - 1.0)).sum();
            }
            acc
        })
        .collect();
    let mut total = zero.clone();
    for p in &per_point {
        if p.iter().any(|s| s.n > 0) {
            drawn += repeats;
        }
        for (t, s) in total.iter_mut().zip(p) {
            t.add(s);
        }
    }
    algorithms
        .iter()
        .zip(total)
        .map(|(&algorithm, s)| {
            let nf = s.n.max(1) as f64;
            EfficiencyRow {
                algorithm,
                frames: s.n,
                drawn,
                rms_px: [(s.e2[0] / nf).sqrt(), (s.e2[1] / nf).sqrt()],
                bias_px: [s.e[0] / nf, s.e[1] / nf],
                bound_px: [(s.b2[0] / nf).sqrt(), (s.b2[1] / nf).sqrt()],
                efficiency: ((s.e2[0] + s.e2[1]) / (s.b2[0] + s.b2[1])).sqrt(),
                noise_efficiency: (s.within / s.dof_b2).sqrt(),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// White noise, equal isolated peaks: `var(u) = sigma_w sigma_n^2 / (a^2 sqrt(pi))` per
    /// pair (two peaks of `a^2 sqrt(pi) / (2 sigma_w sigma_n^2)` information each), the
    /// position uncorrelated with the amplitudes by symmetry. Sampling adds terms of relative
    /// size ~exp(-pi^2 sigma^2) (Poisson summation): 2e-6 at sigma = 1.15.
    #[test]
    fn white_noise_bound_matches_the_closed_form() {
        let layout = Layout::new(&Sensor::ss411());
        let noise = NoiseModel { e_per_adu: 15.0, read_noise_e: 150.0, bias_adu: 0.0, shot_noise: false, quantised: false };
        let sn2 = noise.floor_variance();
        for sigma in [1.15, 1.5, 2.0] {
            let w = WidthModel::constant(sigma);
            let a = 2000.0;
            let b = position_bound(&layout, &w, [60.3, 170.6], [a; 4], 70.0, &noise).unwrap();
            let want = (sigma * sn2 / (a * a * std::f64::consts::PI.sqrt())).sqrt();
            // The y pair (11.1 px apart) is isolated only while sigma is small.
            let n = if sigma < 1.6 { 2 } else { 1 };
            for v in &b[..n] {
                assert!((v / want - 1.0).abs() < 1e-4, "sigma {sigma}: {v} vs {want}");
            }
        }
    }

    #[test]
    fn shot_noise_raises_the_bound() {
        let layout = Layout::new(&Sensor::ss411());
        let w = WidthModel::default();
        let quiet = NoiseModel { e_per_adu: 15.0, read_noise_e: 30.0, bias_adu: 40.0, shot_noise: false, quantised: true };
        let shot = NoiseModel { shot_noise: true, ..quiet };
        let b0 = position_bound(&layout, &w, [60.3, 170.6], [2700.0; 4], 70.0, &quiet).unwrap();
        let b1 = position_bound(&layout, &w, [60.3, 170.6], [2700.0; 4], 70.0, &shot).unwrap();
        assert!(b1[0] > 3.0 * b0[0], "{b0:?} {b1:?}");
    }
}
