//! Lanes as invocations: the fast CPU path of the profile stage. A block of [`LANES`] frames is
//! fitted in lockstep, one frame per f32 lane, as [`crate::cpu::nlsq_lanes`] does for NLSQ:
//! every lane takes the same LM trial and solves its own 10×10 system; a lane whose fit has
//! converged or failed is masked out of the decisions while the others go on. f32 throughout,
//! with an `erfc` that shares its `exp` with the pdf ([`erfc_pos`]; the shader's needs two);
//! the scalar f64 twin [`crate::cpu::profile`] is the
//! reference this path is held to (`tests/profile_lanes.rs`).
//!
//! Same algorithm, step for step, as [`crate::cpu::profile::fit_frame`] (the bounds, the held
//! parameters, the shape tolerance, the acceptance rule). Two things make it cheap:
//! - the slots of a block are aligned by peak: each usable pixel goes to the bucket of its
//!   nearest fitted peak at the offset from that peak's coarse pixel, so slot `j` sits at
//!   nearly the same place on the profile in every lane, and a peak whose line-spread function
//!   is zero in every lane of a slot (beyond its reach), or an edge term that is a step in every
//!   lane (beyond [`EDGE_CUTOFF`] rms, where f32 no longer tells the two apart), is skipped; the values are those of the full evaluation.
//! - the model and weight of every slot at the current parameters are kept by the
//!   normal-equation pass for the trial's cost change, as the scalar twin's cache.

use crate::cpu::profile::{ACCEPT_REL, NT, SHAPE_TOL, TRUST_STEP};
use crate::cpu::simd::{F32x8, Isa, LANES};
use crate::stages::profile::{
    ProfileFrame, ProfileOut, ProfileParams, FLAG_FREE_SOFTNESS, FLAG_FREE_WIDTH, FLAG_WEIGHTED, MIN_SOFTNESS, NP,
    PROFILE_CONVERGED, PROFILE_MAX_ITER, PROFILE_MOVED, PROFILE_NOT_FINITE, PROFILE_NO_PIXELS,
};
use rayon::prelude::*;
type V = F32x8;

/// Beyond this many softness rms an edge is a step in f32 (the twin's `EDGE_CUTOFF` is 8, for
/// f64): at `u = 5.5` the CDF's tail `Phi(-5.5) = 1.9e-8` is below half an ulp of 1 and the
/// pdf term `x s phi(u)` below half an ulp of `x²`, so the erf branch rounds to the step's
/// closed form; on the low side the dropped value, ~1e-8 s², is far below the rounding of the
/// edge terms it is summed with (up to ~6 px²).
pub const EDGE_CUTOFF: f32 = 5.5;

const fn tri(i: usize, j: usize) -> usize {
    i * NP - i * (i + 1) / 2 + j
}

#[inline(always)]
fn sp(v: f32) -> V {
    V::splat(v)
}

/// `erfc(z) exp(z²)` for `z >= 0`: `t P(t)` with `t = 1 / (1 + 0.3275911 z)` (Abramowitz &
/// Stegun 7.1.26: `erfc` to an absolute error below 1.5e-7 in exact arithmetic).
#[inline(always)]
#[allow(clippy::excessive_precision)] // the coefficients as published
fn erfc_scaled(z: V) -> V {
    let t = sp(1.0) / (sp(1.0) + sp(0.327_591_1) * z);
    sp(1.061_405_429)
        .mul_add(t, sp(-1.453_152_027))
        .mul_add(t, sp(1.421_413_741))
        .mul_add(t, sp(-0.284_496_736))
        .mul_add(t, sp(0.254_829_592))
        * t
}

/// `erfc(z)` for `z >= 0` in lanes (`erfc_scaled` times `exp(-z²)`).
#[inline(always)]
pub fn erfc_pos(z: V) -> V {
    erfc_scaled(z) * (-z * z).exp()
}

