//! CPU twin of `shaders/profile.wgsl`: the profile-matched fit, same bindings in the same order
//! (params, setups, frames, out), same [`ProfileFrame`] / [`ProfileOut`] layouts, written in the
//! shader's shape but in f64 and with an accurate `erfc` (the shader uses a 1.2e-7 rational
//! approximation; the parity test holds the two together).
//!
//! The model: for pixel `k` and family f, `t_f = (k - ref_f) + delta_f [k on chip 2]` and
//! `I(k) = sum_f (a_{f1} L_f(t_f - d_f) + a_{f2} L_f(t_f - d_f - S_f)) / W_f` with the
//! heights `a` as fluxes (ADU × px, the flat top times `W`) and the line-spread function
//! ([`lsf`], flat top 1)
//! `L(e) = (1 / (a c)) sum_{±±±} (±)(±)(±) Psi2(e ± W/2 ± a/2 ± c/2)`,
//! `Psi2(x) = ((x² + s²) Phi(x/s) + x s phi(x/s)) / 2`,
//! the third antiderivative of a Gaussian of rms `s`: the strip box `W` convolved with the two
//! aperture boxes `a` and `c` and the Gaussian. Its derivatives are closed forms of the same
//! terms: `dPsi2/dx = Psi1(x) = x Phi + s phi` and `dPsi2/ds = s Phi(x/s)` (the heat equation).
//! Parameters `theta = [a1..a4, d_x, d_y, W_x, W_y, s_x, s_y]`; the width and softness columns
//! are zero unless their flag frees them. Weights, LM damping and the acceptance rule are
//! NLSQ's ([`crate::cpu::nlsq`]).

use crate::stages::profile::{
    ProfileFrame, ProfileOut, ProfileParams, FLAG_FREE_SOFTNESS, FLAG_FREE_WIDTH, FLAG_WEIGHTED, MIN_SOFTNESS, NP,
    PROFILE_CONVERGED, PROFILE_MAX_ITER, PROFILE_MOVED, PROFILE_NOT_FINITE, PROFILE_NO_PIXELS,
};
use rayon::prelude::*;

/// Packed upper triangle of the 10×10 normal matrix.
pub const NT: usize = NP * (NP + 1) / 2;

/// Beyond this many softness rms an edge is a step (`Phi(8) = 1 - 6e-16`).
pub const EDGE_CUTOFF: f64 = 8.0;

/// Fit every frame: `frames` holds one row of `params.counts[0]` pixels per setup.
pub fn profile_main(params: &ProfileParams, setups: &[ProfileFrame], frames: &[f32], out: &mut [ProfileOut]) {
    let px = params.counts[0] as usize;
    out.par_iter_mut().zip(setups.par_iter()).enumerate().for_each(|(i, (o, s))| {
        *o = fit_frame(params, s, &frames[i * px..(i + 1) * px]);
    });
}

/// The uniform block in f64.
#[derive(Debug, Clone, Copy)]
pub struct Consts {
    /// Active length `a` and the swept heights `c_x, c_y` \[px\].
    pub a: f64,
    pub c: [f64; 2],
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
    pub free_width: bool,
    pub free_softness: bool,
    /// Responsivity and outward shift \[px\] of the two pixels beside the chip boundary.
    pub edge_response: f64,
    pub edge_shift: f64,
}

impl Consts {
    /// Widen the uniform block.
    pub fn new(p: &ProfileParams) -> Consts {
        let f = |v: f32| v as f64;
        Consts {
            a: f(p.aperture[0]),
            c: [f(p.aperture[1]), f(p.aperture[2])],
            spacing: [f(p.geom[0]), f(p.geom[1])],
            delta: [f(p.geom[2]), f(p.geom[3])],
            inv_gain: f(p.noise[0]),
            var_floor: f(p.noise[1]),
            bias: f(p.noise[2]),
            sat: f(p.noise[3]),
            tol_px: f(p.solver[0]),
            tol_rel: f(p.solver[1]),
            max_shift: f(p.solver[2]),
            lambda0: f(p.solver[3]),
            chip: p.counts[1] as usize,
            max_iter: p.counts[2],
            weighted: p.counts[3] & FLAG_WEIGHTED != 0,
            free_width: p.counts[3] & FLAG_FREE_WIDTH != 0,
            free_softness: p.counts[3] & FLAG_FREE_SOFTNESS != 0,
            edge_response: f(p.edge[0]),
            edge_shift: f(p.edge[1]),
        }
    }
}

