// Profile-matched fit: every logical peak modelled by the optics' line-spread function (the
// slit's strip, a box of width W, convolved with the pixel's active length a, the swept active
// height c and a Gaussian edge softness s), for a batch of frames in f32, one workgroup per
// frame. Mirrors src/cpu/profile.rs (the CPU twin, f64) step by step; the host is
// src/gpu/profile.rs, the contract src/stages/profile.rs. The iteration is NLSQ's
// (shaders/nlsq.wgsl): shares of J^T W J, J^T W r and cost per invocation, a reduction, the
// damped 10x10 Cholesky solve on invocation 0, the cost change of the trial, accept or reject.
// Mesa's software rasteriser counts every loop back edge of an invocation against one budget
// of 65535 (stages::render::SOFTWARE_LOOP_BUDGET), so the eight edge terms are written out and
// the reduction is split over invocations by component (stages::profile::loop_edges bounds it).

// Keep in sync with ProfileParams in src/stages/profile.rs.
struct ProfileParams {
    // (a, c_x, c_y, 0) [px].
    aperture: vec4<f32>,
    // (spacing_x, spacing_y, delta_x, delta_y) [px].
    geom: vec4<f32>,
    // (1 / e_per_adu, read + quantisation variance [ADU^2], bias [ADU], saturation level [ADU]).
    noise: vec4<f32>,
    // (tol_px, tol_rel, max_shift_px, lambda0).
    solver: vec4<f32>,
    // (pixels, chip_pixels, max_iter, flags).
    counts: vec4<u32>,
    // (response, shift [px], 0, 0) of the two pixels beside the chip boundary.
    edge: vec4<f32>,
}

// Keep in sync with ProfileFrame in src/stages/profile.rs.
struct ProfileFrame {
    amp: vec4<f32>,
    // (d_x, d_y, ref_x, ref_y).
    pos: vec4<f32>,
    // (W_x, W_y, s_x, s_y).
    shape: vec4<f32>,
    lo: vec4<u32>,
    hi: vec4<u32>,
    // (background, hold W_x, hold W_y, 0).
    misc: vec4<f32>,
    tie: vec4<u32>,
}

// Keep in sync with ProfileOut in src/stages/profile.rs.
struct ProfileOut {
    amp: vec4<f32>,
    // (d_x, d_y, residual rms, weighted chi-square per pixel).
    pos: vec4<f32>,
    shape: vec4<f32>,
    // (iterations, status, pixels used, 0).
    info: vec4<u32>,
}

const PROFILE_CONVERGED: u32 = 0u;
const PROFILE_MAX_ITER: u32 = 1u;
const PROFILE_MOVED: u32 = 2u;
const PROFILE_NOT_FINITE: u32 = 3u;
const PROFILE_NO_PIXELS: u32 = 4u;
const FLAG_WEIGHTED: u32 = 1u;
const FLAG_FREE_WIDTH: u32 = 2u;
const FLAG_FREE_SOFTNESS: u32 = 4u;
const MIN_SOFTNESS: f32 = 0.02;
const ACCEPT_REL: f32 = 1e-6;
const TRUST_STEP: f32 = 1e-3;
const EDGE_CUTOFF: f32 = 8.0;

const NP: u32 = 10u;
// Partial sums per invocation: 55 packed J^T W J, 10 J^T W r, cost, rss, pixel count.
const NS: u32 = 68u;
const NT: u32 = 55u;
const WG: u32 = 32u;

const PHASE_SYSTEM: u32 = 0u;
const PHASE_SOLVE: u32 = 1u;
const PHASE_TRIAL: u32 = 2u;
const PHASE_DONE: u32 = 3u;

@group(0) @binding(0) var<uniform> params: ProfileParams;
@group(0) @binding(1) var<storage, read> setups: array<ProfileFrame>;
@group(0) @binding(2) var<storage, read> frames: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<ProfileOut>;

var<workgroup> red: array<f32, 2176>; // WG * NS
var<workgroup> theta: array<f32, 10>;
var<workgroup> trial: array<f32, 10>;
var<workgroup> sys: array<f32, 68>;
var<workgroup> phase: u32;
var<workgroup> status: u32;
var<workgroup> iterations: u32;
var<workgroup> small: u32;
var<workgroup> trusted: u32;
var<workgroup> lambda: f32;

fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn tri(i: u32, j: u32) -> u32 {
    return i * NP - i * (i + 1u) / 2u + j;
}

