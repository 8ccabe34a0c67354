// NLSQ fit of the four-Gaussian image model (thesis eq 2.17-2.27) for a batch of frames in f32,
// one workgroup per frame. Mirrors src/cpu/nlsq.rs (the CPU twin, f64) step by step; the host is
// src/gpu/nlsq.rs. Each iteration: every invocation accumulates its share of the pixels' J^T W J,
// J^T W r and cost; a tree reduction in workgroup memory sums them; invocation 0 solves the
// Jacobi-scaled, Levenberg-Marquardt damped 6x6 system by Cholesky; all invocations evaluate the
// cost change of the trial; invocation 0 accepts or rejects. Control decisions live in workgroup memory and are
// read with workgroupUniformLoad, so every barrier is in uniform control flow.

// Keep in sync with NlsqParams in src/gpu/nlsq.rs.
struct NlsqParams {
    // Eq 3.4 (a, b, c, x0) of the x family and of the y family.
    width_x: vec4<f32>,
    width_y: vec4<f32>,
    // (spacing_x, spacing_y, delta_x, delta_y) [px].
    geom: vec4<f32>,
    // (1 / e_per_adu, read + quantisation variance [ADU^2], bias [ADU], saturation level [ADU]).
    noise: vec4<f32>,
    // (tol_px, tol_rel, max_shift_px, lambda0).
    solver: vec4<f32>,
    // (pixels, chip_pixels, max_iter, flags).
    counts: vec4<u32>,
}

// Keep in sync with NlsqFrame in src/gpu/nlsq.rs.
struct NlsqFrame {
    amp: vec4<f32>,
    // (d_x, d_y, ref_x, ref_y).
    pos: vec4<f32>,
    lo: vec4<u32>,
    hi: vec4<u32>,
    // (background, 0, 0, 0).
    misc: vec4<f32>,
    // Peak j's amplitude is parameter tie[j] (a merged peak follows its pair partner).
    tie: vec4<u32>,
}

// Keep in sync with NlsqOut in src/gpu/nlsq.rs.
struct NlsqOut {
    amp: vec4<f32>,
    // (d_x, d_y, residual rms, weighted chi-square per pixel).
    pos: vec4<f32>,
    // (iterations, status, pixels used, 0).
    info: vec4<u32>,
}

// Status codes, in sync with NLSQ_* in src/gpu/nlsq.rs.
const NLSQ_CONVERGED: u32 = 0u;
const NLSQ_MAX_ITER: u32 = 1u;
const NLSQ_MOVED: u32 = 2u;
const NLSQ_NOT_FINITE: u32 = 3u;
const NLSQ_NO_PIXELS: u32 = 4u;
const FLAG_WEIGHTED: u32 = 1u;
// Accept a trial whose cost rises by at most this fraction (ACCEPT_REL in the twin).
const ACCEPT_REL: f32 = 1e-6;
// Steps below this (positions [px], amplitudes relative) skip the cost test (TRUST_STEP in the twin).
const TRUST_STEP: f32 = 1e-3;

const NP: u32 = 6u;
// Partial sums per invocation: 21 packed J^T W J, 6 J^T W r, cost, rss, pixel count.
const NS: u32 = 30u;
const WG: u32 = 32u;

// What the workgroup does next.
const PHASE_SYSTEM: u32 = 0u;
const PHASE_SOLVE: u32 = 1u;
const PHASE_TRIAL: u32 = 2u;
const PHASE_DONE: u32 = 3u;

@group(0) @binding(0) var<uniform> params: NlsqParams;
@group(0) @binding(1) var<storage, read> setups: array<NlsqFrame>;
@group(0) @binding(2) var<storage, read> frames: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<NlsqOut>;

var<workgroup> red: array<f32, 960>; // WG * NS
var<workgroup> theta: array<f32, 6>;
var<workgroup> trial: array<f32, 6>;
var<workgroup> sys: array<f32, 30>;
var<workgroup> phase: u32;
var<workgroup> status: u32;
var<workgroup> iterations: u32;
var<workgroup> small: u32;
var<workgroup> trusted: u32;
var<workgroup> lambda: f32;

