//! Contract of `shaders/nlsq.wgsl` (the NLSQ fit of eq 2.17–2.27 for a batch of frames in f32,
//! one workgroup per frame), shared by its CPU twin [`crate::cpu::nlsq`] and its host
//! [`crate::gpu::nlsq`]. The uniform block is built from the estimator's settings in
//! [`crate::estimate::nlsq`] (`NlsqParams::new`), which owns the domain types it needs.
//!
//! Bindings: 0 = [`NlsqParams`] (uniform), 1 = [`NlsqFrame`] per frame (storage, read),
//! 2 = the frames' pixels, `f32`, row-major `[frame][pixel]` (storage, read),
//! 3 = [`NlsqOut`] per frame (storage, read_write).

use bytemuck::{Pod, Zeroable};

/// WGSL source of the NLSQ kernel.
pub const NLSQ_WGSL: &str = include_str!("../../shaders/nlsq.wgsl");

/// Invocations per workgroup (one workgroup per frame), `@workgroup_size` in the shader: one
/// NVIDIA warp; a frame's windows hold ~40 pixels, so wider groups only add idle lanes and
/// barrier cost (64 was half as fast on lavapipe).
pub const WORKGROUP_SIZE: u32 = 32;

/// Fit status codes; keep in sync with shaders/nlsq.wgsl.
/// The step fell below the tolerances.
pub const NLSQ_CONVERGED: u32 = 0;
/// The iteration cap was reached first.
pub const NLSQ_MAX_ITER: u32 = 1;
/// A position moved further than `max_shift_px` from its start.
pub const NLSQ_MOVED: u32 = 2;
/// A parameter became NaN or infinite.
pub const NLSQ_NOT_FINITE: u32 = 3;
/// No usable pixel in the windows (all saturated, or empty windows).
pub const NLSQ_NO_PIXELS: u32 = 4;

/// Bit of [`NlsqParams::counts`]`[3]`: weight residuals by the noise model's inverse variance.
pub const FLAG_WEIGHTED: u32 = 1;

/// Uniform parameters shared by every frame of a dispatch.
/// Keep in sync with `struct NlsqParams` in shaders/nlsq.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct NlsqParams {
    /// Eq 3.4 of the x family: `(a, b, c, x0)`, sigma as a function of u_x1 \[px\].
    pub width_x: [f32; 4],
    /// Eq 3.4 of the y family.
    pub width_y: [f32; 4],
    /// `(spacing_x, spacing_y, delta_x, delta_y)` of the [`Layout`](crate::detect::Layout) \[px\].
    pub geom: [f32; 4],
    /// `(1 / e_per_adu, read + quantisation variance [ADU²], bias [ADU], saturation level [ADU])`.
    pub noise: [f32; 4],
    /// `(tol_px, tol_rel, max_shift_px, lambda0)`.
    pub solver: [f32; 4],
    /// `(pixels, chip_pixels, max_iter, flags)`.
    pub counts: [u32; 4],
}

/// One frame's starting point and pixel windows.
/// Keep in sync with `struct NlsqFrame` in shaders/nlsq.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct NlsqFrame {
    /// Starting amplitudes `a1..a4` of eq 2.18 [ADU above background].
    pub amp: [f32; 4],
    /// `(d_x, d_y, ref_x, ref_y)`: the fitted positions are `u_x1 = ref_x + d_x`,
    /// `u_y1 = ref_y + d_y` (chip-1 coordinates); refs are integers so `k - ref` is exact in f32.
    pub pos: [f32; 4],
    /// Pixel windows `[lo[i], hi[i])`, disjoint; unused ones have `lo == hi`.
    pub lo: [u32; 4],
    /// Ends of the windows (exclusive).
    pub hi: [u32; 4],
    /// `(background [ADU], 0, 0, 0)`: subtracted before the fit, held fixed.
    pub misc: [f32; 4],
    /// Peak j's amplitude is parameter `tie[j]` (normally j): a logical peak merged with one of
    /// the other family (the 3-peak case) takes its pair partner's amplitude, since the two
    /// merged amplitudes alone are not identifiable when the peaks coincide.
    pub tie: [u32; 4],
}

/// One frame's fit. Keep in sync with `struct NlsqOut` in shaders/nlsq.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct NlsqOut {
    /// Fitted amplitudes `a1..a4`.
    pub amp: [f32; 4],
    /// `(d_x, d_y, residual rms [ADU], weighted chi-square per pixel)`.
    pub pos: [f32; 4],
    /// `(iterations, status, pixels used, 0)`; status is one of the `NLSQ_*` codes.
    pub info: [u32; 4],
}

impl NlsqOut {
    /// LM trials taken.
    pub fn iterations(&self) -> u32 {
        self.info[0]
    }
    /// One of the `NLSQ_*` codes.
    pub fn status(&self) -> u32 {
        self.info[1]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_match_the_shader() {
        assert_eq!(size_of::<NlsqParams>(), 96);
        assert_eq!(size_of::<NlsqFrame>(), 96);
        assert_eq!(size_of::<NlsqOut>(), 48);
    }
}