// erfc(z) for z >= 0 by the Chebyshev-fitted rational form of Press et al. (fractional error
// below 1.2e-7); the twin uses an accurate erfc.
fn erfc_pos(z: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.5 * z);
    let p = -1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 + t * (-0.18628806 + t * (0.27886807
        + t * (-1.13520398 + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277))))))));
    return t * exp(-z * z + p);
}

// Standard normal CDF (phi_cdf in the twin).
fn phi_cdf(u: f32) -> f32 {
    let z = abs(u) * 0.70710678;
    let q = 0.5 * erfc_pos(z);
    return select(q, 1.0 - q, u > 0.0);
}

// (Psi2, Psi1, dPsi2/ds) at x (edge in the twin).
fn edge(x: f32, s: f32) -> vec3<f32> {
    let u = x / s;
    if u > EDGE_CUTOFF {
        return vec3<f32>(0.5 * (x * x + s * s), x, s);
    }
    if u < -EDGE_CUTOFF {
        return vec3<f32>(0.0);
    }
    let cdf = phi_cdf(u);
    let pdf = exp(-0.5 * u * u) * 0.39894228;
    return vec3<f32>(0.5 * ((x * x + s * s) * cdf + x * s * pdf), x * cdf + s * pdf, s * cdf);
}

// One signed edge term into (L, dL/de, dL/dW, dL/ds); sw is the sign of the W/2 offset.
fn term(acc: vec4<f32>, x: f32, s: f32, sign: f32, sw: f32) -> vec4<f32> {
    let t = edge(x, s);
    return acc + sign * vec4<f32>(t.x, t.y, 0.5 * sw * t.y, t.z);
}

// The line-spread function and its derivatives (lsf in the twin), the eight terms written out.
fn lsf(e: f32, w: f32, a: f32, c: f32, s: f32) -> vec4<f32> {
    let reach = 0.5 * (w + a + c) + EDGE_CUTOFF * s;
    if abs(e) >= reach {
        return vec4<f32>(0.0);
    }
    let hw = 0.5 * w;
    let ha = 0.5 * a;
    let hc = 0.5 * c;
    var acc = vec4<f32>(0.0);
    acc = term(acc, e + hw + ha + hc, s, 1.0, 1.0);
    acc = term(acc, e + hw + ha - hc, s, -1.0, 1.0);
    acc = term(acc, e + hw - ha + hc, s, -1.0, 1.0);
    acc = term(acc, e + hw - ha - hc, s, 1.0, 1.0);
    acc = term(acc, e - hw + ha + hc, s, -1.0, -1.0);
    acc = term(acc, e - hw + ha - hc, s, 1.0, -1.0);
    acc = term(acc, e - hw - ha + hc, s, 1.0, -1.0);
    acc = term(acc, e - hw - ha - hc, s, -1.0, -1.0);
    return acc / (a * c);
}

struct Row {
    model: f32,
    j: array<f32, 10>,
}

// Model value and Jacobian row at pixel k (model_row in the twin); the two families written out.
fn model_row(s: ProfileFrame, th: array<f32, 10>, k: u32) -> Row {
    var r: Row;
    r.model = 0.0;
    let on2 = k >= params.counts.y;
    let flags = params.counts.w;
    // The pixel's active centre and responsivity (pixel in the twin).
    var centre = f32(k);
    var response = 1.0;
    if k + 1u == params.counts.y {
        centre -= params.edge.y;
        response = params.edge.x;
    } else if k == params.counts.y {
        centre += params.edge.y;
        response = params.edge.x;
    }
    // Heights are fluxes: the profile per unit area is L / W (model_row in the twin).
    // x family.
    let ex = (centre - s.pos.z) + select(0.0, params.geom.z, on2) - th[4];
    let iwx = 1.0 / th[6];
    let lx1 = lsf(ex, th[6], params.aperture.x, params.aperture.y, th[8]) * iwx;
    let lx2 = lsf(ex - params.geom.x, th[6], params.aperture.x, params.aperture.y, th[8]) * iwx;
    let ax1 = th[s.tie.x];
    let ax2 = th[s.tie.y];
    r.model += ax1 * lx1.x + ax2 * lx2.x;
    r.j[s.tie.x] += lx1.x;
    r.j[s.tie.y] += lx2.x;
    r.j[4] = -(ax1 * lx1.y + ax2 * lx2.y);
    // y family.
    let ey = (centre - s.pos.w) + select(0.0, params.geom.w, on2) - th[5];
    let iwy = 1.0 / th[7];
    let ly1 = lsf(ey, th[7], params.aperture.x, params.aperture.z, th[9]) * iwy;
    let ly2 = lsf(ey - params.geom.y, th[7], params.aperture.x, params.aperture.z, th[9]) * iwy;
    let ay1 = th[s.tie.z];
    let ay2 = th[s.tie.w];
    r.model += ay1 * ly1.x + ay2 * ly2.x;
    r.j[s.tie.z] += ly1.x;
    r.j[s.tie.w] += ly2.x;
    r.j[5] = -(ay1 * ly1.y + ay2 * ly2.y);
    if (flags & FLAG_FREE_WIDTH) != 0u {
        if s.misc.y == 0.0 {
            r.j[6] = ax1 * (lx1.z - lx1.x * iwx) + ax2 * (lx2.z - lx2.x * iwx);
        }
        if s.misc.z == 0.0 {
            r.j[7] = ay1 * (ly1.z - ly1.x * iwy) + ay2 * (ly2.z - ly2.x * iwy);
        }
    }
    if (flags & FLAG_FREE_SOFTNESS) != 0u {
        r.j[8] = ax1 * lx1.w + ax2 * lx2.w;
        r.j[9] = ay1 * ly1.w + ay2 * ly2.w;
    }
    r.model *= response;
    for (var i = 0u; i < NP; i++) {
        r.j[i] *= response;
    }
    return r;
}

