//! CPU twin of `shaders/nlsq.wgsl`: the NLSQ fit of eq 2.17–2.27, same bindings in the same
//! order (params, setups, frames, out), same [`NlsqFrame`] / [`NlsqOut`] layouts, written in the
//! shader's shape but in f64. Where the shader splits a loop over its 32 invocations and reduces,
//! the twin runs the loop serially; everything else is step for step the same.
//!
//! The model (eq 2.17–2.19, generalised to the split array and the width model): for pixel `k`
//! and family f, `t_f = (k - ref_f) + delta_f [k on chip 2]` is the pixel's chip-1 coordinate
//! relative to `ref_f`, and
//! `I(k) = sum_f a_{f1} G(t_f - d_f) + a_{f2} G(t_f - d_f - S_f)`,
//! `G(e) = exp(-e^2 / (2 sigma_f^2))`, `sigma_f = sigma_f(ref_f + d_f)` (eq 3.4, both peaks of a
//! pair alike, eq 3.7/3.8). Parameters `theta = [a1, a2, a3, a4, d_x, d_y]` (eq 2.20).
//! Jacobian (eq 2.23–2.26 with the width's dependence on position):
//! `dG/dd = G e / sigma^2 (1 + e sigma' / sigma)`.
//! Weights `w_k = 1 / var_k`, `var_k = max(I(k) + bg - bias, 0) / g + var_floor` from the model
//! at the start of the iteration (iteratively reweighted: its fixed point solves the Poisson
//! likelihood's score equation), or `w_k = 1` for the thesis' unweighted eq 2.27.
//! Step: Levenberg–Marquardt on the Jacobi-scaled normal equations
//! `(D^-1/2 JᵀWJ D^-1/2 + lambda I) x = D^-1/2 JᵀWr`, `delta = D^-1/2 x`, by Cholesky; a trial
//! is accepted when the cost change (summed as a change, [`cost_change`]) is at most
//! [`ACCEPT_REL`] of the cost, or without the test when it is below f32's resolution
//! ([`TRUST_STEP`]); converged when the proposed step is below the tolerances.

use crate::stages::nlsq::{
    NlsqFrame, NlsqOut, NlsqParams, FLAG_WEIGHTED, NLSQ_CONVERGED, NLSQ_MAX_ITER, NLSQ_MOVED, NLSQ_NOT_FINITE,
    NLSQ_NO_PIXELS,
};
use rayon::prelude::*;

/// Number of fitted parameters (eq 2.20).
pub const NP: usize = 6;
/// Packed upper triangle of a 6×6 symmetric matrix.
pub const NT: usize = NP * (NP + 1) / 2;

/// Fit every frame: `frames` holds one row of `params.counts[0]` pixels per setup (the
/// shorter of `setups` and `out` sets the count, as the dispatch size does in the shader).
pub fn nlsq_main(params: &NlsqParams, setups: &[NlsqFrame], frames: &[f32], out: &mut [NlsqOut]) {
    let px = params.counts[0] as usize;
    out.par_iter_mut().zip(setups.par_iter()).enumerate().for_each(|(i, (o, s))| {
        *o = fit_frame(params, s, &frames[i * px..(i + 1) * px]);
    });
}

/// The uniform block in f64.
#[derive(Debug, Clone, Copy)]
pub struct Consts {
    pub width: [[f64; 4]; 2],
    pub spacing: [f64; 2],
    pub delta: [f64; 2],
    pub inv_gain: f64,
    pub var_floor: f64,
    pub bias: f64,
    pub sat: f64,
    pub tol_px: f64,
    pub tol_rel: f64,
    pub max_shift: f64,
    pub lambda0: f64,
    pub chip: usize,
    pub max_iter: u32,
    pub weighted: bool,
}

impl Consts {
    /// Widen the uniform block.
    pub fn new(p: &NlsqParams) -> Consts {
        let w = |q: [f32; 4]| q.map(|v| v as f64);
        Consts {
            width: [w(p.width_x), w(p.width_y)],
            spacing: [p.geom[0] as f64, p.geom[1] as f64],
            delta: [p.geom[2] as f64, p.geom[3] as f64],
            inv_gain: p.noise[0] as f64,
            var_floor: p.noise[1] as f64,
            bias: p.noise[2] as f64,
            sat: p.noise[3] as f64,
            tol_px: p.solver[0] as f64,
            tol_rel: p.solver[1] as f64,
            max_shift: p.solver[2] as f64,
            lambda0: p.solver[3] as f64,
            chip: p.counts[1] as usize,
            max_iter: p.counts[2],
            weighted: p.counts[3] & FLAG_WEIGHTED != 0,
        }
    }
}

