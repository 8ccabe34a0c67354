//! CPU twin of `shaders/image_normal.wgsl`: the image-domain normal equations of every frame,
//! same bindings in the same order (params, frames, rows, out), in f32 and in the shader's
//! order of operations (each output entry one sequential pass over the pixels, as one
//! invocation sums it), so the two agree to f32 rounding. Contract and the algebra:
//! [`crate::stages::image_normal`].

use crate::stages::image_normal::{
    ImageNormalFrame, ImageNormalOut, ImageNormalParams, FRAME_USED, MAX_PARAMS, OUT_FLAT_PREDICTION,
    ROWS_BEFORE_DERIVATIVES, ROW_OBSERVED, ROW_PREDICTED, ROW_WEIGHT,
};
use bytemuck::Zeroable;
use rayon::prelude::*;

/// The stage over a batch: `rows` holds [`ImageNormalParams::row_len`] values per frame.
pub fn image_normal_main(
    params: &ImageNormalParams,
    frames: &[ImageNormalFrame],
    rows: &[f32],
    out: &mut [ImageNormalOut],
) {
    let len = params.row_len();
    out.par_iter_mut().zip(frames.par_iter()).enumerate().for_each(|(i, (o, f))| {
        *o = frame_blocks(params, f, &rows[i * len..(i + 1) * len]);
    });
}

/// One frame's photometry: weighted means of `p` and `o`, the gain `a` and offset `b`, and the
/// centred `sum w^2 (p - p̄)^2` the projection divides by.
#[derive(Debug, Clone, Copy)]
struct Photometry {
    sw: f32,
    pbar: f32,
    obar: f32,
    spp: f32,
    a: f32,
    b: f32,
    flat: bool,
}

/// Passes 1 and 2 (every invocation makes them, in the same order): sums, then centred sums,
/// so the f32 gain is not lost to cancellation against the frame's mean level.
fn photometry(o: &[f32], w: &[f32], p: &[f32]) -> Photometry {
    let (mut sw, mut sp, mut so) = (0.0f32, 0.0f32, 0.0f32);
    for m in 0..o.len() {
        let w2 = w[m] * w[m];
        sw += w2;
        sp += w2 * p[m];
        so += w2 * o[m];
    }
    let inv = if sw > 0.0 { 1.0 / sw } else { 0.0 };
    let (pbar, obar) = (sp * inv, so * inv);
    let (mut spp, mut spo, mut sq) = (0.0f32, 0.0f32, 0.0f32);
    for m in 0..o.len() {
        let w2 = w[m] * w[m];
        let q = p[m] - pbar;
        spp += w2 * q * q;
        spo += w2 * q * (o[m] - obar);
        sq += w2 * p[m] * p[m];
    }
    // No contrast in the prediction: the gain is not identifiable (as `affine_fit`).
    let flat = !(spp > 1e-10 * sq);
    let a = if flat { 0.0 } else { spo / spp };
    Photometry { sw, pbar, obar, spp, a, b: obar - a * pbar, flat }
}

/// Pass 3 (invocation `k` in the shader): the coefficients of `d_k` on `p - p̄` and on 1.
fn coefficients(w: &[f32], p: &[f32], d: &[f32], ph: &Photometry) -> (f32, f32) {
    let (mut sdq, mut sd) = (0.0f32, 0.0f32);
    for m in 0..w.len() {
        let w2 = w[m] * w[m];
        sdq += w2 * d[m] * (p[m] - ph.pbar);
        sd += w2 * d[m];
    }
    let cq = if ph.flat { 0.0 } else { sdq / ph.spp };
    let c1 = if ph.sw > 0.0 { sd / ph.sw } else { 0.0 };
    (cq, c1)
}

/// The frame's blocks: every entry a pass over the pixels in the shader's order.
pub fn frame_blocks(params: &ImageNormalParams, f: &ImageNormalFrame, rows: &[f32]) -> ImageNormalOut {
    let mut out = ImageNormalOut::zeroed();
    if f.flags[0] & FRAME_USED == 0 {
        return out;
    }
    let (px, np) = (params.counts[0] as usize, (params.counts[1] as usize).min(MAX_PARAMS));
    let row = |k: usize| &rows[k * px..(k + 1) * px];
    let (o, w, p) = (row(ROW_OBSERVED), row(ROW_WEIGHT), row(ROW_PREDICTED));
    let d = |k: usize| row(ROWS_BEFORE_DERIVATIVES + k);
    let ph = photometry(o, w, p);
    let coef: Vec<(f32, f32)> = (0..np).map(|k| coefficients(w, p, d(k), &ph)).collect();
    // u_k = d_k projected off [p, 1]; the residual before weighting is (o - ō) - a (p - p̄).
    let u = |k: usize, m: usize| d(k)[m] - coef[k].0 * (p[m] - ph.pbar) - coef[k].1;
    let res = |m: usize| (o[m] - ph.obar) - ph.a * (p[m] - ph.pbar);
    for k in 0..np {
        for l in 0..np {
            let mut s = 0.0f32;
            for m in 0..px {
                s += w[m] * w[m] * u(k, m) * u(l, m);
            }
            out.jtj[k][l] = ph.a * ph.a * s;
        }
        let mut g = 0.0f32;
        for m in 0..px {
            g += w[m] * w[m] * u(k, m) * res(m);
        }
        out.jtr[k] = -ph.a * g;
    }
    let mut rtr = 0.0f32;
    for m in 0..px {
        let r = w[m] * res(m);
        rtr += r * r;
    }
    out.misc = [rtr, ph.a, ph.b, if ph.flat { OUT_FLAT_PREDICTION } else { 0.0 }];
    out
}
