//! Lanes as invocations: the fast CPU path of the NLSQ stage (eq 2.17–2.27). A block of
//! [`LANES`] frames is fitted in lockstep, one frame per f32 lane of [`F32x8`], as a workgroup
//! runs its invocations: every lane takes the same LM trial, evaluates the same model over its
//! own pixels and solves its own 6×6 system; a lane whose fit has converged or failed is masked
//! out of the decisions (its state no longer changes) while the others go on. f32 throughout,
//! as the WGSL kernel; the scalar f64 twin [`crate::cpu::nlsq`] is the reference this path is
//! held to (`tests/nlsq_lanes.rs`).
//!
//! Same algorithm, step for step, as [`crate::cpu::nlsq::fit_frame`]: the model and Jacobian of
//! eq 2.18–2.26 with the width model's slope, inverse-variance weights from the model at the
//! start of the iteration, Levenberg–Marquardt on the Jacobi-scaled normal equations, the trial
//! accepted on its cost change (summed as a change) or without the test below
//! [`TRUST_STEP`]. What the scalar twin recomputes is kept instead: the model and weight of
//! every pixel at the current parameters are stored, so a trial's pass evaluates only the
//! trial's model, and the same pass builds the trial's normal equations, which the lanes that
//! accept it keep for their next step (one pass over the pixels an iteration, not two; the same
//! bits as a separate pass); after convergence one value-only pass gives the residuals (no
//! further normal equations).
//!
//! SIMD through [`crate::cpu::simd`]: the block fit is compiled for the baseline (two SSE2
//! halves per vector) and for AVX2 + FMA (one register), and the CPU picks at run time; both give
//! the same bits.

use crate::cpu::nlsq::{ACCEPT_REL, CUTOFF, NP, NT, TRUST_STEP};
pub use crate::cpu::simd::LANES;
use crate::cpu::simd::{F32x8, Isa};
use crate::stages::nlsq::{
    NlsqFrame, NlsqOut, NlsqParams, FLAG_WEIGHTED, NLSQ_CONVERGED, NLSQ_MAX_ITER, NLSQ_MOVED, NLSQ_NOT_FINITE,
    NLSQ_NO_PIXELS,
};
use rayon::prelude::*;

type V = F32x8;

/// Packed index of `(i, j)`, `i <= j` (as [`crate::cpu::nlsq::tri`]).
const fn tri(i: usize, j: usize) -> usize {
    i * NP - i * (i + 1) / 2 + j
}

/// The columns of each family in `theta`: its two amplitudes and its position, ascending.
const FAMILY_COLUMNS: [[usize; 3]; 2] = [[0, 1, 4], [2, 3, 5]];

/// One pixel slot of a block: lane `l` holds the `j`-th usable pixel of frame `l`.
#[derive(Debug, Clone, Copy)]
struct Slot {
    /// Chip-1 coordinate relative to each family's reference, `(k - ref_f) + delta_f [chip 2]`.
    t: [[f32; LANES]; 2],
    /// Pixel value less the background [ADU].
    y: [f32; LANES],
    /// 1 for a pixel, 0 for padding (a lane with fewer pixels than the block's longest).
    valid: [f32; LANES],
    /// Model at the current parameters (stored by [`Block::accumulate`]).
    m: V,
    /// Weight at the current parameters (0 on padding).
    w: V,
    /// Model and weight at the last trial (stored by [`Block::trial_pass`]).
    m_trial: V,
    w_trial: V,
}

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

/// Per-lane quantities of one family at the parameters: `d`, `1/sigma^2`, `sigma'/sigma`.
#[derive(Clone, Copy)]
struct Family {
    d: V,
    inv_s2: V,
    rel_slope: V,
}

/// The uniform block and the per-lane setup values a block's passes read.
struct Block<'a> {
    p: &'a NlsqParams,
    /// `ref_f` of each family, per lane.
    refs: [V; 2],
    /// Background per lane [ADU].
    bg: V,
    /// Per peak: 1 where the peak owns its amplitude (`tie[j] == j`), 0 where it takes its pair
    /// partner's (`tie[j] == j ^ 1`, the blended case).
    own: [V; 4],
    slots: &'a mut [Slot],
}