/// The standard normal CDF.
pub fn phi_cdf(u: f64) -> f64 {
    0.5 * libm::erfc(-u * std::f64::consts::FRAC_1_SQRT_2)
}

/// `Psi2` alone (the value pass of [`edge`]).
pub fn edge_value(x: f64, s: f64) -> f64 {
    let u = x / s;
    if u > EDGE_CUTOFF {
        0.5 * (x * x + s * s)
    } else if u < -EDGE_CUTOFF {
        0.0
    } else {
        let pdf = (-0.5 * u * u).exp() * (0.5 * std::f64::consts::FRAC_2_SQRT_PI * std::f64::consts::FRAC_1_SQRT_2);
        0.5 * ((x * x + s * s) * phi_cdf(u) + x * s * pdf)
    }
}

/// `L(e)` alone (the value pass of [`lsf`]).
pub fn lsf_value(e: f64, w: f64, a: f64, c: f64, s: f64) -> f64 {
    if e.abs() >= 0.5 * (w + a + c) + EDGE_CUTOFF * s {
        return 0.0;
    }
    let (hw, ha, hc) = (0.5 * w, 0.5 * a, 0.5 * c);
    let v = edge_value(e + hw + ha + hc, s) - edge_value(e + hw + ha - hc, s) - edge_value(e + hw - ha + hc, s)
        + edge_value(e + hw - ha - hc, s)
        - edge_value(e - hw + ha + hc, s)
        + edge_value(e - hw + ha - hc, s)
        + edge_value(e - hw - ha + hc, s)
        - edge_value(e - hw - ha - hc, s);
    v / (a * c)
}

/// `(Psi2, Psi1, dPsi2/ds)` at `x` for softness `s` (module docs).
pub fn edge(x: f64, s: f64) -> (f64, f64, f64) {
    let u = x / s;
    if u > EDGE_CUTOFF {
        (0.5 * (x * x + s * s), x, s)
    } else if u < -EDGE_CUTOFF {
        (0.0, 0.0, 0.0)
    } else {
        let cdf = phi_cdf(u);
        let pdf = (-0.5 * u * u).exp() * (0.5 * std::f64::consts::FRAC_2_SQRT_PI * std::f64::consts::FRAC_1_SQRT_2);
        (0.5 * ((x * x + s * s) * cdf + x * s * pdf), x * cdf + s * pdf, s * cdf)
    }
}

/// The line-spread function at `e` and its derivatives `(L, dL/de, dL/dW, dL/ds)` for strip
/// width `w`, active length `a`, swept height `c` and softness `s` (module docs).
pub fn lsf(e: f64, w: f64, a: f64, c: f64, s: f64) -> [f64; 4] {
    let reach = 0.5 * (w + a + c) + EDGE_CUTOFF * s;
    if e.abs() >= reach {
        return [0.0; 4];
    }
    let mut out = [0.0; 4];
    for (sw, pw) in [(1.0, 0.5 * w), (-1.0, -0.5 * w)] {
        for (sa, pa) in [(1.0, 0.5 * a), (-1.0, -0.5 * a)] {
            for (sc, pc) in [(1.0, 0.5 * c), (-1.0, -0.5 * c)] {
                let sign = sw * sa * sc;
                let (p2, p1, ds) = edge(e + pw + pa + pc, s);
                out[0] += sign * p2;
                out[1] += sign * p1;
                out[2] += sign * 0.5 * sw * p1;
                out[3] += sign * ds;
            }
        }
    }
    let norm = 1.0 / (a * c);
    out.map(|v| v * norm)
}

/// Per-family shape at `theta`: `(d, W, s)`.
#[derive(Debug, Clone, Copy)]
pub struct Family {
    pub d: f64,
    pub w: f64,
    pub s: f64,
}