// Per-family quantities that depend on theta only (Family in the twin).
struct Family {
    d: f32,
    inv_s2: f32,
    rel_slope: f32,
}

struct Row {
    model: f32,
    j: array<f32, 6>,
}

// exp(-q) for q = e^2 / (2 sigma^2), 0 beyond CUTOFF (gauss in the twin).
const CUTOFF: f32 = 32.0;

fn gauss(q: f32) -> f32 {
    if q > CUTOFF {
        return 0.0;
    }
    return exp(-q);
}

fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn tri(i: u32, j: u32) -> u32 {
    return i * NP - i * (i + 1u) / 2u + j;
}

fn width_coeffs(i: u32) -> vec4<f32> {
    if i == 0u {
        return params.width_x;
    }
    return params.width_y;
}

// Eq 3.4 and its slope at x: (sigma, dsigma/dx).
fn width_at(q: vec4<f32>, x: f32) -> vec2<f32> {
    let d = x - q.w;
    let d2 = d * d;
    return vec2<f32>((q.x * d2 + q.y) * d2 + q.z, (4.0 * q.x * d2 + 2.0 * q.y) * d);
}

fn family(s: NlsqFrame, th: array<f32, 6>, i: u32) -> Family {
    let d = th[4u + i];
    let w = width_at(width_coeffs(i), s.pos[2u + i] + d);
    return Family(d, 1.0 / (w.x * w.x), w.y / w.x);
}

fn model_row(s: NlsqFrame, fx: Family, fy: Family, th: array<f32, 6>, k: u32) -> Row {
    var r: Row;
    r.model = 0.0;
    for (var i = 0u; i < 2u; i++) {
        var fam = fx;
        if i == 1u {
            fam = fy;
        }
        var gap = 0.0;
        if k >= params.counts.y {
            gap = params.geom[2u + i];
        }
        let t = (f32(k) - s.pos[2u + i]) + gap;
        let e1 = t - fam.d;
        let e2 = e1 - params.geom[i];
        let g1 = gauss(0.5 * e1 * e1 * fam.inv_s2);
        let g2 = gauss(0.5 * e2 * e2 * fam.inv_s2);
        let dg1 = g1 * e1 * fam.inv_s2 * (1.0 + e1 * fam.rel_slope);
        let dg2 = g2 * e2 * fam.inv_s2 * (1.0 + e2 * fam.rel_slope);
        let t1 = s.tie[2u * i];
        let t2 = s.tie[2u * i + 1u];
        let a1 = th[t1];
        let a2 = th[t2];
        r.model += a1 * g1 + a2 * g2;
        r.j[t1] += g1;
        r.j[t2] += g2;
        r.j[4u + i] = a1 * dg1 + a2 * dg2;
    }
    return r;
}

fn model_value(s: NlsqFrame, fx: Family, fy: Family, th: array<f32, 6>, k: u32) -> f32 {
    var m = 0.0;
    for (var i = 0u; i < 2u; i++) {
        var fam = fx;
        if i == 1u {
            fam = fy;
        }
        var gap = 0.0;
        if k >= params.counts.y {
            gap = params.geom[2u + i];
        }
        let e1 = (f32(k) - s.pos[2u + i]) + gap - fam.d;
        let e2 = e1 - params.geom[i];
        m += th[s.tie[2u * i]] * gauss(0.5 * e1 * e1 * fam.inv_s2) + th[s.tie[2u * i + 1u]] * gauss(0.5 * e2 * e2 * fam.inv_s2);
    }
    return m;
}

fn weight(s: NlsqFrame, model: f32) -> f32 {
    if (params.counts.w & FLAG_WEIGHTED) == 0u {
        return 1.0;
    }
    let v = max(model + s.misc.x - params.noise.z, 0.0) * params.noise.x + params.noise.y;
    return 1.0 / v;
}

fn load_theta() -> array<f32, 6> {
    var th: array<f32, 6>;
    for (var i = 0u; i < NP; i++) {
        th[i] = theta[i];
    }
    return th;
}