/// `exp(-q)` for `q >= 0`, 0 beyond [`CUTOFF`] (as [`crate::cpu::nlsq::gauss`]). A slot lies in
/// one peak's window, so most of its four Gaussians are beyond the cutoff in every lane: the
/// exponential is skipped then (the result is the same 0 either way).
#[inline(always)]
fn gauss(q: V) -> V {
    let beyond = q.cmp_gt(V::splat(CUTOFF as f32));
    if beyond.all() {
        return V::splat(0.0);
    }
    beyond.blend(V::splat(0.0), (-q).exp())
}

/// Whether both of a family's Gaussians are beyond [`CUTOFF`] in every lane at a slot: its
/// Gaussians are then 0, so its terms of the model (`a g = ±0`, which leave a sum that starts at
/// +0 as it is), its derivatives and its position column (`±0`, a column [`System::add`] skips
/// in every lane) change nothing, and the family is skipped: the same bits, without the work,
/// wherever the amplitudes are finite (an infinite or NaN amplitude, which only an overflowing
/// step could make, would have made `a g` NaN). The other family's peaks lie along the array
/// elsewhere, so a slot in one family's window is usually far from the other's.
#[inline(always)]
fn family_beyond(q1: V, q2: V) -> bool {
    let cut = V::splat(CUTOFF as f32);
    (q1.cmp_gt(cut) & q2.cmp_gt(cut)).all()
}

impl Block<'_> {
    /// Eq 3.4 at `ref_f + d_f` for both families.
    #[inline(always)]
    fn families(&self, theta: &[V; NP]) -> [Family; 2] {
        crate::cpu::simd::array(|i| {
            let q = if i == 0 { self.p.width_x } else { self.p.width_y };
            let d = theta[4 + i];
            let x = self.refs[i] + d - V::splat(q[3]);
            let x2 = x * x;
            let s = (V::splat(q[0]) * x2 + V::splat(q[1])) * x2 + V::splat(q[2]);
            let ds = (V::splat(4.0 * q[0]) * x2 + V::splat(2.0 * q[1])) * x;
            Family { d, inv_s2: V::splat(1.0) / (s * s), rel_slope: ds / s }
        })
    }

    /// Amplitude each peak uses: its own or, when tied, its pair partner's.
    #[inline(always)]
    fn amps(&self, theta: &[V; NP]) -> [V; 4] {
        crate::cpu::simd::array(|j| self.own[j].blend_f(theta[j], theta[j ^ 1]))
    }

    /// What every slot pass of the normal equations reads, at `theta`.
    #[inline(always)]
    fn rows_at(&self, theta: &[V; NP]) -> Rows {
        Rows {
            fam: self.families(theta),
            a: self.amps(theta),
            own: self.own,
            spacing: [V::splat(self.p.geom[0]), V::splat(self.p.geom[1])],
            weighted: self.p.counts[3] & FLAG_WEIGHTED != 0,
            noise: (self.bg, V::splat(self.p.noise[2]), V::splat(self.p.noise[0]), V::splat(self.p.noise[1])),
        }
    }

    /// Normal equations at `theta` (weights from `theta`), storing every slot's model and weight.
    #[inline(always)]
    fn accumulate(&mut self, theta: &[V; NP]) -> System {
        let rows = self.rows_at(theta);
        let mut sys = System::ZERO;
        for s in self.slots.iter_mut() {
            let (model, row, seen) = rows.row(s);
            let w = rows.weight(model, V::from(s.valid));
            (s.m, s.w) = (model, w);
            sys.add(w, V::from(s.y) - model, &row, seen);
        }
        sys
    }

    /// One pass at `trial`: the cost change from the stored parameters, with the stored weights,
    /// `sum w dm (dm - 2 r)` (as [`crate::cpu::nlsq::cost_change`], without re-evaluating the
    /// model at the current parameters), and the trial's normal equations (as
    /// [`Block::accumulate`] at `trial` gives them, bit for bit). The trial's model and weight are
    /// stored beside the current ones, for [`Block::commit`] where it is accepted.
    #[inline(always)]
    fn trial_pass(&mut self, trial: &[V; NP]) -> (V, System) {
        let rows = self.rows_at(trial);
        let mut change = V::splat(0.0);
        let mut sys = System::ZERO;
        for s in self.slots.iter_mut() {
            let (model, row, seen) = rows.row(s);
            let y = V::from(s.y);
            let dm = model - s.m;
            change += s.w * dm * (dm - V::splat(2.0) * (y - s.m));
            let w = rows.weight(model, V::from(s.valid));
            (s.m_trial, s.w_trial) = (model, w);
            sys.add(w, y - model, &row, seen);
        }
        (change, sys)
    }

    /// The lanes of `take` move to the last trial: its stored model and weight become the
    /// current ones.
    #[inline(always)]
    fn commit(&mut self, take: V) {
        for s in self.slots.iter_mut() {
            s.m = take.blend(s.m_trial, s.m);
            s.w = take.blend(s.w_trial, s.w);
        }
    }

    /// Residual sum of squares, weighted cost and pixel count at `theta` (value-only pass).
    #[inline(always)]
    fn residuals(&self, theta: &[V; NP]) -> (V, V, V) {
        let rows = self.rows_at(theta);
        let (mut rss, mut cost, mut n) = (V::splat(0.0), V::splat(0.0), V::splat(0.0));
        for s in self.slots.iter() {
            let (m, valid) = (rows.value(s), V::from(s.valid));
            let r = V::from(s.y) - m;
            rss += valid * r * r;
            cost += rows.weight(m, valid) * r * r;
            n += valid;
        }
        (rss, cost, n)
    }
}