/// Eq 3.4 and its slope for family coefficients `q = (a, b, c, x0)` at `x`.
pub fn width_at(q: [f64; 4], x: f64) -> (f64, f64) {
    let d = x - q[3];
    let d2 = d * d;
    ((q[0] * d2 + q[1]) * d2 + q[2], (4.0 * q[0] * d2 + 2.0 * q[1]) * d)
}

/// Per-family quantities that depend on theta only: `(d, sigma, 1/sigma^2, sigma'/sigma)`.
#[derive(Debug, Clone, Copy, Default)]
pub struct Family {
    pub d: f64,
    pub inv_s2: f64,
    pub rel_slope: f64,
}

/// The two families' widths at `theta`.
pub fn families(c: &Consts, f: &NlsqFrame, theta: &[f64; NP]) -> [Family; 2] {
    std::array::from_fn(|i| {
        let d = theta[4 + i];
        let (s, ds) = width_at(c.width[i], f.pos[2 + i] as f64 + d);
        Family { d, inv_s2: 1.0 / (s * s), rel_slope: ds / s }
    })
}

/// Beyond this many sigmas (squared, halved: `e^2 / (2 sigma^2)`) a Gaussian term is taken as 0:
/// `exp(-32) = 1e-14` of the peak, and most pixels then evaluate one family only.
pub const CUTOFF: f64 = 32.0;

/// `exp(-q)` for `q = e^2 / (2 sigma^2)`, 0 beyond [`CUTOFF`].
pub fn gauss(q: f64) -> f64 {
    if q > CUTOFF {
        0.0
    } else {
        (-q).exp()
    }
}

/// Model value and Jacobian row at pixel `k` (eq 2.18, 2.19, 2.23–2.26).
pub fn model_row(c: &Consts, f: &NlsqFrame, fam: &[Family; 2], theta: &[f64; NP], k: usize) -> (f64, [f64; NP]) {
    let mut row = [0.0; NP];
    let mut model = 0.0;
    for i in 0..2 {
        let gap = if k >= c.chip { c.delta[i] } else { 0.0 };
        let t = (k as f64 - f.pos[2 + i] as f64) + gap;
        let e1 = t - fam[i].d;
        let e2 = e1 - c.spacing[i];
        let g1 = gauss(0.5 * e1 * e1 * fam[i].inv_s2);
        let g2 = gauss(0.5 * e2 * e2 * fam[i].inv_s2);
        let dg1 = g1 * e1 * fam[i].inv_s2 * (1.0 + e1 * fam[i].rel_slope);
        let dg2 = g2 * e2 * fam[i].inv_s2 * (1.0 + e2 * fam[i].rel_slope);
        let (t1, t2) = (f.tie[2 * i] as usize, f.tie[2 * i + 1] as usize);
        let (a1, a2) = (theta[t1], theta[t2]);
        model += a1 * g1 + a2 * g2;
        row[t1] += g1;
        row[t2] += g2;
        row[4 + i] = a1 * dg1 + a2 * dg2;
    }
    (model, row)
}

/// Model value only (the trial-cost pass).
pub fn model_value(c: &Consts, f: &NlsqFrame, fam: &[Family; 2], theta: &[f64; NP], k: usize) -> f64 {
    let mut model = 0.0;
    for i in 0..2 {
        let gap = if k >= c.chip { c.delta[i] } else { 0.0 };
        let e1 = (k as f64 - f.pos[2 + i] as f64) + gap - fam[i].d;
        let e2 = e1 - c.spacing[i];
        model += theta[f.tie[2 * i] as usize] * gauss(0.5 * e1 * e1 * fam[i].inv_s2)
            + theta[f.tie[2 * i + 1] as usize] * gauss(0.5 * e2 * e2 * fam[i].inv_s2);
    }
    model
}

/// Inverse-variance weight of a pixel whose model value above background is `model`.
pub fn weight(c: &Consts, f: &NlsqFrame, model: f64) -> f64 {
    if !c.weighted {
        return 1.0;
    }
    let var = (model + f.misc[0] as f64 - c.bias).max(0.0) * c.inv_gain + c.var_floor;
    1.0 / var
}

/// Normal equations at theta: packed `JᵀWJ`, `JᵀWr`, weighted cost, residual sum of squares
/// and pixel count.
#[derive(Debug, Clone, Copy)]
pub struct System {
    pub a: [f64; NT],
    pub g: [f64; NP],
    pub cost: f64,
    pub rss: f64,
    pub n: u32,
}