/// Standard normal CDF and pdf at `u`, one `exp` for both: [`erfc_scaled`] shares
/// `exp(-z²) = exp(-u²/2)` with the pdf (the shader's Press et al. form, `t exp(p(t) - z²)`,
/// needs an `exp` of its own; its relative accuracy in the far tail is not needed here). Absolute, not relative, error
/// is what the edge terms need: inside [`EDGE_CUTOFF`] a CDF error of 7.5e-8 moves `Psi2` by
/// at most `0.5 (x² + s²) 7.5e-8 < 1.2e-6 s²`, below the rounding of the terms it is summed with.
#[inline(always)]
fn phi(u: V) -> (V, V) {
    let z = u.abs() * sp(std::f32::consts::FRAC_1_SQRT_2);
    let e = (sp(-0.5) * u * u).exp();
    let q = sp(0.5) * erfc_scaled(z) * e;
    let cdf = u.cmp_gt(sp(0.0)).blend(sp(1.0) - q, q);
    (cdf, e * sp(0.398_942_3))
}

/// `(Psi2, Psi1, dPsi2/ds)` at `x` (as [`crate::cpu::profile::edge`]); with `VALUE` only `Psi2`.
#[inline(always)]
fn edge<const VALUE: bool>(x: V, s: V, inv_s: V) -> [V; 3] {
    let zero = sp(0.0);
    let u = x * inv_s;
    let hi = u.cmp_gt(sp(EDGE_CUTOFF));
    let step = hi | u.cmp_lt(sp(-EDGE_CUTOFF));
    let x2s2 = x * x + s * s;
    let far = [hi.blend(sp(0.5) * x2s2, zero), hi.blend(x, zero), hi.blend(s, zero)];
    if step.all() {
        return far;
    }
    let (cdf, pdf) = phi(u);
    let p2 = sp(0.5) * (x2s2 * cdf + x * s * pdf);
    if VALUE {
        return [step.blend(far[0], p2), zero, zero];
    }
    let p1 = x * cdf + s * pdf;
    [step.blend(far[0], p2), step.blend(far[1], p1), step.blend(far[2], s * cdf)]
}

/// Per-family shape at the parameters, per lane.
#[derive(Clone, Copy)]
struct Family {
    d: V,
    w: V,
    s: V,
    inv_s: V,
    inv_w: V,
    /// Half footprint of the line-spread function: zero at and beyond it.
    reach: V,
}

/// The line-spread function `(L, dL/de, dL/dW, dL/ds) / W` (as [`crate::cpu::profile::lsf`]
/// with the heights as fluxes); with `VALUE` only `L / W`. Zero beyond the reach.
#[inline(always)]
fn lsf<const VALUE: bool>(e: V, f: &Family, a: f32, c: f32) -> [V; 4] {
    let (hw, ha, hc) = (sp(0.5) * f.w, sp(0.5 * a), sp(0.5 * c));
    let mut acc = [sp(0.0); 4];
    for (sw, pw) in [(1.0f32, hw), (-1.0, -hw)] {
        for (sa, pa) in [(1.0f32, ha), (-1.0, -ha)] {
            for (sc, pc) in [(1.0f32, hc), (-1.0, -hc)] {
                let sign = sp(sw * sa * sc);
                let t = edge::<VALUE>(e + pw + pa + pc, f.s, f.inv_s);
                acc[0] += sign * t[0];
                if !VALUE {
                    acc[1] += sign * t[1];
                    acc[2] += sign * sp(0.5 * sw) * t[1];
                    acc[3] += sign * t[2];
                }
            }
        }
    }
    let inside = e.abs().cmp_lt(f.reach);
    let norm = f.inv_w * sp(1.0 / (a * c));
    acc.map(|v| inside.blend(v * norm, sp(0.0)))
}

/// One pixel slot of a block: lane `l` holds one usable pixel of frame `l`.
#[derive(Debug, Clone, Copy)]
struct Slot {
    /// `(centre - ref_f) + delta_f [chip 2]` of both families [px].
    t: [[f32; LANES]; 2],
    /// Responsivity of the pixel (the two beside the chip boundary differ).
    resp: [f32; LANES],
    /// Pixel value less the background [ADU].
    y: [f32; LANES],
    /// 1 for a pixel, 0 for padding.
    valid: [f32; LANES],
    /// Model and weight at the current parameters (stored by [`Block::accumulate`]).
    m: V,
    w: V,
}