impl System {
    const ZERO: System = System { a: [F32x8::ZERO; NT], g: [F32x8::ZERO; NP], cost: F32x8::ZERO };

    /// One slot's weighted row and residual added. A slot sees one family (rarely both, where
    /// an x and a y peak lie close): the columns of a family it does not see are 0 in every lane
    /// and add exactly 0 (weights are finite), so only the seen families' blocks of `JᵀWJ` and
    /// their cross block are accumulated, each entry from the same products in the same order.
    /// A column of a seen family that is 0 in every lane adds `±0` to a sum that is never `-0`
    /// (it starts at `+0`): the same bits as leaving it out.
    #[inline(always)]
    fn add(&mut self, w: V, r: V, row: &[V; NP], seen: [bool; 2]) {
        self.cost += w * r * r;
        for (f, _) in seen.iter().enumerate().filter(|(_, &s)| s) {
            let cols = FAMILY_COLUMNS[f];
            for (k, &i) in cols.iter().enumerate() {
                let wi = w * row[i];
                self.g[i] += wi * r;
                for &j in &cols[k..] {
                    self.a[tri(i, j)] += wi * row[j];
                }
            }
        }
        if seen[0] && seen[1] {
            for i in FAMILY_COLUMNS[0] {
                for j in FAMILY_COLUMNS[1] {
                    let (lo, hi) = (i.min(j), i.max(j));
                    self.a[tri(lo, hi)] += w * row[lo] * row[hi];
                }
            }
        }
    }

    /// The lanes of `take` from `other`, the rest from `self`.
    #[inline(always)]
    fn blend(&self, take: V, other: &System) -> System {
        System {
            a: crate::cpu::simd::array(|k| take.blend(other.a[k], self.a[k])),
            g: crate::cpu::simd::array(|k| take.blend(other.g[k], self.g[k])),
            cost: take.blend(other.cost, self.cost),
        }
    }
}

/// The per-lane values a slot's row of the normal equations needs at one set of parameters.
struct Rows {
    fam: [Family; 2],
    a: [V; 4],
    own: [V; 4],
    spacing: [V; 2],
    weighted: bool,
    /// Background, bias, inverse gain and variance floor.
    noise: (V, V, V, V),
}

impl Rows {
    /// Model value at one slot (eq 2.18), without the Jacobian row.
    #[inline(always)]
    fn value(&self, s: &Slot) -> V {
        let mut m = V::splat(0.0);
        for i in 0..2 {
            let e1 = V::from(s.t[i]) - self.fam[i].d;
            let e2 = e1 - self.spacing[i];
            let h = V::splat(0.5) * self.fam[i].inv_s2;
            let (q1, q2) = (h * e1 * e1, h * e2 * e2);
            if family_beyond(q1, q2) {
                continue;
            }
            m += self.a[2 * i] * gauss(q1) + self.a[2 * i + 1] * gauss(q2);
        }
        m
    }