/// Index of `(i, j)`, `i <= j`, in the packed upper triangle.
pub fn tri(i: usize, j: usize) -> usize {
    i * NP - i * (i + 1) / 2 + j
}

/// Every usable pixel of the frame's windows: not saturated.
fn pixels<'a>(c: &'a Consts, f: &'a NlsqFrame, frame: &'a [f32]) -> impl Iterator<Item = (usize, f64)> + 'a {
    (0..4).flat_map(move |r| (f.lo[r] as usize..f.hi[r] as usize).filter(move |&k| k < frame.len())).filter_map(
        move |k| {
            let y = frame[k] as f64;
            (y < c.sat).then(|| (k, y - f.misc[0] as f64))
        },
    )
}

/// Accumulate the normal equations at `theta` (weights from `theta` too).
pub fn accumulate(c: &Consts, f: &NlsqFrame, frame: &[f32], theta: &[f64; NP]) -> System {
    let fam = families(c, f, theta);
    let mut s = System { a: [0.0; NT], g: [0.0; NP], cost: 0.0, rss: 0.0, n: 0 };
    for (k, y) in pixels(c, f, frame) {
        let (model, row) = model_row(c, f, &fam, theta, k);
        let w = weight(c, f, model);
        let r = y - model;
        s.cost += w * r * r;
        s.rss += r * r;
        s.n += 1;
        for i in 0..NP {
            let wi = w * row[i];
            s.g[i] += wi * r;
            for j in i..NP {
                s.a[tri(i, j)] += wi * row[j];
            }
        }
    }
    s
}

/// Change of the weighted cost from `theta` to `trial`, with the weights of `theta`:
/// `sum w (dm^2 - 2 r dm)`, `r = y - I(theta)`, `dm = I(trial) - I(theta)`. Summing the change
/// itself, not two costs, keeps it resolvable in f32 near the minimum.
pub fn cost_change(c: &Consts, f: &NlsqFrame, frame: &[f32], theta: &[f64; NP], trial: &[f64; NP]) -> f64 {
    let (fw, ft) = (families(c, f, theta), families(c, f, trial));
    let mut change = 0.0;
    for (k, y) in pixels(c, f, frame) {
        let m = model_value(c, f, &fw, theta, k);
        let w = weight(c, f, m);
        let dm = model_value(c, f, &ft, trial, k) - m;
        change += w * dm * (dm - 2.0 * (y - m));
    }
    change
}

/// A trial is accepted when the cost rises by at most this fraction (rounding of the sum).
pub const ACCEPT_REL: f64 = 1e-6;

/// Steps with every position below this \[px\] and every amplitude below this fraction are
/// taken as plain Gauss–Newton steps, without the cost test: their cost change (~1e-1 for
/// 1e-3 px at the bound's curvature) is below what f32 resolves of a cost of ~1e4 with the
/// GPU's `exp`, so the test would reject good steps on rounding and stall the GPU short of the
/// minimum. Near the minimum Gauss–Newton converges quadratically, so this is safe.
pub const TRUST_STEP: f64 = 1e-3;

/// Whether a step is within [`TRUST_STEP`].
pub fn is_trusted(theta: &[f64; NP], step: &[f64; NP]) -> bool {
    step[4].abs() < TRUST_STEP
        && step[5].abs() < TRUST_STEP
        && (0..4).all(|i| step[i].abs() < TRUST_STEP * theta[i].abs().max(1.0))
}

/// The damped step: Jacobi-scale `JᵀWJ` to unit diagonal, add `lambda I`, Cholesky-solve,
/// unscale. `None` when the damped matrix is not positive definite.
pub fn damped_step(a: &[f64; NT], g: &[f64; NP], lambda: f64) -> Option<[f64; NP]> {
    let mut d = [1.0; NP];
    for (i, di) in d.iter_mut().enumerate() {
        let aii = a[tri(i, i)];
        if aii > 0.0 {
            *di = 1.0 / aii.sqrt();
        }
    }
    // Lower-triangular Cholesky factor of the scaled, damped matrix, row-major packed as the
    // upper triangle of its transpose: l[tri(j, i)] = L[i][j] for j <= i.
    let mut l = [0.0; NT];
    for i in 0..NP {
        for j in 0..=i {
            let mut s = if i == j { 1.0 + lambda } else { a[tri(j, i)] * d[i] * d[j] };
            for k in 0..j {
                s -= l[tri(k, i)] * l[tri(k, j)];
            }
            if i == j {
                if !(s > 0.0) {
                    return None;
                }
                l[tri(i, i)] = s.sqrt();
            } else {
                l[tri(j, i)] = s / l[tri(j, j)];
            }
        }
    }
    let mut x = [0.0; NP];
    for i in 0..NP {
        let mut s = g[i] * d[i];
        for k in 0..i {
            s -= l[tri(k, i)] * x[k];
        }
        x[i] = s / l[tri(i, i)];
    }
    for i in (0..NP).rev() {
        let mut s = x[i];
        for k in i + 1..NP {
            s -= l[tri(i, k)] * x[k];
        }
        x[i] = s / l[tri(i, i)];
    }
    Some(std::array::from_fn(|i| x[i] * d[i]))
}