/// The two families' shapes at `theta`.
pub fn families(theta: &[f64; NP]) -> [Family; 2] {
    std::array::from_fn(|i| Family { d: theta[4 + i], w: theta[6 + i], s: theta[8 + i] })
}

/// Pixel `k`'s active centre (in pixels along its chip) and responsivity: the two pixels
/// beside the chip boundary are shifted away from it and respond `edge_response` (the
/// renderer's `pixel_centre`).
pub fn pixel(c: &Consts, k: usize) -> (f64, f64) {
    if k + 1 == c.chip {
        (k as f64 - c.edge_shift, c.edge_response)
    } else if k == c.chip {
        (k as f64 + c.edge_shift, c.edge_response)
    } else {
        (k as f64, 1.0)
    }
}

/// Model value and Jacobian row at pixel `k`; the width and softness columns are zero unless
/// freed.
pub fn model_row(c: &Consts, f: &ProfileFrame, theta: &[f64; NP], k: usize) -> (f64, [f64; NP]) {
    let fam = families(theta);
    let (centre, response) = pixel(c, k);
    let mut row = [0.0; NP];
    let mut model = 0.0;
    for i in 0..2 {
        let gap = if k >= c.chip { c.delta[i] } else { 0.0 };
        let e1 = (centre - f.pos[2 + i] as f64) + gap - fam[i].d;
        let e2 = e1 - c.spacing[i];
        // Heights are fluxes (ADU × px): the profile per unit area is L / W, which keeps
        // flux and width separable when the flat top vanishes (a narrow or blurred peak).
        let inv_w = 1.0 / fam[i].w;
        let l1 = lsf(e1, fam[i].w, c.a, c.c[i], fam[i].s).map(|v| v * inv_w);
        let l2 = lsf(e2, fam[i].w, c.a, c.c[i], fam[i].s).map(|v| v * inv_w);
        let (t1, t2) = (f.tie[2 * i] as usize, f.tie[2 * i + 1] as usize);
        let (a1, a2) = (theta[t1], theta[t2]);
        model += a1 * l1[0] + a2 * l2[0];
        row[t1] += l1[0];
        row[t2] += l2[0];
        row[4 + i] = -(a1 * l1[1] + a2 * l2[1]);
        if c.free_width && f.misc[1 + i] == 0.0 {
            // d(L / W)/dW = (dL/dW) / W - L / W²: both terms are already divided by W once.
            row[6 + i] = a1 * (l1[2] - l1[0] * inv_w) + a2 * (l2[2] - l2[0] * inv_w);
        }
        if c.free_softness {
            row[8 + i] = a1 * l1[3] + a2 * l2[3];
        }
    }
    (response * model, row.map(|v| response * v))
}

/// Model value only (the trial-cost pass), the values of [`model_row`] without derivatives.
pub fn model_value(c: &Consts, f: &ProfileFrame, theta: &[f64; NP], k: usize) -> f64 {
    let fam = families(theta);
    let (centre, response) = pixel(c, k);
    let mut model = 0.0;
    for i in 0..2 {
        let gap = if k >= c.chip { c.delta[i] } else { 0.0 };
        let e1 = (centre - f.pos[2 + i] as f64) + gap - fam[i].d;
        let (w, s) = (fam[i].w, fam[i].s);
        let l1 = lsf_value(e1, w, c.a, c.c[i], s);
        let l2 = lsf_value(e1 - c.spacing[i], w, c.a, c.c[i], s);
        model += (theta[f.tie[2 * i] as usize] * l1 + theta[f.tie[2 * i + 1] as usize] * l2) / w;
    }
    response * model
}

/// Inverse-variance weight of a pixel whose model value above background is `model`.
pub fn weight(c: &Consts, f: &ProfileFrame, model: f64) -> f64 {
    if !c.weighted {
        return 1.0;
    }
    let var = (model + f.misc[0] as f64 - c.bias).max(0.0) * c.inv_gain + c.var_floor;
    1.0 / var
}

