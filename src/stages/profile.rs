//! Contract of `shaders/profile.wgsl` (the profile-matched fit: each logical peak modelled by
//! the optics' line-spread function, for a batch of frames in f32, one workgroup per frame),
//! shared by its CPU twin [`crate::cpu::profile`] and its host [`crate::gpu::ProfileKernel`]. The
//! uniform block is built from the estimator's settings in [`crate::estimate::profile`].
//!
//! The line-spread function along the array (chip-1 pixel units): the slit's strip, a box of
//! width `W` (the slit width over the sine of the slit-array angle), convolved with the pixel's
//! active length `a` and with the box `c = h_active |cot alpha|` that the active height sweeps
//! across the tilted strip, and with a Gaussian edge softness `s` (sun disc, dispersion,
//! diffraction). Normalised to a flat top of 1 when `W >= a + c`.
//!
//! Bindings: 0 = [`ProfileParams`] (uniform), 1 = [`ProfileFrame`] per frame (storage, read),
//! 2 = the frames' pixels, `f32`, row-major `[frame][pixel]` (storage, read),
//! 3 = [`ProfileOut`] per frame (storage, read_write).

use bytemuck::{Pod, Zeroable};

/// WGSL source of the profile kernel.
pub const PROFILE_WGSL: &str = include_str!("../../shaders/profile.wgsl");

/// Invocations per workgroup (one workgroup per frame), `@workgroup_size` in the shader; as
/// for NLSQ, a frame's windows hold ~50 pixels.
pub const WORKGROUP_SIZE: u32 = 32;

/// Fitted parameters: `a1..a4, d_x, d_y, W_x, W_y, s_x, s_y`.
pub const NP: usize = 10;

/// Fit status codes; keep in sync with shaders/profile.wgsl (the same meanings as NLSQ's).
pub const PROFILE_CONVERGED: u32 = 0;
pub const PROFILE_MAX_ITER: u32 = 1;
pub const PROFILE_MOVED: u32 = 2;
pub const PROFILE_NOT_FINITE: u32 = 3;
pub const PROFILE_NO_PIXELS: u32 = 4;

/// Bits of [`ProfileParams::counts`]`[3]`.
/// Weight residuals by the noise model's inverse variance.
pub const FLAG_WEIGHTED: u32 = 1;
/// Fit the strip widths `W_x, W_y` (otherwise held at their starting values).
pub const FLAG_FREE_WIDTH: u32 = 2;
/// Fit the edge softness `s_x, s_y`.
pub const FLAG_FREE_SOFTNESS: u32 = 4;

/// The smallest edge softness the fit may reach \[px\]: below it the edges are steps to f32.
pub const MIN_SOFTNESS: f32 = 0.02;

/// Upper bound on the loop back edges invocation 0 takes (it also solves) for `max_iter` LM
/// trials over windows of `window_pixels` in all, counted from shaders/profile.wgsl: per
/// trial the share of the normal equations (`150 + 76` per pixel it strides over), the
/// reduction (3 components × 33), the 10×10 solve (380) and the trial's cost change and
/// bookkeeping (`80 + 21` per pixel); plus the first system and the final statistics. Mesa's software
/// adapters end every loop silently past [`crate::stages::render::SOFTWARE_LOOP_BUDGET`].
pub fn loop_edges(max_iter: u32, window_pixels: u32) -> u64 {
    let strides = window_pixels.div_ceil(WORKGROUP_SIZE).max(1) as u64;
    let system = 150 + 76 * strides + 3 * 33;
    (max_iter as u64) * (system + 380 + 80 + 21 * strides) + 2 * system + 1
}

/// Uniform parameters shared by every frame of a dispatch.
/// Keep in sync with `struct ProfileParams` in shaders/profile.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct ProfileParams {
    /// `(a, c_x, c_y, 0)`: the active length and the swept active heights of the two
    /// families \[px\].
    pub aperture: [f32; 4],
    /// `(spacing_x, spacing_y, delta_x, delta_y)` of the [`crate::detect::Layout`] \[px\].
    pub geom: [f32; 4],
    /// `(1 / e_per_adu, read + quantisation variance [ADU²], bias [ADU], saturation level [ADU])`.
    pub noise: [f32; 4],
    /// `(tol_px, tol_rel, max_shift_px, lambda0)`.
    pub solver: [f32; 4],
    /// `(pixels, chip_pixels, max_iter, flags)`.
    pub counts: [u32; 4],
    /// `(response, shift [px], 0, 0)` of the two pixels beside the chip boundary (Fig 2.3):
    /// their relative responsivity, and how far their active centres sit away from the gap.
    pub edge: [f32; 4],
}

/// One frame's starting point and pixel windows.
/// Keep in sync with `struct ProfileFrame` in shaders/profile.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct ProfileFrame {
    /// Starting fluxes `a1..a4` [ADU × px above background]: flat-top height times `W`.
    pub amp: [f32; 4],
    /// `(d_x, d_y, ref_x, ref_y)`: `u_x1 = ref_x + d_x`, `u_y1 = ref_y + d_y` (chip-1 coordinates).
    pub pos: [f32; 4],
    /// Starting `(W_x, W_y, s_x, s_y)` \[px\].
    pub shape: [f32; 4],
    /// Pixel windows `[lo[i], hi[i])`, disjoint; unused ones have `lo == hi`.
    pub lo: [u32; 4],
    pub hi: [u32; 4],
    /// `(background [ADU], hold W_x, hold W_y, 0)`: the background is subtracted before the
    /// fit and held fixed; a family whose flag is 1 keeps its starting width (its flat tops
    /// are saturated, so height and width are no longer separable).
    pub misc: [f32; 4],
    /// Peak j's height is parameter `tie[j]` (a merged peak follows its pair partner).
    pub tie: [u32; 4],
}

/// One frame's fit. Keep in sync with `struct ProfileOut` in shaders/profile.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct ProfileOut {
    /// Fitted fluxes `a1..a4` [ADU × px].
    pub amp: [f32; 4],
    /// `(d_x, d_y, residual rms [ADU], weighted chi-square per pixel)`.
    pub pos: [f32; 4],
    /// Fitted `(W_x, W_y, s_x, s_y)` \[px\].
    pub shape: [f32; 4],
    /// `(iterations, status, pixels used, 0)`.
    pub info: [u32; 4],
}

impl ProfileOut {
    /// LM trials taken.
    pub fn iterations(&self) -> u32 {
        self.info[0]
    }
    /// One of the `PROFILE_*` codes.
    pub fn status(&self) -> u32 {
        self.info[1]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_match_the_shader() {
        assert_eq!(size_of::<ProfileParams>(), 96);
        assert_eq!(size_of::<ProfileFrame>(), 112);
        assert_eq!(size_of::<ProfileOut>(), 64);
    }
}