/// Padding sits far from every peak: its line-spread functions are 0 and it weighs nothing.
const PAD: Slot = Slot {
    t: [[1e4; LANES]; 2],
    resp: [1.0; LANES],
    y: [0.0; LANES],
    valid: [0.0; LANES],
    m: F32x8::ZERO,
    w: F32x8::ZERO,
};

/// Per-thread scratch of the lanes path: the block's pixel slots, reused.
#[derive(Debug, Default)]
pub struct LaneScratch {
    slots: Vec<Slot>,
}

/// Normal equations of every lane: packed `JᵀWJ`, `JᵀWr`, weighted cost.
#[derive(Clone, Copy)]
struct System {
    a: [V; NT],
    g: [V; NP],
    cost: V,
}

/// The uniform block in f32 and the per-lane setup values a block's passes read.
struct Block<'a> {
    p: &'a ProfileParams,
    bg: V,
    /// Per peak: 1 where the peak owns its height (`tie[j] == j`), 0 where it follows its pair
    /// partner's.
    own: [V; 4],
    /// Per family: 1 where the width is fitted (freed and not held by saturation).
    free_w: [V; 2],
    /// The parameters with a non-zero Jacobian column: heights, positions, freed shapes.
    cols: ([usize; NP], usize),
    slots: &'a mut [Slot],
}

