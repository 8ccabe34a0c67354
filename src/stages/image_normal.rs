//! Contract of `shaders/image_normal.wgsl` (the image-domain normal equations: for a batch of
//! frames in f32, one workgroup per frame), shared by its CPU twin [`crate::cpu::image_normal`]
//! and its host (the fit-stage host, [`crate::gpu::fit`]). The image-domain calibration
//! ([`crate::calibrate::image`]) builds the rows and sums the per-frame blocks in f64.
//!
//! Per frame, with the observed counts `o`, the per-pixel weights `w = 1/sigma`, the predicted
//! (ideal) frame `p` and its derivative frames `d_k = dp/dtheta_k`: the frame's gain and offset
//! are eliminated in closed form (`o ≈ a p + b`, weighted least squares), the residual is
//! `r = w (o - a p - b)` and its Jacobian column `J_k = -a w u_k`, where `u_k` is `d_k` projected
//! onto the weighted complement of `[p, 1]` (variable projection with Kaufman's Jacobian: the
//! Schur complement of the two nuisance parameters; the gradient `J^T r` is exact because `r` is
//! orthogonal to `[p, 1]`). The stage returns `J^T J`, `J^T r`, `r^T r`, `a` and `b` per frame.
//!
//! Bindings: 0 = [`ImageNormalParams`] (uniform), 1 = [`ImageNormalFrame`] per frame (storage,
//! read), 2 = the rows, `f32`, per frame `ROWS_BEFORE_DERIVATIVES + params` rows of `pixels`
//! (`o`, `w`, `p`, `d_0 .. d_{P-1}`), frame-major (storage, read), 3 = [`ImageNormalOut`] per
//! frame (storage, read_write).

use bytemuck::{Pod, Zeroable};

/// WGSL source of the image-domain normal-equations kernel.
pub const IMAGE_NORMAL_WGSL: &str = include_str!("../../shaders/image_normal.wgsl");

/// Invocations per workgroup (one workgroup per frame), `@workgroup_size` in the shader: one
/// invocation per entry of an 8-parameter `J^T J`.
pub const WORKGROUP_SIZE: u32 = 64;

/// Most parameters one dispatch handles (the blocks are `MAX_PARAMS × MAX_PARAMS`).
pub const MAX_PARAMS: usize = 16;

/// Rows of a frame before its derivative rows: observed, weight, predicted.
pub const ROWS_BEFORE_DERIVATIVES: usize = 3;

/// Row offsets inside a frame's rows.
pub const ROW_OBSERVED: usize = 0;
pub const ROW_WEIGHT: usize = 1;
pub const ROW_PREDICTED: usize = 2;

/// Bit of [`ImageNormalFrame::flags`]`[0]`: the frame takes part (otherwise its block is zero).
pub const FRAME_USED: u32 = 1;

/// Bits of [`ImageNormalOut::misc`]`[3]` (as f32): the prediction had no contrast, so the gain
/// could not be fitted (`a = 0`, `b` the weighted mean) and the frame's Jacobian is zero.
pub const OUT_FLAT_PREDICTION: f32 = 1.0;

/// Rows per frame for `params` parameters.
pub fn rows_per_frame(params: usize) -> usize {
    ROWS_BEFORE_DERIVATIVES + params
}

/// Upper bound on the loop back edges one invocation takes for frames of `pixels` and `params`
/// parameters, counted from shaders/image_normal.wgsl: three passes for the photometry, one
/// for its projection coefficients, and one pass per output entry it owns. Mesa's software
/// adapters end every loop silently past [`crate::stages::render::SOFTWARE_LOOP_BUDGET`].
pub fn loop_edges(pixels: u32) -> u64 {
    let entries = (MAX_PARAMS * MAX_PARAMS + MAX_PARAMS + 1) as u64;
    let per_invocation = entries.div_ceil(WORKGROUP_SIZE as u64);
    (4 + per_invocation) * (pixels as u64 + 1) + per_invocation + 1
}

/// Uniform parameters. Keep in sync with `struct ImageNormalParams` in shaders/image_normal.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct ImageNormalParams {
    /// `(pixels, params, 0, 0)`.
    pub counts: [u32; 4],
}

impl ImageNormalParams {
    /// The block for frames of `pixels` and `params` parameters.
    pub fn new(pixels: usize, params: usize) -> ImageNormalParams {
        ImageNormalParams { counts: [pixels as u32, params as u32, 0, 0] }
    }
    /// The length of one frame's rows.
    pub fn row_len(&self) -> usize {
        rows_per_frame(self.counts[1] as usize) * self.counts[0] as usize
    }
}

/// One frame's switches. Keep in sync with `struct ImageNormalFrame` in shaders/image_normal.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct ImageNormalFrame {
    /// `(FRAME_USED or 0, 0, 0, 0)`.
    pub flags: [u32; 4],
}

/// One frame's blocks. Keep in sync with `struct ImageNormalOut` in shaders/image_normal.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct ImageNormalOut {
    /// `J^T J` (the first `params` rows and columns; the rest zero).
    pub jtj: [[f32; MAX_PARAMS]; MAX_PARAMS],
    /// `J^T r` (the first `params`; the rest zero).
    pub jtr: [f32; MAX_PARAMS],
    /// `(r^T r, gain a, offset b, flags)`.
    pub misc: [f32; 4],
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_match_the_shader() {
        assert_eq!(size_of::<ImageNormalParams>(), 16);
        assert_eq!(size_of::<ImageNormalFrame>(), 16);
        assert_eq!(size_of::<ImageNormalOut>(), 4 * (MAX_PARAMS * MAX_PARAMS + MAX_PARAMS + 4));
    }

    #[test]
    fn the_loop_bound_fits_a_software_adapter_at_the_usual_frame_size() {
        assert!(loop_edges(256) < crate::stages::render::SOFTWARE_LOOP_BUDGET);
    }
}
