// Image-domain normal equations (contract: src/stages/image_normal.rs; CPU twin:
// src/cpu/image_normal.rs, same order of operations). One workgroup per frame: every
// invocation computes the frame's photometry (gain and offset in closed form), invocations
// k < P the projection coefficients of derivative frame k, then each invocation owns output
// entries (J^T J, J^T r, r^T r) and sums each over the pixels in one sequential pass.

// Keep in sync with ImageNormalParams: (pixels, params, 0, 0).
struct ImageNormalParams {
    counts: vec4<u32>,
}

// Keep in sync with ImageNormalFrame: (FRAME_USED or 0, 0, 0, 0).
struct ImageNormalFrame {
    flags: vec4<u32>,
}

// Keep in sync with ImageNormalOut.
struct ImageNormalOut {
    jtj: array<array<f32, 16>, 16>,
    jtr: array<f32, 16>,
    misc: vec4<f32>,
}

const MAX_PARAMS: u32 = 16u;
const ROWS_BEFORE_DERIVATIVES: u32 = 3u;
const FRAME_USED: u32 = 1u;
const WORKGROUP_SIZE: u32 = 64u;

@group(0) @binding(0) var<uniform> params: ImageNormalParams;
@group(0) @binding(1) var<storage, read> frames: array<ImageNormalFrame>;
@group(0) @binding(2) var<storage, read> rows: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<ImageNormalOut>;

var<workgroup> coef_q: array<f32, 16>;
var<workgroup> coef_1: array<f32, 16>;

// Row `k` of frame `f`, pixel `m`.
fn at(f: u32, k: u32, m: u32) -> f32 {
    let px = params.counts.x;
    let len = (ROWS_BEFORE_DERIVATIVES + params.counts.y) * px;
    return rows[f * len + k * px + m];
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let f = wg.x;
    let px = params.counts.x;
    let np = min(params.counts.y, MAX_PARAMS);
    // Passes 1 and 2: weighted means, then centred sums (see the twin's `photometry`).
    var sw = 0.0;
    var sp = 0.0;
    var so = 0.0;
    for (var m = 0u; m < px; m++) {
        let w = at(f, 1u, m);
        let w2 = w * w;
        sw += w2;
        sp += w2 * at(f, 2u, m);
        so += w2 * at(f, 0u, m);
    }
    let inv = select(0.0, 1.0 / sw, sw > 0.0);
    let pbar = sp * inv;
    let obar = so * inv;
    var spp = 0.0;
    var spo = 0.0;
    var sq = 0.0;
    for (var m = 0u; m < px; m++) {
        let w = at(f, 1u, m);
        let w2 = w * w;
        let p = at(f, 2u, m);
        let q = p - pbar;
        spp += w2 * q * q;
        spo += w2 * q * (at(f, 0u, m) - obar);
        sq += w2 * p * p;
    }
    let flat = !(spp > 1e-10 * sq);
    let a = select(spo / spp, 0.0, flat);
    let b = obar - a * pbar;
    // Pass 3: invocation k's projection coefficients of d_k on (p - p̄) and on 1.
    if (t < np) {
        var sdq = 0.0;
        var sd = 0.0;
        for (var m = 0u; m < px; m++) {
            let w = at(f, 1u, m);
            let w2 = w * w;
            let d = at(f, ROWS_BEFORE_DERIVATIVES + t, m);
            sdq += w2 * d * (at(f, 2u, m) - pbar);
            sd += w2 * d;
        }
        coef_q[t] = select(sdq / spp, 0.0, flat);
        coef_1[t] = select(0.0, sd / sw, sw > 0.0);
    }
    workgroupBarrier();
    let used = (frames[f].flags.x & FRAME_USED) != 0u;
    let entries = MAX_PARAMS * MAX_PARAMS + MAX_PARAMS + 1u;
    for (var e = t; e < entries; e += WORKGROUP_SIZE) {
        if (e < MAX_PARAMS * MAX_PARAMS) {
            let k = e / MAX_PARAMS;
            let l = e % MAX_PARAMS;
            var s = 0.0;
            if (used && k < np && l < np) {
                for (var m = 0u; m < px; m++) {
                    let w = at(f, 1u, m);
                    let q = at(f, 2u, m) - pbar;
                    let uk = at(f, ROWS_BEFORE_DERIVATIVES + k, m) - coef_q[k] * q - coef_1[k];
                    let ul = at(f, ROWS_BEFORE_DERIVATIVES + l, m) - coef_q[l] * q - coef_1[l];
                    s += w * w * uk * ul;
                }
                s = a * a * s;
            }
            out[f].jtj[k][l] = s;
        } else if (e < MAX_PARAMS * MAX_PARAMS + MAX_PARAMS) {
            let k = e - MAX_PARAMS * MAX_PARAMS;
            var g = 0.0;
            if (used && k < np) {
                for (var m = 0u; m < px; m++) {
                    let w = at(f, 1u, m);
                    let q = at(f, 2u, m) - pbar;
                    let uk = at(f, ROWS_BEFORE_DERIVATIVES + k, m) - coef_q[k] * q - coef_1[k];
                    let res = (at(f, 0u, m) - obar) - a * q;
                    g += w * w * uk * res;
                }
                g = -a * g;
            }
            out[f].jtr[k] = g;
        } else {
            var rtr = 0.0;
            if (used) {
                for (var m = 0u; m < px; m++) {
                    let w = at(f, 1u, m);
                    let res = (at(f, 0u, m) - obar) - a * (at(f, 2u, m) - pbar);
                    let r = w * res;
                    rtr += r * r;
                }
                out[f].misc = vec4<f32>(rtr, a, b, select(0.0, 1.0, flat));
            } else {
                out[f].misc = vec4<f32>(0.0);
            }
        }
    }
}