impl Block<'_> {
    #[inline(always)]
    fn families(&self, theta: &[V; NP]) -> [Family; 2] {
        let (a, c) = (self.p.aperture[0], [self.p.aperture[1], self.p.aperture[2]]);
        crate::cpu::simd::array(|i| {
            let (w, s) = (theta[6 + i], theta[8 + i]);
            let reach = sp(0.5) * (w + sp(a + c[i])) + sp(EDGE_CUTOFF) * s;
            Family { d: theta[4 + i], w, s, inv_s: sp(1.0) / s, inv_w: sp(1.0) / w, reach }
        })
    }

    /// Height each peak uses: its own or, when tied, its pair partner's.
    #[inline(always)]
    fn amps(&self, theta: &[V; NP]) -> [V; 4] {
        crate::cpu::simd::array(|j| self.own[j].cmp_gt(sp(0.5)).blend(theta[j], theta[j ^ 1]))
    }

    /// The four peaks' `e = t_f - d_f - j S_f` at a slot.
    #[inline(always)]
    fn offsets(&self, fam: &[Family; 2], s: &Slot) -> [V; 4] {
        crate::cpu::simd::array(|p| {
            let (f, j) = (p / 2, p % 2);
            V::from(s.t[f]) - fam[f].d - sp(j as f32 * self.p.geom[f])
        })
    }

    /// The four peaks' line-spread functions at a slot, skipping a peak out of reach in every lane.
    #[inline(always)]
    fn profiles(&self, fam: &[Family; 2], s: &Slot) -> [[V; 4]; 4] {
        let e = self.offsets(fam, s);
        let c = [self.p.aperture[1], self.p.aperture[2]];
        // A loop, not a closure: the closure would be too large to inline into the clone.
        let mut out = [[sp(0.0); 4]; 4];
        for (p, o) in out.iter_mut().enumerate() {
            let f = &fam[p / 2];
            if e[p].abs().cmp_lt(f.reach).any() {
                *o = lsf::<false>(e[p], f, self.p.aperture[0], c[p / 2]);
            }
        }
        out
    }

    /// Model value at a slot (as [`crate::cpu::profile::model_value`]): the value pass of
    /// [`Block::profiles`], summed as it goes.
    #[inline(always)]
    fn model(&self, fam: &[Family; 2], a: &[V; 4], s: &Slot) -> V {
        let e = self.offsets(fam, s);
        let c = [self.p.aperture[1], self.p.aperture[2]];
        let mut m = sp(0.0);
        for p in 0..4 {
            let f = &fam[p / 2];
            if e[p].abs().cmp_lt(f.reach).any() {
                m += a[p] * lsf::<true>(e[p], f, self.p.aperture[0], c[p / 2])[0];
            }
        }
        V::from(s.resp) * m
    }

    /// Inverse-variance weight of a model value (1 unweighted), 0 on padding.
    #[inline(always)]
    fn weight(&self, m: V, valid: V) -> V {
        if self.p.counts[3] & FLAG_WEIGHTED == 0 {
            return valid;
        }
        let var = (m + self.bg - sp(self.p.noise[2])).max(sp(0.0)) * sp(self.p.noise[0]) + sp(self.p.noise[1]);
        valid / var
    }

    /// Model and Jacobian row at a slot (as [`crate::cpu::profile::model_row`]).
    #[inline(always)]
    fn row(&self, fam: &[Family; 2], a: &[V; 4], s: &Slot) -> (V, [V; NP]) {
        let l = self.profiles(fam, s);
        let resp = V::from(s.resp);
        let mut row = [sp(0.0); NP];
        // A peak's profile goes to its own height or, tied, to its partner's.
        for j in 0..4 {
            row[j] = resp * (self.own[j] * l[j][0] + (sp(1.0) - self.own[j ^ 1]) * l[j ^ 1][0]);
        }
        for f in 0..2 {
            let (p, q) = (&l[2 * f], &l[2 * f + 1]);
            let (a1, a2) = (a[2 * f], a[2 * f + 1]);
            row[4 + f] = -resp * (a1 * p[1] + a2 * q[1]);
            // d(L / W)/dW = (dL/dW) / W - L / W² (both already divided by W once).
            let iw = fam[f].inv_w;
            row[6 + f] = self.free_w[f] * resp * (a1 * (p[2] - p[0] * iw) + a2 * (q[2] - q[0] * iw));
            row[8 + f] = resp * (a1 * p[3] + a2 * q[3]);
        }
        let model = resp * (a[0] * l[0][0] + a[1] * l[1][0] + a[2] * l[2][0] + a[3] * l[3][0]);
        (model, row)
    }

    /// Normal equations at `theta` (weights from `theta`), storing every slot's model and weight.
    #[inline(always)]
    fn accumulate(&mut self, theta: &[V; NP]) -> System {
        let fam = self.families(theta);
        let a = self.amps(theta);
        let (cols, nc) = self.cols;
        let mut sys = System { a: [sp(0.0); NT], g: [sp(0.0); NP], cost: sp(0.0) };
        for k in 0..self.slots.len() {
            let s = self.slots[k];
            let (model, row) = self.row(&fam, &a, &s);
            let w = self.weight(model, V::from(s.valid));
            let r = V::from(s.y) - model;
            sys.cost += w * r * r;
            for (ci, &i) in cols[..nc].iter().enumerate() {
                let wi = w * row[i];
                sys.g[i] += wi * r;
                for &j in &cols[ci..nc] {
                    sys.a[tri(i, j)] += wi * row[j];
                }
            }
            self.slots[k].m = model;
            self.slots[k].w = w;
        }
        sys
    }

    /// Cost change from the stored parameters to `trial` with the stored weights (as
    /// [`crate::cpu::profile::cost_change_cached`]).
    #[inline(always)]
    fn cost_change(&self, trial: &[V; NP]) -> V {
        let fam = self.families(trial);
        let a = self.amps(trial);
        let mut change = sp(0.0);
        for s in self.slots.iter() {
            let dm = self.model(&fam, &a, s) - s.m;
            change += s.w * dm * (dm - sp(2.0) * (V::from(s.y) - s.m));
        }
        change
    }

    /// Weighted cost, residual sum of squares and pixel count at `theta` (value-only pass).
    #[inline(always)]
    fn residuals(&self, theta: &[V; NP]) -> (V, V, V) {
        let fam = self.families(theta);
        let a = self.amps(theta);
        let (mut cost, mut rss, mut n) = (sp(0.0), sp(0.0), sp(0.0));
        for s in self.slots.iter() {
            let (m, valid) = (self.model(&fam, &a, s), V::from(s.valid));
            let r = V::from(s.y) - m;
            rss += valid * r * r;
            cost += self.weight(m, valid) * r * r;
            n += valid;
        }
        (cost, rss, n)
    }
}