    /// Model value and Jacobian row of one slot (eq 2.18–2.26), and which families it sees (not
    /// [`family_beyond`]): the other's columns are 0 in every lane.
    #[inline(always)]
    fn row(&self, s: &Slot) -> (V, [V; NP], [bool; 2]) {
        let t = [V::from(s.t[0]), V::from(s.t[1])];
        let (fam, a, own) = (&self.fam, &self.a, &self.own);
        let mut model = V::splat(0.0);
        let mut g = [V::splat(0.0); 4];
        let mut row = [V::splat(0.0); NP];
        let mut seen = [false; 2];
        for i in 0..2 {
            let e1 = t[i] - fam[i].d;
            let e2 = e1 - self.spacing[i];
            let h = V::splat(0.5) * fam[i].inv_s2;
            let (q1, q2) = (h * e1 * e1, h * e2 * e2);
            if family_beyond(q1, q2) {
                continue;
            }
            seen[i] = true;
            let (g1, g2) = (gauss(q1), gauss(q2));
            let one = V::splat(1.0);
            let dg1 = g1 * e1 * fam[i].inv_s2 * (one + e1 * fam[i].rel_slope);
            let dg2 = g2 * e2 * fam[i].inv_s2 * (one + e2 * fam[i].rel_slope);
            model += a[2 * i] * g1 + a[2 * i + 1] * g2;
            row[4 + i] = a[2 * i] * dg1 + a[2 * i + 1] * dg2;
            g[2 * i] = g1;
            g[2 * i + 1] = g2;
        }
        // Amplitude columns: a peak's Gaussian goes to its own amplitude or, tied, to its
        // partner's (eq 2.23 with the blended peaks' amplitudes tied).
        for j in 0..4 {
            row[j] = own[j] * g[j] + (V::splat(1.0) - own[j ^ 1]) * g[j ^ 1];
        }
        (model, row, seen)
    }

    /// Inverse-variance weight of a model value (1 unweighted), 0 on padding.
    #[inline(always)]
    fn weight(&self, model: V, valid: V) -> V {
        let (bg, bias, inv_gain, floor) = self.noise;
        if self.weighted {
            valid / ((model + bg - bias).max(V::splat(0.0)) * inv_gain + floor)
        } else {
            valid
        }
    }
}

/// Blend of floats by a 0/1 selector (`1 → t`, `0 → f`).
trait BlendF {
    fn blend_f(self, t: V, f: V) -> V;
}

impl BlendF for V {
    #[inline(always)]
    fn blend_f(self, t: V, f: V) -> V {
        self.cmp_gt(V::splat(0.5)).blend(t, f)
    }
}