fn weight(s: ProfileFrame, model: f32) -> f32 {
    if (params.counts.w & FLAG_WEIGHTED) == 0u {
        return 1.0;
    }
    let v = max(model + s.misc.x - params.noise.z, 0.0) * params.noise.x + params.noise.y;
    return 1.0 / v;
}

fn load_theta() -> array<f32, 10> {
    var th: array<f32, 10>;
    for (var i = 0u; i < NP; i++) {
        th[i] = theta[i];
    }
    return th;
}

fn load_trial() -> array<f32, 10> {
    var th: array<f32, 10>;
    for (var i = 0u; i < NP; i++) {
        th[i] = trial[i];
    }
    return th;
}

// Sum red[i * NS + j] over the invocations i into sys[j] for j < n, each invocation summing
// the components j = lid, lid + WG, ...: few loop edges per invocation.
fn reduce_into_sys(lid: u32, n: u32) {
    workgroupBarrier();
    for (var j = lid; j < n; j += WG) {
        var acc = 0.0;
        for (var i = 0u; i < WG; i++) {
            acc += red[i * NS + j];
        }
        sys[j] = acc;
    }
    workgroupBarrier();
}

// This invocation's share of the normal equations at theta (accumulate in the twin).
fn accumulate(fi: u32, s: ProfileFrame, lid: u32) {
    let th = load_theta();
    var acc: array<f32, 68>;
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
            let row = model_row(s, th, k);
            let w = weight(s, row.model);
            let res = (y0 - s.misc.x) - row.model;
            for (var i = 0u; i < NP; i++) {
                let wi = w * row.j[i];
                acc[NT + i] += wi * res;
                for (var j = i; j < NP; j++) {
                    acc[tri(i, j)] += wi * row.j[j];
                }
            }
            acc[65] += w * res * res;
            acc[66] += res * res;
            acc[67] += 1.0;
        }
    }
    for (var j = 0u; j < NS; j++) {
        red[lid * NS + j] = acc[j];
    }
}

// This invocation's share of the cost change from theta to trial, weights from theta
// (cost_change in the twin).
fn cost_change(fi: u32, s: ProfileFrame, lid: u32) -> f32 {
    let th = load_theta();
    let tr = load_trial();
    var change = 0.0;
    let px = params.counts.x;
    for (var r = 0u; r < 4u; r++) {
        let hi = min(s.hi[r], px);
        for (var k = s.lo[r] + lid; k < hi; k += WG) {
            let y0 = frames[fi * px + k];
            if !(y0 < params.noise.w) {
                continue;
            }
            let m = model_row(s, th, k).model;
            let w = weight(s, m);
            let dm = model_row(s, tr, k).model - m;
            change += w * dm * (dm - 2.0 * ((y0 - s.misc.x) - m));
        }
    }
    return change;
}

// Shape steps below this count as converged [px] (SHAPE_TOL in the twin).
const SHAPE_TOL: f32 = 1e-2;

// Whether every step is below its tolerance: heights relative to tol_rel, positions tol_px,
// shape tol_shape (below in the twin).
fn below(x: array<f32, 10>, tol_px: f32, tol_rel: f32, tol_shape: f32) -> bool {
    var ok = true;
    for (var i = 0u; i < NP; i++) {
        if i < 4u {
            ok = ok && abs(x[i]) < tol_rel * max(abs(theta[i]), 1.0);
        } else if i < 6u {
            ok = ok && abs(x[i]) < tol_px;
        } else {
            ok = ok && abs(x[i]) < tol_shape;
        }
    }
    return ok;
}