/// Lower bound of parameter `i` (as [`crate::cpu::profile::lower_bound`]).
#[inline(always)]
fn lower_bound(i: usize) -> f32 {
    match i {
        6 | 7 => 0.1,
        8 | 9 => MIN_SOFTNESS,
        _ => f32::NEG_INFINITY,
    }
}

/// The damped step of every lane with the held parameters dropped (as
/// [`crate::cpu::profile::damped_step`]) and the mask of lanes whose damped matrix is
/// positive definite.
#[inline(always)]
fn damped_step(theta: &[V; NP], a: &[V; NT], g: &[V; NP], lambda: V) -> ([V; NP], V) {
    let (zero, one) = (sp(0.0), sp(1.0));
    let hold: [V; NP] = crate::cpu::simd::array(|i| {
        if i < 6 {
            zero.cmp_gt(one)
        } else {
            theta[i].cmp_le(sp(lower_bound(i))) & g[i].cmp_lt(zero)
        }
    });
    let d: [V; NP] = crate::cpu::simd::array(|i| {
        let aii = a[tri(i, i)];
        aii.cmp_gt(zero).blend(one / aii.sqrt(), one)
    });
    let mut ok = one.cmp_gt(zero);
    let mut l = [zero; NT];
    for i in 0..NP {
        for j in 0..=i {
            let mut s = if i == j { one + lambda } else { (hold[i] | hold[j]).blend(zero, a[tri(j, i)] * d[i] * d[j]) };
            for k in 0..j {
                s -= l[tri(k, i)] * l[tri(k, j)];
            }
            if i == j {
                ok &= s.cmp_gt(zero);
                l[tri(i, i)] = s.sqrt();
            } else {
                l[tri(j, i)] = s / l[tri(j, j)];
            }
        }
    }
    let mut x = [zero; NP];
    for i in 0..NP {
        let mut s = hold[i].blend(zero, g[i] * d[i]);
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
    (crate::cpu::simd::array(|i| x[i] * d[i]), ok)
}

/// Lanes whose every step is below its tolerance (as [`crate::cpu::profile::below`]).
#[inline(always)]
fn below(theta: &[V; NP], step: &[V; NP], tol_px: f32, tol_rel: f32, tol_shape: f32) -> V {
    let mut m = step[4].abs().cmp_lt(sp(tol_px)) & step[5].abs().cmp_lt(sp(tol_px));
    for i in 0..4 {
        m &= step[i].abs().cmp_lt(sp(tol_rel) * theta[i].abs().max(sp(1.0)));
    }
    for s in &step[6..] {
        m &= s.abs().cmp_lt(sp(tol_shape));
    }
    m
}

/// Each lane's pixels in the scalar twin's order: `(k, value)` of the usable window pixels.
#[inline(always)]
fn pixels<'a>(p: &ProfileParams, f: &'a ProfileFrame, frame: &'a [f32]) -> impl Iterator<Item = (usize, f32)> + 'a {
    let sat = p.noise[3];
    (0..4)
        .flat_map(move |r| f.lo[r] as usize..(f.hi[r] as usize).min(frame.len()))
        .filter(move |&k| frame[k] < sat)
        .map(move |k| (k, frame[k]))
}

/// The coarse pixel of each fitted peak of a setup (`None` for a tied peak): where its bucket
/// of slots is centred.
#[inline(always)]
fn peak_pixels(p: &ProfileParams, f: &ProfileFrame) -> [Option<i64>; 4] {
    crate::cpu::simd::array(|q| {
        let fam = q / 2;
        let u = f.pos[2 + fam] + f.pos[fam] + (q % 2) as f32 * p.geom[fam];
        let k = if u >= p.counts[1] as f32 { u - p.geom[2 + fam] } else { u };
        (f.tie[q] as usize == q).then_some(k.round() as i64)
    })
}

/// The bucket and offset of pixel `k`: its nearest fitted peak and the distance to it.
#[inline(always)]
fn bucket(peaks: &[Option<i64>; 4], k: usize) -> (usize, i64) {
    let mut best = (0, i64::MAX);
    for (q, c) in peaks.iter().enumerate() {
        if let Some(c) = c {
            let o = k as i64 - c;
            if o.abs() < best.1.abs() {
                best = (q, o);
            }
        }
    }
    best
}

/// Fill the block's slots: bucket by nearest fitted peak, slot by offset from it, the same
/// offset of a bucket in the same slot of every lane. Returns each lane's pixel count.
#[inline(always)]
fn load_slots(p: &ProfileParams, setups: &[ProfileFrame], frames: &[&[f32]], slots: &mut Vec<Slot>) -> [u32; LANES] {
    let peaks: [[Option<i64>; 4]; LANES] =
        crate::cpu::simd::array(|l| setups.get(l).map(|f| peak_pixels(p, f)).unwrap_or([None; 4]));
    let (mut lo, mut hi) = ([i64::MAX; 4], [i64::MIN; 4]);
    let mut count = [0u32; LANES];
    for (l, (f, frame)) in setups.iter().zip(frames).enumerate() {
        for (k, _) in pixels(p, f, frame) {
            let (q, o) = bucket(&peaks[l], k);
            lo[q] = lo[q].min(o);
            hi[q] = hi[q].max(o);
            count[l] += 1;
        }
    }
    let mut start = [0usize; 4];
    let mut n = 0;
    for q in 0..4 {
        start[q] = n;
        if hi[q] >= lo[q] {
            n += (hi[q] - lo[q] + 1) as usize;
        }
    }
    slots.clear();
    slots.resize(n, PAD);
    let chip = p.counts[1] as usize;
    let (edge_resp, edge_shift) = (p.edge[0], p.edge[1]);
    for (l, (f, frame)) in setups.iter().zip(frames).enumerate() {
        for (k, v) in pixels(p, f, frame) {
            let (q, o) = bucket(&peaks[l], k);
            let s = &mut slots[start[q] + (o - lo[q]) as usize];
            // The active centre and responsivity (as [`crate::cpu::profile::pixel`]).
            let (centre, resp) = if k + 1 == chip {
                (k as f32 - edge_shift, edge_resp)
            } else if k == chip {
                (k as f32 + edge_shift, edge_resp)
            } else {
                (k as f32, 1.0)
            };
            for i in 0..2 {
                let gap = if k >= chip { p.geom[2 + i] } else { 0.0 };
                s.t[i][l] = (centre - f.pos[2 + i]) + gap;
            }
            s.resp[l] = resp;
            s.y[l] = v - f.misc[0];
            s.valid[l] = 1.0;
        }
    }
    count
}

/// Parameter columns that can be non-zero under the flags.
#[inline(always)]
fn columns(p: &ProfileParams) -> ([usize; NP], usize) {
    let flags = p.counts[3];
    let mut cols = [0; NP];
    let mut n = 0;
    for i in 0..NP {
        let on = match i {
            6 | 7 => flags & FLAG_FREE_WIDTH != 0,
            8 | 9 => flags & FLAG_FREE_SOFTNESS != 0,
            _ => true,
        };
        if on {
            cols[n] = i;
            n += 1;
        }
    }
    (cols, n)
}

/// Fit up to [`LANES`] frames in lockstep (`setups[l]` on `frames[l]`), one lane each, on the
/// best instruction set of this CPU.
pub fn fit_block(
    p: &ProfileParams,
    setups: &[ProfileFrame],
    frames: &[&[f32]],
    out: &mut [ProfileOut],
    scratch: &mut LaneScratch,
) {
    fit_block_on(Isa::current(), p, setups, frames, out, scratch)
}

crate::cpu::simd::dispatch! {
    /// [`fit_block`] on a chosen instruction set (the parity tests run each).
    pub fn fit_block_on(p: &ProfileParams, setups: &[ProfileFrame], frames: &[&[f32]], out: &mut [ProfileOut], scratch: &mut LaneScratch) {
        block_fit(p, setups, frames, out, scratch)
    }
}

#[inline(always)]
fn block_fit(
    p: &ProfileParams,
    setups: &[ProfileFrame],
    frames: &[&[f32]],
    out: &mut [ProfileOut],
    scratch: &mut LaneScratch,
) {
    let nl = setups.len().min(frames.len()).min(out.len()).min(LANES);
    let setups = &setups[..nl];
    let n0 = load_slots(p, setups, &frames[..nl], &mut scratch.slots);
    let get = |f: &dyn Fn(&ProfileFrame) -> f32| V::from_fn(|l| setups.get(l).map(f).unwrap_or(0.0));
    let free_width = p.counts[3] & FLAG_FREE_WIDTH != 0;
    let mut blk = Block {
        p,
        bg: get(&|f| f.misc[0]),
        own: crate::cpu::simd::array(|j| get(&|f| if f.tie[j] as usize == j { 1.0 } else { 0.0 })),
        free_w: crate::cpu::simd::array(|i| get(&|f| if free_width && f.misc[1 + i] == 0.0 { 1.0 } else { 0.0 })),
        cols: columns(p),
        slots: &mut scratch.slots,
    };
    // Padding lanes start at a harmless shape (their slots are all padding).
    let start: [V; NP] = crate::cpu::simd::array(|i| match i {
        0..4 => get(&|f| f.amp[i]),
        4 | 5 => get(&|f| f.pos[i - 4]),
        _ => V::from_fn(|l| setups.get(l).map(|f| f.shape[i - 6]).unwrap_or(1.0)),
    });
    let mut theta = start;
    let mut sys = blk.accumulate(&theta);
    let mut lambda = sp(p.solver[3]);
    let max_iter = p.counts[2];
    let mut iterations = [0u32; LANES];
    let mut status: [u32; LANES] =
        crate::cpu::simd::array(|l| if l >= nl || n0[l] == 0 { PROFILE_NO_PIXELS } else { PROFILE_MAX_ITER });
    let (tol_px, tol_rel, max_shift) = (p.solver[0], p.solver[1], p.solver[2]);
    let lb: [V; NP] = crate::cpu::simd::array(|i| sp(lower_bound(i)));
    loop {
        let active: [bool; LANES] =
            crate::cpu::simd::array(|l| status[l] == PROFILE_MAX_ITER && iterations[l] < max_iter);
        if !active.iter().any(|&a| a) {
            break;
        }
        for l in 0..LANES {
            iterations[l] += active[l] as u32;
        }
        let act = V::mask_from_fn(|l| active[l]);
        let (proposed, pd) = damped_step(&theta, &sys.a, &sys.g, lambda);
        let stepping = act & pd;
        let trial: [V; NP] = crate::cpu::simd::array(|i| (theta[i] + proposed[i]).max(lb[i]));
        let step: [V; NP] = crate::cpu::simd::array(|i| trial[i] - theta[i]);
        let small = below(&theta, &step, tol_px, tol_rel, SHAPE_TOL as f32);
        let trusted = below(&theta, &step, TRUST_STEP as f32, TRUST_STEP as f32, TRUST_STEP as f32);
        let tested = stepping & !trusted;
        let passes = if tested.any() {
            blk.cost_change(&trial).cmp_le(sp(ACCEPT_REL as f32) * sys.cost)
        } else {
            sp(0.0).cmp_gt(sp(1.0))
        };
        let accept = stepping & (trusted | passes);
        lambda = accept.blend((lambda * sp(0.1)).max(sp(1e-9)), act.blend(lambda * sp(10.0), lambda));
        for i in 0..NP {
            theta[i] = accept.blend(trial[i], theta[i]);
        }
        // Lanes that did not move recompute what they had: the pass is shared, the values equal.
        if (accept & !small).any() {
            sys = blk.accumulate(&theta);
        }
        let finite = theta.iter().fold(sp(0.0).cmp_ge(sp(0.0)), |m, v| m & v.is_finite()).lanes();
        let (stepping, small) = (stepping.lanes(), small.lanes());
        let (d4, d5) = (theta[4].to_array(), theta[5].to_array());
        let (s4, s5) = (start[4].to_array(), start[5].to_array());
        for l in 0..LANES {
            if !stepping[l] {
                continue;
            }
            if small[l] {
                status[l] = PROFILE_CONVERGED;
            } else if !finite[l] {
                status[l] = PROFILE_NOT_FINITE;
            } else if (d4[l] - s4[l]).abs() > max_shift || (d5[l] - s5[l]).abs() > max_shift {
                status[l] = PROFILE_MOVED;
            }
        }
    }
    let (cost, rss, n) = blk.residuals(&theta);
    let (cost, rss) = (cost.to_array(), rss.to_array());
    let n = n.to_array();
    let th: [[f32; LANES]; NP] = crate::cpu::simd::array(|i| theta[i].to_array());
    for l in 0..nl {
        let nn = n[l].max(1.0);
        out[l] = ProfileOut {
            amp: setups[l].tie.map(|t| th[t as usize][l]),
            pos: [th[4][l], th[5][l], (rss[l] / nn).sqrt(), cost[l] / nn],
            shape: [th[6][l], th[7][l], th[8][l], th[9][l]],
            info: [iterations[l], status[l], n0[l], 0],
        };
    }
}

/// Fit every frame (the stage's bindings, as [`crate::cpu::profile::profile_main`]): blocks
/// of [`LANES`] consecutive setups over rayon.
pub fn profile_lanes_main(params: &ProfileParams, setups: &[ProfileFrame], frames: &[f32], out: &mut [ProfileOut]) {
    let px = params.counts[0] as usize;
    let n = setups.len().min(out.len());
    out[..n].par_chunks_mut(LANES).zip(setups[..n].par_chunks(LANES)).enumerate().for_each_init(
        LaneScratch::default,
        |ws, (b, (o, s))| {
            let rows: [&[f32]; LANES] = crate::cpu::simd::array(|l| {
                let i = b * LANES + l;
                if l < s.len() {
                    &frames[i * px..(i + 1) * px]
                } else {
                    &[]
                }
            });
            fit_block(params, s, &rows[..s.len()], o, ws);
        },
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lanes' erfc against libm's (1 ulp), absolute error: A&S's 1.5e-7 plus the f32
    /// roundings of its evaluation, ten (the Horner steps, `t`, the `exp`) of values below 2
    /// (the polynomial's terms alternate in sign up to 1.5), each at most 2^-23.
    #[test]
    fn erfc_matches_libm() {
        let mut worst = 0.0f64;
        for i in 0..=6000 {
            let z = i as f32 * 1e-3;
            let got = erfc_pos(V::splat(z)).to_array()[0] as f64;
            let want = libm::erfc(z as f64);
            let bound = 1.5e-7 + 10.0 * f32::EPSILON as f64;
            assert!((got - want).abs() <= bound, "z {z}: {got} vs {want}");
            worst = worst.max((got - want).abs() / bound);
        }
        assert!(worst > 0.1, "the bound is not vacuous: worst {worst}");
    }

    /// The lanes' line-spread function against the f64 twin's over the profile and its tails.
    #[test]
    fn lsf_matches_the_twin() {
        let (w, a, c, s) = (3.12f32, 0.874f32, 1.0f32, 0.21f32);
        let f = Family {
            d: sp(0.0),
            w: sp(w),
            s: sp(s),
            inv_s: sp(1.0 / s),
            inv_w: sp(1.0 / w),
            reach: sp(0.5 * (w + a + c) + EDGE_CUTOFF * s),
        };
        for i in -450..=450 {
            let e = i as f32 * 0.01;
            let got = lsf::<false>(sp(e), &f, a, c).map(|v| v.to_array()[0] as f64);
            let want = crate::cpu::profile::lsf(e as f64, w as f64, a as f64, c as f64, s as f64).map(|v| v / w as f64);
            // Eight terms up to 0.5 (x² + s²) ~ 6 px² cancel to L ~ 1: f32 rounding of a few 1e-6.
            for k in 0..4 {
                assert!((got[k] - want[k]).abs() < 2e-5, "e {e} output {k}: {} vs {}", got[k], want[k]);
            }
            let value = lsf::<true>(sp(e), &f, a, c)[0].to_array()[0];
            assert_eq!(value as f64, got[0], "e {e}: the value pass is the full pass's value");
        }
    }
}