/// Index of `(i, j)`, `i <= j`, in the packed upper triangle.
pub fn tri(i: usize, j: usize) -> usize {
    i * NP - i * (i + 1) / 2 + j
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

/// Every usable (unsaturated) pixel of the windows, background subtracted.
fn pixels<'a>(c: &'a Consts, f: &'a ProfileFrame, frame: &'a [f32]) -> impl Iterator<Item = (usize, f64)> + 'a {
    (0..4).flat_map(move |r| f.lo[r] as usize..(f.hi[r] as usize).min(frame.len())).filter_map(move |k| {
        let y = frame[k] as f64;
        (y < c.sat).then(|| (k, y - f.misc[0] as f64))
    })
}

/// Most window pixels whose model values [`ModelCache`] keeps (windows are ~50 pixels).
pub const CACHE_PIXELS: usize = 512;

/// The model values at theta of the usable pixels in `pixels` order, kept by
/// [`accumulate_cached`] for the next trial-cost pass. The shader recomputes them; the values
/// are the same, so the twin computes the same function with a third fewer model passes.
pub struct ModelCache {
    values: [f64; CACHE_PIXELS],
    len: usize,
    complete: bool,
}

impl Default for ModelCache {
    fn default() -> Self {
        ModelCache { values: [0.0; CACHE_PIXELS], len: 0, complete: false }
    }
}

/// Accumulate the normal equations at `theta` (weights from `theta` too).
pub fn accumulate(c: &Consts, f: &ProfileFrame, frame: &[f32], theta: &[f64; NP]) -> System {
    accumulate_cached(c, f, frame, theta, &mut ModelCache::default())
}

/// [`accumulate`], keeping the model values in `cache`.
pub fn accumulate_cached(
    c: &Consts,
    f: &ProfileFrame,
    frame: &[f32],
    theta: &[f64; NP],
    cache: &mut ModelCache,
) -> System {
    let mut s = System { a: [0.0; NT], g: [0.0; NP], cost: 0.0, rss: 0.0, n: 0 };
    cache.len = 0;
    cache.complete = true;
    for (k, y) in pixels(c, f, frame) {
        let (model, row) = model_row(c, f, theta, k);
        if cache.len < CACHE_PIXELS {
            cache.values[cache.len] = model;
            cache.len += 1;
        } else {
            cache.complete = false;
        }
        let w = weight(c, f, model);
        let r = y - model;
        s.cost += w * r * r;
        s.rss += r * r;
        s.n += 1;
        // A pixel sees one or two peaks: only their heights, position, width and softness
        // have non-zero derivatives, so the outer product runs over those (same sums).
        let mut nz = [0usize; NP];
        let mut m = 0;
        for (i, &v) in row.iter().enumerate() {
            if v != 0.0 {
                nz[m] = i;
                m += 1;
            }
        }
        for (p, &i) in nz[..m].iter().enumerate() {
            let wi = w * row[i];
            s.g[i] += wi * r;
            for &j in &nz[p..m] {
                s.a[tri(i, j)] += wi * row[j];
            }
        }
    }
    s
}

/// Change of the weighted cost from `theta` to `trial` with the weights of `theta`, summed as
/// a change (as NLSQ's `cost_change`).
pub fn cost_change(c: &Consts, f: &ProfileFrame, frame: &[f32], theta: &[f64; NP], trial: &[f64; NP]) -> f64 {
    let mut change = 0.0;
    for (k, y) in pixels(c, f, frame) {
        let m = model_value(c, f, theta, k);
        let w = weight(c, f, m);
        let dm = model_value(c, f, trial, k) - m;
        change += w * dm * (dm - 2.0 * (y - m));
    }
    change
}

/// [`cost_change`] with the model at `theta` from `cache` (filled at `theta` by
/// [`accumulate_cached`]).
pub fn cost_change_cached(
    c: &Consts,
    f: &ProfileFrame,
    frame: &[f32],
    theta: &[f64; NP],
    trial: &[f64; NP],
    cache: &ModelCache,
) -> f64 {
    if !cache.complete {
        return cost_change(c, f, frame, theta, trial);
    }
    let mut change = 0.0;
    for ((k, y), &m) in pixels(c, f, frame).zip(&cache.values[..cache.len]) {
        let w = weight(c, f, m);
        let dm = model_value(c, f, trial, k) - m;
        change += w * dm * (dm - 2.0 * (y - m));
    }
    change
}