fn load_trial() -> array<f32, 6> {
    var th: array<f32, 6>;
    for (var i = 0u; i < NP; i++) {
        th[i] = trial[i];
    }
    return th;
}

// Sum red[lid * NS + j], j < n, over the workgroup into red[j].
fn reduce(lid: u32, n: u32) {
    for (var stride = WG / 2u; stride > 0u; stride = stride / 2u) {
        workgroupBarrier();
        if lid < stride {
            for (var j = 0u; j < n; j++) {
                red[lid * NS + j] += red[(lid + stride) * NS + j];
            }
        }
    }
    workgroupBarrier();
}

// This invocation's share of the normal equations at theta (accumulate in the twin).
fn accumulate(fi: u32, s: NlsqFrame, lid: u32) {
    let th = load_theta();
    let fx = family(s, th, 0u);
    let fy = family(s, th, 1u);
    var acc: array<f32, 30>;
    for (var j = 0u; j < NS; j++) {
        acc[j] = 0.0;
    }
    let px = params.counts.x;
    for (var r = 0u; r < 4u; r++) {
        let hi = min(s.hi[r], px);
        for (var k = s.lo[r] + lid; k < hi; k += WG) {
            let y0 = frames[fi * px + k];
            if !(y0 < params.noise.w) {
                continue;
            }
            let y = y0 - s.misc.x;
            let row = model_row(s, fx, fy, th, k);
            let w = weight(s, row.model);
            let res = y - row.model;
            for (var i = 0u; i < NP; i++) {
                let wi = w * row.j[i];
                acc[21u + i] += wi * res;
                for (var j = i; j < NP; j++) {
                    acc[tri(i, j)] += wi * row.j[j];
                }
            }
            acc[27] += w * res * res;
            acc[28] += res * res;
            acc[29] += 1.0;
        }
    }
    for (var j = 0u; j < NS; j++) {
        red[lid * NS + j] = acc[j];
    }
}

// This invocation's share of the cost change from theta to trial, weights from theta
// (cost_change in the twin): sum w (dm^2 - 2 r dm), summed as a change to stay resolvable in f32.
fn cost_change(fi: u32, s: NlsqFrame, lid: u32) {
    let th = load_theta();
    let tr = load_trial();
    let wx = family(s, th, 0u);
    let wy = family(s, th, 1u);
    let tx = family(s, tr, 0u);
    let ty = family(s, tr, 1u);
    var change = 0.0;
    let px = params.counts.x;
    for (var r = 0u; r < 4u; r++) {
        let hi = min(s.hi[r], px);
        for (var k = s.lo[r] + lid; k < hi; k += WG) {
            let y0 = frames[fi * px + k];
            if !(y0 < params.noise.w) {
                continue;
            }
            let m = model_value(s, wx, wy, th, k);
            let w = weight(s, m);
            let dm = model_value(s, tx, ty, tr, k) - m;
            change += w * dm * (dm - 2.0 * ((y0 - s.misc.x) - m));
        }
    }
    red[lid * NS] = change;
}