/// The damped step of every lane (as [`crate::cpu::nlsq::damped_step`]) and the mask of lanes
/// whose damped matrix is positive definite.
#[inline(always)]
fn damped_step(a: &[V; NT], g: &[V; NP], lambda: V) -> ([V; NP], V) {
    let zero = V::splat(0.0);
    let one = V::splat(1.0);
    let d: [V; NP] = crate::cpu::simd::array(|i| {
        let aii = a[tri(i, i)];
        aii.cmp_gt(zero).blend(one / aii.sqrt(), one)
    });
    let mut ok = one.cmp_gt(zero);
    // The factor as a full square, `l[j][i]` for the packed `l[tri(j, i)]`: indices the compiler
    // can bound (no checks in the loops), the same operations in the same order.
    let mut l = [[zero; NP]; NP];
    for i in 0..NP {
        for j in 0..=i {
            let mut s = if i == j { one + lambda } else { a[tri(j, i)] * d[i] * d[j] };
            for k in 0..j {
                s -= l[k][i] * l[k][j];
            }
            if i == j {
                ok &= s.cmp_gt(zero);
                l[i][i] = s.sqrt();
            } else {
                l[j][i] = s / l[j][j];
            }
        }
    }
    let mut x = [zero; NP];
    for i in 0..NP {
        let mut s = g[i] * d[i];
        for k in 0..i {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    for i in (0..NP).rev() {
        let mut s = x[i];
        for k in i + 1..NP {
            s -= l[i][k] * x[k];
        }
        x[i] = s / l[i][i];
    }
    (crate::cpu::simd::array(|i| x[i] * d[i]), ok)
}

/// Lanes whose step is below `tol_pos` [px] in both positions and `tol_rel` relatively in
/// every amplitude (as [`crate::cpu::nlsq::is_small`] and [`crate::cpu::nlsq::is_trusted`]).
#[inline(always)]
fn below(theta: &[V; NP], step: &[V; NP], tol_pos: f32, tol_rel: f32) -> V {
    let mut m = step[4].abs().cmp_lt(V::splat(tol_pos)) & step[5].abs().cmp_lt(V::splat(tol_pos));
    for i in 0..4 {
        m &= step[i].abs().cmp_lt(V::splat(tol_rel) * theta[i].abs().max(V::splat(1.0)));
    }
    m
}

/// Fill the block's slots from up to [`LANES`] setups and frames; returns each lane's pixel count.
#[inline(always)]
fn load_slots(p: &NlsqParams, setups: &[NlsqFrame], frames: &[&[f32]], slots: &mut Vec<Slot>) -> [usize; LANES] {
    let chip = p.counts[1] as usize;
    let sat = p.noise[3];
    let zero = V::splat(0.0);
    // Padding sits far from every peak, so its Gaussians are 0 and it contributes nothing.
    let pad = Slot {
        t: [[1e4; LANES]; 2],
        y: [0.0; LANES],
        valid: [0.0; LANES],
        m: zero,
        w: zero,
        m_trial: zero,
        w_trial: zero,
    };
    let mut count = [0; LANES];
    slots.clear();
    for (l, (f, frame)) in setups.iter().zip(frames).enumerate() {
        let mut j = 0;
        for r in 0..4 {
            for k in f.lo[r] as usize..(f.hi[r] as usize).min(frame.len()) {
                let v = frame[k];
                if !(v < sat) {
                    continue;
                }
                if j == slots.len() {
                    slots.push(pad);
                }
                let s = &mut slots[j];
                for i in 0..2 {
                    let gap = if k >= chip { p.geom[2 + i] } else { 0.0 };
                    s.t[i][l] = (k as f32 - f.pos[2 + i]) + gap;
                }
                s.y[l] = v - f.misc[0];
                s.valid[l] = 1.0;
                j += 1;
            }
        }
        count[l] = j;
    }
    count
}

/// Fit up to [`LANES`] frames in lockstep (`setups[l]` on `frames[l]`), one lane each, on the
/// best instruction set of this CPU.
pub fn fit_block(
    p: &NlsqParams,
    setups: &[NlsqFrame],
    frames: &[&[f32]],
    out: &mut [NlsqOut],
    scratch: &mut LaneScratch,
) {
    fit_block_on(Isa::current(), p, setups, frames, out, scratch)
}

crate::cpu::simd::dispatch! {
    /// [`fit_block`] on a chosen instruction set (the parity tests run each).
    pub fn fit_block_on(p: &NlsqParams, setups: &[NlsqFrame], frames: &[&[f32]], out: &mut [NlsqOut], scratch: &mut LaneScratch) {
        block_fit(p, setups, frames, out, scratch)
    }
}

#[inline(always)]
fn block_fit(p: &NlsqParams, setups: &[NlsqFrame], frames: &[&[f32]], out: &mut [NlsqOut], scratch: &mut LaneScratch) {
    let nl = setups.len().min(frames.len()).min(out.len()).min(LANES);
    let setups = &setups[..nl];
    let n0 = load_slots(p, setups, &frames[..nl], &mut scratch.slots);
    let get = |f: &dyn Fn(&NlsqFrame) -> f32| V::from_fn(|l| setups.get(l).map(f).unwrap_or(0.0));
    let mut blk = Block {
        p,
        refs: [get(&|f| f.pos[2]), get(&|f| f.pos[3])],
        bg: get(&|f| f.misc[0]),
        own: crate::cpu::simd::array(|j| get(&|f| if f.tie[j] as usize == j { 1.0 } else { 0.0 })),
        slots: &mut scratch.slots,
    };
    let start: [V; NP] = crate::cpu::simd::array(|i| get(&|f| if i < 4 { f.amp[i] } else { f.pos[i - 4] }));
    let mut theta = start;
    let mut sys = blk.accumulate(&theta);
    let mut lambda = V::splat(p.solver[3]);
    let max_iter = p.counts[2];
    let mut iterations = [0u32; LANES];
    let mut status = [NLSQ_MAX_ITER; LANES];
    for l in 0..LANES {
        if l >= nl || n0[l] == 0 {
            status[l] = NLSQ_NO_PIXELS;
        }
    }
    let (tol_px, tol_rel, max_shift) = (p.solver[0], p.solver[1], p.solver[2]);
    let ten = V::splat(10.0);
    loop {
        let active: [bool; LANES] = crate::cpu::simd::array(|l| status[l] == NLSQ_MAX_ITER && iterations[l] < max_iter);
        if !active.iter().any(|&a| a) {
            break;
        }
        for l in 0..LANES {
            iterations[l] += active[l] as u32;
        }
        let act = V::mask_from_fn(|l| active[l]);
        let (step, pd) = damped_step(&sys.a, &sys.g, lambda);
        let stepping = act & pd;
        let trial: [V; NP] = crate::cpu::simd::array(|i| theta[i] + step[i]);
        let small = below(&theta, &step, tol_px, tol_rel);
        let trusted = below(&theta, &step, TRUST_STEP as f32, TRUST_STEP as f32);
        let tested = stepping & !trusted;
        // A tested trial's one pass gives its cost change and, for the lanes that take it, the
        // normal equations of the next step; trusted steps alone need the normal equations only.
        let tried = tested.any().then(|| blk.trial_pass(&trial));
        let passes = match &tried {
            Some((change, _)) => change.cmp_le(V::splat(ACCEPT_REL as f32) * sys.cost),
            None => V::splat(0.0).cmp_gt(V::splat(1.0)),
        };
        let accept = stepping & (trusted | passes);
        lambda = accept.blend((lambda * V::splat(0.1)).max(V::splat(1e-9)), act.blend(lambda * ten, lambda));
        for i in 0..NP {
            theta[i] = accept.blend(trial[i], theta[i]);
        }
        if (accept & !small).any() {
            sys = match &tried {
                Some((_, at_trial)) => {
                    blk.commit(accept);
                    sys.blend(accept, at_trial)
                }
                // Lanes that did not move recompute what they had: the pass is shared, the
                // values equal.
                None => blk.accumulate(&theta),
            };
        }
        let (stepping, small) = (stepping.lanes(), small.lanes());
        let finite = theta.iter().fold(V::splat(0.0).cmp_le(V::splat(0.0)), |m, v| m & v.is_finite()).lanes();
        let (d4, d5) = (theta[4].to_array(), theta[5].to_array());
        let (s4, s5) = (start[4].to_array(), start[5].to_array());
        for l in 0..LANES {
            if !stepping[l] {
                continue;
            }
            if small[l] {
                status[l] = NLSQ_CONVERGED;
            } else if !finite[l] {
                status[l] = NLSQ_NOT_FINITE;
            } else if (d4[l] - s4[l]).abs() > max_shift || (d5[l] - s5[l]).abs() > max_shift {
                status[l] = NLSQ_MOVED;
            }
        }
    }
    let (rss, cost, n) = blk.residuals(&theta);
    let (rss, cost, n) = (rss.to_array(), cost.to_array(), n.to_array());
    let th: [[f32; LANES]; NP] = crate::cpu::simd::array(|i| theta[i].to_array());
    for l in 0..nl {
        let nn = n[l].max(1.0);
        out[l] = NlsqOut {
            amp: setups[l].tie.map(|t| th[t as usize][l]),
            pos: [th[4][l], th[5][l], (rss[l] / nn).sqrt(), cost[l] / nn],
            info: [iterations[l], status[l], n[l] as u32, 0],
        };
    }
}

/// Fit every frame (the stage's bindings, as [`crate::cpu::nlsq::nlsq_main`]): blocks of
/// [`LANES`] consecutive setups over rayon.
pub fn nlsq_lanes_main(params: &NlsqParams, setups: &[NlsqFrame], frames: &[f32], out: &mut [NlsqOut]) {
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