/// Weighted cost, residual sum of squares and pixel count at `theta` (the values of
/// [`accumulate`] without the normal equations).
pub fn residuals(c: &Consts, f: &ProfileFrame, frame: &[f32], theta: &[f64; NP]) -> (f64, f64, u32) {
    let (mut cost, mut rss, mut n) = (0.0, 0.0, 0);
    for (k, y) in pixels(c, f, frame) {
        let m = model_value(c, f, theta, k);
        let r = y - m;
        cost += weight(c, f, m) * r * r;
        rss += r * r;
        n += 1;
    }
    (cost, rss, n)
}

/// A trial is accepted when the cost rises by at most this fraction (rounding of the sum).
pub const ACCEPT_REL: f64 = 1e-6;

/// Steps below this (pixel-unit parameters \[px\], heights relatively) skip the cost test, as
/// NLSQ's `TRUST_STEP`: f32 cannot resolve their cost change.
pub const TRUST_STEP: f64 = 1e-3;

/// Shape steps (widths, softness) below this count as converged \[px\]. The shape is a
/// nuisance: on peaks that are not flat-topped (a blurred or Gaussian-like peak) `W` and `s`
/// trade along a nearly flat valley (`W²/12 + s²` fixed), where LM creeps by ~1e-3 px a
/// trial while the positions, orthogonal to it by symmetry, have long settled.
pub const SHAPE_TOL: f64 = 1e-2;

/// Whether every step is below its tolerance: heights relative to `tol_rel`, positions
/// `tol_px`, shape `tol_shape` \[px\].
pub fn below(theta: &[f64; NP], step: &[f64; NP], tol_px: f64, tol_rel: f64, tol_shape: f64) -> bool {
    (0..4).all(|i| step[i].abs() < tol_rel * theta[i].abs().max(1.0))
        && (4..6).all(|i| step[i].abs() < tol_px)
        && (6..NP).all(|i| step[i].abs() < tol_shape)
}

/// Lower bounds of the parameters: widths at least 0.1 px, softness at least
/// [`MIN_SOFTNESS`]; heights and positions unbounded.
pub fn lower_bound(i: usize) -> f64 {
    match i {
        6 | 7 => 0.1,
        8 | 9 => MIN_SOFTNESS as f64,
        _ => f64::NEG_INFINITY,
    }
}

/// Whether parameter `i` sits on its lower bound with the gradient pushing it further down:
/// it is held for this step (an active set of one-sided bounds), so that the others take the
/// step the constrained problem wants and the fit can converge on the bound.
pub fn held(theta: &[f64; NP], g: &[f64; NP], i: usize) -> bool {
    theta[i] <= lower_bound(i) && g[i] < 0.0
}