// The damped step into trial (damped_step in the twin); false when not positive definite.
fn solve_step() -> bool {
    var d: array<f32, 6>;
    for (var i = 0u; i < NP; i++) {
        let aii = sys[tri(i, i)];
        d[i] = 1.0;
        if aii > 0.0 {
            d[i] = 1.0 / sqrt(aii);
        }
    }
    var l: array<f32, 21>;
    for (var i = 0u; i < NP; i++) {
        for (var j = 0u; j <= i; j++) {
            var s = sys[tri(j, i)] * d[i] * d[j];
            if i == j {
                s = 1.0 + lambda;
            }
            for (var k = 0u; k < j; k++) {
                s -= l[tri(k, i)] * l[tri(k, j)];
            }
            if i == j {
                if !(s > 0.0) {
                    return false;
                }
                l[tri(i, i)] = sqrt(s);
            } else {
                l[tri(j, i)] = s / l[tri(j, j)];
            }
        }
    }
    var x: array<f32, 6>;
    for (var i = 0u; i < NP; i++) {
        var s = sys[21u + i] * d[i];
        for (var k = 0u; k < i; k++) {
            s -= l[tri(k, i)] * x[k];
        }
        x[i] = s / l[tri(i, i)];
    }
    for (var ii = 0u; ii < NP; ii++) {
        let i = NP - 1u - ii;
        var s = x[i];
        for (var k = i + 1u; k < NP; k++) {
            s -= l[tri(i, k)] * x[k];
        }
        x[i] = s / l[tri(i, i)];
    }
    // is_small and is_trusted in the twin.
    var sm = abs(x[4] * d[4]) < params.solver.x && abs(x[5] * d[5]) < params.solver.x;
    var tr = abs(x[4] * d[4]) < TRUST_STEP && abs(x[5] * d[5]) < TRUST_STEP;
    for (var i = 0u; i < NP; i++) {
        let step = x[i] * d[i];
        trial[i] = theta[i] + step;
        if i < 4u && !(abs(step) < params.solver.y * max(abs(theta[i]), 1.0)) {
            sm = false;
        }
        if i < 4u && !(abs(step) < TRUST_STEP * max(abs(theta[i]), 1.0)) {
            tr = false;
        }
    }
    small = select(0u, 1u, sm);
    trusted = select(0u, 1u, tr);
    return true;
}

@compute @workgroup_size(32)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let fi = wid.x;
    let s = setups[fi];
    if lid == 0u {
        theta = array<f32, 6>(s.amp.x, s.amp.y, s.amp.z, s.amp.w, s.pos.x, s.pos.y);
        lambda = params.solver.w;
        iterations = 0u;
        status = NLSQ_MAX_ITER;
        phase = PHASE_SYSTEM;
    }
    loop {
        let ph = workgroupUniformLoad(&phase);
        if ph == PHASE_DONE {
            break;
        }
        if ph == PHASE_SYSTEM {
            accumulate(fi, s, lid);
            reduce(lid, NS);
            if lid == 0u {
                for (var j = 0u; j < NS; j++) {
                    sys[j] = red[j];
                }
                if iterations == 0u && sys[29] == 0.0 {
                    status = NLSQ_NO_PIXELS;
                }
            }
        }
        if lid == 0u {
            if status != NLSQ_MAX_ITER || iterations >= params.counts.z {
                phase = PHASE_DONE;
            } else {
                iterations += 1u;
                if solve_step() {
                    phase = PHASE_TRIAL;
                } else {
                    lambda *= 10.0;
                    phase = PHASE_SOLVE;
                }
            }
        }
        let ph2 = workgroupUniformLoad(&phase);
        if ph2 == PHASE_TRIAL {
            cost_change(fi, s, lid);
            reduce(lid, 1u);
            if lid == 0u {
                let change = red[0];
                var next = PHASE_SOLVE;
                if trusted != 0u || change <= ACCEPT_REL * sys[27] {
                    for (var i = 0u; i < NP; i++) {
                        theta[i] = trial[i];
                    }
                    lambda = max(lambda * 0.1, 1e-9);
                    if small == 0u {
                        next = PHASE_SYSTEM;
                    }
                } else {
                    lambda *= 10.0;
                }
                var finite = true;
                for (var i = 0u; i < NP; i++) {
                    finite = finite && is_finite(theta[i]);
                }
                if small != 0u {
                    status = NLSQ_CONVERGED;
                } else if !finite {
                    status = NLSQ_NOT_FINITE;
                } else if abs(theta[4] - s.pos.x) > params.solver.z || abs(theta[5] - s.pos.y) > params.solver.z {
                    status = NLSQ_MOVED;
                }
                phase = next;
            }
        }
    }
    // Residual statistics at the final theta.
    accumulate(fi, s, lid);
    reduce(lid, NS);
    if lid == 0u {
        let n = max(red[29], 1.0);
        var o: NlsqOut;
        o.amp = vec4<f32>(theta[s.tie.x], theta[s.tie.y], theta[s.tie.z], theta[s.tie.w]);
        o.pos = vec4<f32>(theta[4], theta[5], sqrt(red[28] / n), red[27] / n);
        o.info = vec4<u32>(iterations, status, u32(red[29]), 0u);
        out[fi] = o;
    }
}