/// Whether a step is below the tolerances: positions by `tol_px`, amplitudes relatively.
pub fn is_small(c: &Consts, theta: &[f64; NP], step: &[f64; NP]) -> bool {
    let pos = step[4].abs() < c.tol_px && step[5].abs() < c.tol_px;
    pos && (0..4).all(|i| step[i].abs() < c.tol_rel * theta[i].abs().max(1.0))
}

/// Fit one frame (one workgroup of the shader).
pub fn fit_frame(p: &NlsqParams, f: &NlsqFrame, frame: &[f32]) -> NlsqOut {
    let c = Consts::new(p);
    let start = [f.amp[0], f.amp[1], f.amp[2], f.amp[3], f.pos[0], f.pos[1]].map(|v| v as f64);
    let mut theta = start;
    let mut sys = accumulate(&c, f, frame, &theta);
    let mut lambda = c.lambda0;
    let mut iterations = 0;
    let mut status = NLSQ_MAX_ITER;
    if sys.n == 0 {
        status = NLSQ_NO_PIXELS;
    }
    while status == NLSQ_MAX_ITER && iterations < c.max_iter {
        iterations += 1;
        let Some(step) = damped_step(&sys.a, &sys.g, lambda) else {
            lambda *= 10.0;
            continue;
        };
        let trial: [f64; NP] = std::array::from_fn(|i| theta[i] + step[i]);
        let small = is_small(&c, &theta, &step);
        let accept = is_trusted(&theta, &step) || cost_change(&c, f, frame, &theta, &trial) <= ACCEPT_REL * sys.cost;
        if accept {
            theta = trial;
            lambda = (lambda * 0.1).max(1e-9);
            if !small {
                sys = accumulate(&c, f, frame, &theta);
            }
        } else {
            lambda *= 10.0;
        }
        if small {
            status = NLSQ_CONVERGED;
        } else if !theta.iter().all(|v| v.is_finite()) {
            status = NLSQ_NOT_FINITE;
        } else if (theta[4] - start[4]).abs() > c.max_shift || (theta[5] - start[5]).abs() > c.max_shift {
            status = NLSQ_MOVED;
        }
    }
    let fin = accumulate(&c, f, frame, &theta);
    let n = fin.n.max(1) as f64;
    NlsqOut {
        amp: f.tie.map(|t| theta[t as usize] as f32),
        pos: [theta[4] as f32, theta[5] as f32, (fin.rss / n).sqrt() as f32, (fin.cost / n) as f32],
        info: [iterations, status, fin.n, 0],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn consts(width: [[f64; 4]; 2], delta: [f64; 2]) -> Consts {
        Consts {
            width,
            spacing: [33.4, 11.13],
            delta,
            inv_gain: 1.0 / 15.0,
            var_floor: 4.1,
            bias: 40.0,
            sat: 4095.0,
            tol_px: 1e-6,
            tol_rel: 1e-6,
            max_shift: 3.0,
            lambda0: 1e-3,
            chip: 128,
            max_iter: 50,
            weighted: true,
        }
    }

    fn frame_setup() -> NlsqFrame {
        NlsqFrame {
            amp: [2000.0, 1900.0, 2100.0, 1800.0],
            pos: [0.3, -0.2, 110.0, 121.0],
            lo: [100, 0, 0, 0],
            hi: [150, 0, 0, 0],
            misc: [70.0, 0.0, 0.0, 0.0],
            tie: [0, 1, 2, 3],
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        // A quartic width model and a chip gap, so every term of the Jacobian is exercised.
        let c = consts([[1.3e-8, 7.24e-5, 0.974, 120.42], [2e-8, -3e-5, 1.2, 90.0]], [0.7, -0.4]);
        let f = frame_setup();
        let theta = [2000.0, 1900.0, 2100.0, 1800.0, 0.3, -0.2];
        let fam = families(&c, &f, &theta);
        for k in [105usize, 110, 112, 120, 126, 128, 131, 133, 143, 145] {
            let (m, row) = model_row(&c, &f, &fam, &theta, k);
            assert!((m - model_value(&c, &f, &fam, &theta, k)).abs() < 1e-9);
            for p in 0..NP {
                let h = if p < 4 { 1e-3 } else { 1e-6 };
                let mut tp = theta;
                let mut tm = theta;
                tp[p] += h;
                tm[p] -= h;
                let vp = model_value(&c, &f, &families(&c, &f, &tp), &tp, k);
                let vm = model_value(&c, &f, &families(&c, &f, &tm), &tm, k);
                let fd = (vp - vm) / (2.0 * h);
                assert!((fd - row[p]).abs() < 1e-5 * (1.0 + fd.abs()), "k {k} param {p}: fd {fd} analytic {}", row[p]);
            }
        }
    }

    #[test]
    fn damped_step_solves_the_normal_equations() {
        // A random SPD matrix: with lambda = 0 the step satisfies A x = g.
        let mut a = [0.0; NT];
        let m: [[f64; NP]; NP] = std::array::from_fn(|i| {
            std::array::from_fn(|j| ((i * 7 + j * 3) % 5) as f64 + if i == j { 9.0 } else { 0.5 })
        });
        for i in 0..NP {
            for j in i..NP {
                a[tri(i, j)] = (0..NP).map(|k| m[k][i] * m[k][j]).sum::<f64>() * 10f64.powi(i as i32);
            }
        }
        let g = [1.0, -2.0, 3.0, 0.5, 7.0, -1.0];
        let x = damped_step(&a, &g, 0.0).unwrap();
        for i in 0..NP {
            let ax: f64 = (0..NP).map(|j| a[tri(i.min(j), i.max(j))] * x[j]).sum();
            assert!((ax - g[i]).abs() < 1e-9 * (1.0 + g[i].abs()), "row {i}: {ax} vs {}", g[i]);
        }
        let mut bad = a;
        bad[tri(0, 1)] = 1e9;
        assert!(damped_step(&bad, &g, 0.0).is_none());
    }

    #[test]
    fn recovers_a_noise_free_model_frame() {
        let c = consts([[1.3e-8, 7.24e-5, 0.974, 120.42], [0.0, 0.0, 1.15, 0.0]], [0.7, 0.7]);
        let truth = [2500.0, 2400.0, 2600.0, 2300.0, 0.37, -0.41];
        let mut f = frame_setup();
        f.lo = [95, 0, 0, 0];
        f.hi = [156, 0, 0, 0];
        let fam = families(&c, &f, &truth);
        let frame: Vec<f32> = (0..256).map(|k| (70.0 + model_value(&c, &f, &fam, &truth, k)) as f32).collect();
        let p = NlsqParams {
            width_x: [1.3e-8, 7.24e-5, 0.974, 120.42],
            width_y: [0.0, 0.0, 1.15, 0.0],
            geom: [33.4, 11.13, 0.7, 0.7],
            noise: [1.0 / 15.0, 4.1, 40.0, 4095.0],
            solver: [1e-7, 1e-7, 3.0, 1e-3],
            counts: [256, 128, 50, FLAG_WEIGHTED],
        };
        let o = fit_frame(&p, &f, &frame);
        assert_eq!(o.status(), NLSQ_CONVERGED, "{o:?}");
        assert!((o.pos[0] as f64 - truth[4]).abs() < 1e-5 && (o.pos[1] as f64 - truth[5]).abs() < 1e-5, "{o:?}");
        assert!(o.pos[2] < 0.01, "residual {o:?}");
        // Saturating the frame at 2000 ADU drops the peak tops but the fit still finds the centres.
        let clipped: Vec<f32> = frame.iter().map(|v| v.min(2000.0)).collect();
        let p2 = NlsqParams { noise: [1.0 / 15.0, 4.1, 40.0, 2000.0], ..p };
        let o2 = fit_frame(&p2, &f, &clipped);
        assert!((o2.pos[0] as f64 - truth[4]).abs() < 1e-4 && o2.info[2] < o.info[2], "{o2:?}");
        // No pixel at all.
        let empty = NlsqFrame { hi: [0; 4], lo: [0; 4], ..f };
        assert_eq!(fit_frame(&p, &empty, &frame).status(), NLSQ_NO_PIXELS);
    }
}