/// The damped step: Jacobi-scale `JᵀWJ` to unit diagonal (a zero diagonal, a held parameter,
/// scales by 1 and gets no step), add `lambda I`, Cholesky-solve, unscale; parameters [`held`]
/// on their bound drop out of the system. `None` when the damped matrix is not positive
/// definite.
pub fn damped_step(theta: &[f64; NP], a: &[f64; NT], g: &[f64; NP], lambda: f64) -> Option<[f64; NP]> {
    let hold: [bool; NP] = std::array::from_fn(|i| held(theta, g, i));
    let mut d = [1.0; NP];
    for (i, di) in d.iter_mut().enumerate() {
        let aii = a[tri(i, i)];
        if aii > 0.0 {
            *di = 1.0 / aii.sqrt();
        }
    }
    let mut l = [0.0; NT];
    for i in 0..NP {
        for j in 0..=i {
            let mut s = if i == j {
                1.0 + lambda
            } else if hold[i] || hold[j] {
                0.0
            } else {
                a[tri(j, i)] * d[i] * d[j]
            };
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
        let mut s = if hold[i] { 0.0 } else { g[i] * d[i] };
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

/// `theta + step`, kept on or above the lower bounds; the step actually taken is
/// `trial - theta` (what the convergence test reads).
pub fn trial_point(theta: &[f64; NP], step: &[f64; NP]) -> [f64; NP] {
    std::array::from_fn(|i| (theta[i] + step[i]).max(lower_bound(i)))
}

/// Fit one frame (one workgroup of the shader).
pub fn fit_frame(p: &ProfileParams, f: &ProfileFrame, frame: &[f32]) -> ProfileOut {
    let c = Consts::new(p);
    let start: [f64; NP] = std::array::from_fn(|i| match i {
        0..4 => f.amp[i] as f64,
        4 | 5 => f.pos[i - 4] as f64,
        _ => f.shape[i - 6] as f64,
    });
    let mut theta = start;
    let mut cache = ModelCache::default();
    let mut sys = accumulate_cached(&c, f, frame, &theta, &mut cache);
    let mut lambda = c.lambda0;
    let mut iterations = 0;
    let mut status = if sys.n == 0 { PROFILE_NO_PIXELS } else { PROFILE_MAX_ITER };
    while status == PROFILE_MAX_ITER && iterations < c.max_iter {
        iterations += 1;
        let Some(proposed) = damped_step(&theta, &sys.a, &sys.g, lambda) else {
            lambda *= 10.0;
            continue;
        };
        let trial = trial_point(&theta, &proposed);
        let step: [f64; NP] = std::array::from_fn(|i| trial[i] - theta[i]);
        let small = below(&theta, &step, c.tol_px, c.tol_rel, SHAPE_TOL);
        let trusted = below(&theta, &step, TRUST_STEP, TRUST_STEP, TRUST_STEP);
        let accept = trusted || cost_change_cached(&c, f, frame, &theta, &trial, &cache) <= ACCEPT_REL * sys.cost;
        if accept {
            theta = trial;
            lambda = (lambda * 0.1).max(1e-9);
            if !small {
                sys = accumulate_cached(&c, f, frame, &theta, &mut cache);
            }
        } else {
            lambda *= 10.0;
        }
        if small {
            status = PROFILE_CONVERGED;
        } else if !theta.iter().all(|v| v.is_finite()) {
            status = PROFILE_NOT_FINITE;
        } else if (theta[4] - start[4]).abs() > c.max_shift || (theta[5] - start[5]).abs() > c.max_shift {
            status = PROFILE_MOVED;
        }
    }
    let (cost, rss, used) = residuals(&c, f, frame, &theta);
    let n = used.max(1) as f64;
    ProfileOut {
        amp: f.tie.map(|t| theta[t as usize] as f32),
        pos: [theta[4] as f32, theta[5] as f32, (rss / n).sqrt() as f32, (cost / n) as f32],
        shape: [theta[6] as f32, theta[7] as f32, theta[8] as f32, theta[9] as f32],
        info: [iterations, status, used, 0],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The line-spread function against a brute-force evaluation: the strip (a box of `w`
    /// smeared by a Gaussian) integrated over a tilted pixel rectangle by a 2-D midpoint rule,
    /// the way the renderer sees it, sharing nothing with the closed form.
    #[test]
    fn lsf_matches_a_brute_force_pixel_integral() {
        let (w, a, c, s) = (3.12, 0.874, 1.0, 0.21);
        let strip = |t: f64| 0.5 * (phi_cdf((t + 0.5 * w) / s) - phi_cdf((t - 0.5 * w) / s)) * 2.0;
        for e in [-3.1, -2.4, -1.7, -0.6, 0.0, 0.35, 1.2, 2.05, 2.6] {
            let n = 400;
            let mut sum = 0.0;
            for i in 0..n {
                let x = -0.5 * a + a * (i as f64 + 0.5) / n as f64;
                for j in 0..n {
                    // The active height sweeps the strip centre by y cot(alpha) = c * (j/n - 1/2).
                    let y = -0.5 * c + c * (j as f64 + 0.5) / n as f64;
                    sum += strip(e + x + y);
                }
            }
            let brute = sum / (n * n) as f64;
            let closed = lsf(e, w, a, c, s)[0];
            assert!((closed - brute).abs() < 1e-6, "e {e}: closed {closed} brute {brute}");
        }
        // The flat top is 1 once the edges are sharp against (W - a - c) / 2 = 0.62 px, and the
        // area is W whatever the softness (energy: the strip's width in pixels).
        assert!((lsf(0.0, w, a, c, 0.05)[0] - 1.0).abs() < 1e-12);
        let area: f64 = (-600..=600).map(|i| lsf(i as f64 * 0.01, w, a, c, s)[0] * 0.01).sum();
        assert!((area - w).abs() < 1e-9, "area {area}");
    }

    #[test]
    fn cached_passes_equal_the_plain_ones() {
        let (cs, f) = (consts(), setup());
        let frame: Vec<f32> = (0..256).map(|k| (70.0 + 50.0 * ((k as f64) * 0.37).sin().abs()) as f32).collect();
        let theta = [6000.0, 5900.0, 6100.0, 5800.0, 0.3, -0.2, 3.1, 3.2, 0.3, 0.25];
        let trial = [6010.0, 5890.0, 6100.0, 5805.0, 0.31, -0.21, 3.1, 3.2, 0.29, 0.26];
        let mut cache = ModelCache::default();
        let a = accumulate_cached(&cs, &f, &frame, &theta, &mut cache);
        let b = accumulate(&cs, &f, &frame, &theta);
        assert_eq!((a.cost, a.rss, a.n), (b.cost, b.rss, b.n));
        // The value pass sums the eight edge terms in another order: equal to rounding.
        let (cost, rss, n) = residuals(&cs, &f, &frame, &theta);
        assert!(n == a.n && (cost / a.cost - 1.0).abs() < 1e-12 && (rss / a.rss - 1.0).abs() < 1e-12);
        let plain = cost_change(&cs, &f, &frame, &theta, &trial);
        let cached = cost_change_cached(&cs, &f, &frame, &theta, &trial, &cache);
        assert!((cached / plain - 1.0).abs() < 1e-9, "{cached} vs {plain}");
    }

    #[test]
    fn value_pass_equals_the_full_pass() {
        let (w, a, c, s) = (3.12, 0.874, 1.0, 0.21);
        for i in -400..=400 {
            let e = i as f64 * 0.01;
            assert!((lsf_value(e, w, a, c, s) - lsf(e, w, a, c, s)[0]).abs() < 1e-14, "e {e}");
        }
        let (cs, f) = (consts(), setup());
        let theta = [6000.0, 5900.0, 6100.0, 5800.0, 0.3, -0.2, 3.1, 3.2, 0.3, 0.25];
        for k in 95..160 {
            let (m, _) = model_row(&cs, &f, &theta, k);
            assert!((m - model_value(&cs, &f, &theta, k)).abs() < 1e-9 * (1.0 + m.abs()), "k {k}");
        }
    }

    #[test]
    fn lsf_derivatives_match_finite_differences() {
        let (w, a, c, s) = (3.12, 0.874, 1.0, 0.21);
        for e in [-2.9, -2.2, -1.5, -0.3, 0.9, 1.95, 2.4] {
            let d = lsf(e, w, a, c, s);
            let h = 1e-6;
            let fd = [
                (lsf(e + h, w, a, c, s)[0] - lsf(e - h, w, a, c, s)[0]) / (2.0 * h),
                (lsf(e, w + h, a, c, s)[0] - lsf(e, w - h, a, c, s)[0]) / (2.0 * h),
                (lsf(e, w, a, c, s + h)[0] - lsf(e, w, a, c, s - h)[0]) / (2.0 * h),
            ];
            for (k, (an, num)) in [d[1], d[2], d[3]].iter().zip(fd).enumerate() {
                assert!((an - num).abs() < 1e-7, "e {e} derivative {k}: analytic {an} fd {num}");
            }
        }
    }

    fn consts() -> Consts {
        Consts {
            a: 0.874,
            c: [1.0, 1.0],
            spacing: [33.4, 11.13],
            delta: [0.7, -0.4],
            inv_gain: 1.0 / 15.0,
            var_floor: 4.1,
            bias: 40.0,
            sat: 4095.0,
            tol_px: 1e-7,
            tol_rel: 1e-7,
            max_shift: 3.0,
            lambda0: 1e-3,
            chip: 128,
            max_iter: 50,
            weighted: true,
            free_width: true,
            free_softness: true,
            edge_response: 0.9,
            edge_shift: 0.05,
        }
    }

    fn setup() -> ProfileFrame {
        ProfileFrame {
            amp: [6000.0, 5900.0, 6100.0, 5800.0],
            pos: [0.3, -0.2, 110.0, 121.0],
            shape: [3.0, 3.2, 0.3, 0.25],
            lo: [100, 0, 0, 0],
            hi: [150, 0, 0, 0],
            misc: [70.0, 0.0, 0.0, 0.0],
            tie: [0, 1, 2, 3],
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let c = consts();
        let f = setup();
        let theta = [6000.0, 5900.0, 6100.0, 5800.0, 0.3, -0.2, 3.1, 3.2, 0.3, 0.25];
        for k in [105usize, 108, 110, 112, 120, 122, 126, 127, 128, 131, 143, 145] {
            let (_, row) = model_row(&c, &f, &theta, k);
            for p in 0..NP {
                let h = if p < 4 { 1e-3 } else { 1e-6 };
                let (mut tp, mut tm) = (theta, theta);
                tp[p] += h;
                tm[p] -= h;
                let fd = (model_value(&c, &f, &tp, k) - model_value(&c, &f, &tm, k)) / (2.0 * h);
                assert!((fd - row[p]).abs() < 1e-4 * (1.0 + fd.abs()), "k {k} param {p}: fd {fd} analytic {}", row[p]);
            }
        }
    }

    fn params(flags: u32) -> ProfileParams {
        ProfileParams {
            aperture: [0.874, 1.0, 1.0, 0.0],
            geom: [33.4, 11.13, 0.7, -0.4],
            noise: [1.0 / 15.0, 4.1, 40.0, 4095.0],
            solver: [1e-7, 1e-7, 3.0, 1e-3],
            counts: [256, 128, 50, flags],
            edge: [0.9, 0.05, 0.0, 0.0],
        }
    }

    #[test]
    fn recovers_a_noise_free_model_frame() {
        let c = consts();
        let truth = [7600.0, 7300.0, 8300.0, 7400.0, 0.37, -0.41, 3.05, 3.2, 0.22, 0.31];
        let mut f = setup();
        f.lo = [95, 0, 0, 0];
        f.hi = [156, 0, 0, 0];
        let frame: Vec<f32> = (0..256).map(|k| (70.0 + model_value(&c, &f, &truth, k)) as f32).collect();
        let o = fit_frame(&params(FLAG_WEIGHTED | FLAG_FREE_WIDTH | FLAG_FREE_SOFTNESS), &f, &frame);
        assert_eq!(o.status(), PROFILE_CONVERGED, "{o:?}");
        assert!((o.pos[0] as f64 - truth[4]).abs() < 1e-5 && (o.pos[1] as f64 - truth[5]).abs() < 1e-5, "{o:?}");
        for i in 0..4 {
            assert!((o.shape[i] as f64 - truth[6 + i]).abs() < 1e-4, "shape {i}: {o:?}");
        }
        assert!(o.pos[2] < 0.01, "residual {o:?}");
        // Held shape: started at the true shape, it stays there exactly and the fit is exact.
        let at_truth = ProfileFrame { shape: [3.05, 3.2, 0.22, 0.31], ..f };
        let held = fit_frame(&params(FLAG_WEIGHTED), &at_truth, &frame);
        assert_eq!(held.shape, at_truth.shape);
        assert!(
            (held.pos[0] as f64 - truth[4]).abs() < 1e-5 && (held.pos[1] as f64 - truth[5]).abs() < 1e-5,
            "{held:?}"
        );
        // Saturation drops the flat tops; the edges still place the strips.
        let clipped: Vec<f32> = frame.iter().map(|v| v.min(2000.0)).collect();
        // (the flat tops are 2300-2600 ADU)
        let mut p = params(FLAG_WEIGHTED | FLAG_FREE_WIDTH | FLAG_FREE_SOFTNESS);
        p.noise[3] = 2000.0;
        let o2 = fit_frame(&p, &f, &clipped);
        assert!((o2.pos[0] as f64 - truth[4]).abs() < 1e-4 && o2.info[2] < o.info[2], "{o2:?}");
        let empty = ProfileFrame { hi: [0; 4], lo: [0; 4], ..f };
        assert_eq!(fit_frame(&p, &empty, &frame).status(), PROFILE_NO_PIXELS);
    }
}