// Lower bound of parameter i (lower_bound in the twin): widths 0.1 px, softness MIN_SOFTNESS.
fn lower_bound(i: u32) -> f32 {
    if i == 6u || i == 7u {
        return 0.1;
    }
    if i == 8u || i == 9u {
        return MIN_SOFTNESS;
    }
    return -3.0e38;
}

// The damped step into trial (damped_step and trial_point in the twin), a parameter on its
// bound with the gradient pushing it down held out of the system; false when not positive
// definite.
fn solve_step() -> bool {
    var hold: array<bool, 10>;
    for (var i = 0u; i < NP; i++) {
        hold[i] = theta[i] <= lower_bound(i) && sys[NT + i] < 0.0;
    }
    var d: array<f32, 10>;
    for (var i = 0u; i < NP; i++) {
        let aii = sys[tri(i, i)];
        d[i] = 1.0;
        if aii > 0.0 {
            d[i] = 1.0 / sqrt(aii);
        }
    }
    var l: array<f32, 55>;
    for (var i = 0u; i < NP; i++) {
        for (var j = 0u; j <= i; j++) {
            var s = sys[tri(j, i)] * d[i] * d[j];
            if hold[i] || hold[j] {
                s = 0.0;
            }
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
    var x: array<f32, 10>;
    for (var i = 0u; i < NP; i++) {
        var s = select(sys[NT + i] * d[i], 0.0, hold[i]);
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
    // The step actually taken, trial - theta, is what the convergence tests read.
    for (var i = 0u; i < NP; i++) {
        let v = max(theta[i] + x[i] * d[i], lower_bound(i));
        trial[i] = v;
        x[i] = v - theta[i];
    }
    small = select(0u, 1u, below(x, params.solver.x, params.solver.y, SHAPE_TOL));
    trusted = select(0u, 1u, below(x, TRUST_STEP, TRUST_STEP, TRUST_STEP));
    return true;
}

@compute @workgroup_size(32)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let fi = wid.x;
    let s = setups[fi];
    if lid == 0u {
        theta = array<f32, 10>(s.amp.x, s.amp.y, s.amp.z, s.amp.w, s.pos.x, s.pos.y, s.shape.x, s.shape.y, s.shape.z, s.shape.w);
        lambda = params.solver.w;
        iterations = 0u;
        status = PROFILE_MAX_ITER;
        phase = PHASE_SYSTEM;
    }
    loop {
        let ph = workgroupUniformLoad(&phase);
        if ph == PHASE_DONE {
            break;
        }
        if ph == PHASE_SYSTEM {
            accumulate(fi, s, lid);
            reduce_into_sys(lid, NS);
            if lid == 0u && iterations == 0u && sys[67] == 0.0 {
                status = PROFILE_NO_PIXELS;
            }
        }
        if lid == 0u {
            if status != PROFILE_MAX_ITER || iterations >= params.counts.z {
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
            red[lid * NS] = cost_change(fi, s, lid);
            workgroupBarrier();
            if lid == 0u {
                var change = 0.0;
                for (var i = 0u; i < WG; i++) {
                    change += red[i * NS];
                }
                var next = PHASE_SOLVE;
                if trusted != 0u || change <= ACCEPT_REL * sys[65] {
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
                    status = PROFILE_CONVERGED;
                } else if !finite {
                    status = PROFILE_NOT_FINITE;
                } else if abs(theta[4] - s.pos.x) > params.solver.z || abs(theta[5] - s.pos.y) > params.solver.z {
                    status = PROFILE_MOVED;
                }
                phase = next;
            }
            workgroupBarrier();
        }
    }
    // Residual statistics at the final theta.
    accumulate(fi, s, lid);
    reduce_into_sys(lid, NS);
    if lid == 0u {
        let n = max(sys[67], 1.0);
        var o: ProfileOut;
        o.amp = vec4<f32>(theta[s.tie.x], theta[s.tie.y], theta[s.tie.z], theta[s.tie.w]);
        o.pos = vec4<f32>(theta[4], theta[5], sqrt(sys[66] / n), sys[65] / n);
        o.shape = vec4<f32>(theta[6], theta[7], theta[8], theta[9]);
        o.info = vec4<u32>(iterations, status, u32(sys[67]), 0u);
        out[fi] = o;
    }
}
