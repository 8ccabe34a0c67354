//! Contract of `shaders/render.wgsl` (the optics stage: expected electrons per pixel), shared by
//! its CPU twin [`crate::cpu::render`] and its host [`crate::gpu::render`].
//!
//! Bindings: 0 = [`OpticsParams`] (uniform), 1 = disc table [`DiscSample`] (storage, read),
//! 2 = sun vectors `[f32; 4]` (read), 3 = electrons `f32` (read_write). One workgroup per frame
//! on a 2-D grid.

use super::detector::DetectorParams;
use bytemuck::{Pod, Zeroable};

/// WGSL source of the optics stage.
pub const RENDER_WGSL: &str = include_str!("../../shaders/render.wgsl");

/// Threads per optics workgroup (`WG` in shaders/render.wgsl): one workgroup renders one frame,
/// one thread a pixel (downlevel limits allow 256 invocations a workgroup).
pub const OPTICS_WORKGROUP: u32 = 256;

/// Most frames per dispatch: about 5 KiB of device memory a frame at 256 pixels (electrons,
/// counts, ideal, staging), so 80 MiB, and a dispatch short enough for any watchdog.
pub const MAX_CHUNK_FRAMES: usize = 16384;

/// Loop back edges an llvmpipe/lavapipe invocation may take in all before Mesa silently ends
/// every loop (`LP_MAX_TGSI_LOOP_ITERATIONS`, one counter for the whole shader, never reset).
pub const SOFTWARE_LOOP_BUDGET: u64 = 65_535;

/// Upper bound on the loop back edges one optics invocation takes (shaders/render.wgsl): per
/// pixel it strides over, the disc loop and per sample the depth loop (direct, ghost) and the
/// 8-box loop of `lit_area`; plus the ray-table fill.
pub fn optics_loop_edges(pixels: u32, n_disc: usize, ghost: bool) -> u64 {
    let depths = if ghost { 2 } else { 1 };
    let strides = pixels.div_ceil(OPTICS_WORKGROUP).max(1) as u64;
    let n = n_disc as u64;
    strides * (1 + n * (1 + depths * 9)) + n.div_ceil(OPTICS_WORKGROUP as u64) + 1
}

pub use crate::sensor::source::MAX_DISC_SAMPLES;

// Keep in sync with `struct OpticsParams` in shaders/render.wgsl.
/// Parameters of the optics stage, derived in f64 and stored as f32.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct OpticsParams {
    pub cos_phi: f32,
    pub sin_phi: f32,
    pub n_glass: f32,
    pub h: f32,
    pub d_x: f32,
    pub d_y: f32,
    pub slit_half_width: f32,
    pub slit_half_length: f32,
    pub rho_x: f32,
    pub rho_y: f32,
    pub cos_psi: f32,
    pub sin_psi: f32,
    pub pitch: f32,
    pub gap_long: f32,
    pub gap_trans: f32,
    pub half_active_length: f32,
    pub half_active_height: f32,
    /// Electrons per unit lit fraction of the active area at normal incidence.
    pub signal_e: f32,
    /// Ghost intensity relative to the direct light (0 when off).
    pub ghost_gain: f32,
    /// Stray background as a fraction of `signal_e` (0 when off).
    pub stray_fraction: f32,
    pub edge_response: f32,
    pub edge_shift: f32,
    /// Normal-incidence Fresnel transmission, to normalise.
    pub fresnel_t0: f32,
    pub pixels: u32,
    pub chip_pixels: u32,
    pub n_disc: u32,
    pub n_frames: u32,
    pub _pad: u32,
}

/// One stratified sample of the source: angular offsets along the tangent basis, weight, and the
/// glass index at the sample's wavelength.
/// Keep in sync with `disc: array<vec4<f32>>` in shaders/render.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct DiscSample {
    pub a: f32,
    pub b: f32,
    pub weight: f32,
    pub n: f32,
}

/// A frame batch's sun vectors as the shaders read them (xyz, w unused).
pub fn pack_suns(suns: &[[f64; 3]]) -> Vec<[f32; 4]> {
    suns.iter().map(|s| [s[0] as f32, s[1] as f32, s[2] as f32, 0.0]).collect()
}

/// Frames of one batch: ADC counts and the ideal expected value [ADU], row-major `[frame][pixel]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Frames {
    pub counts: Vec<u32>,
    pub ideal: Vec<f32>,
}

/// Everything the two render stages read besides the sun vectors: both parameter blocks (their
/// batch fields `n_frames`, `first_id` are set per dispatch), the disc table and the gain pattern.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderSetup {
    pub optics: OpticsParams,
    pub detector: DetectorParams,
    pub disc: Vec<DiscSample>,
    pub gain: Vec<f32>,
}

impl RenderSetup {
    /// Pixels per frame.
    pub fn pixels(&self) -> u32 {
        self.optics.pixels
    }

    /// True when the optics stage traces the internal-reflection ghost (a second depth).
    pub fn ghost(&self) -> bool {
        self.optics.ghost_gain > 0.0
    }

    /// The two parameter blocks for a batch of `n` frames starting at id `first_id`.
    pub fn params(&self, first_id: u32, n: usize) -> (OpticsParams, DetectorParams) {
        let (mut o, mut d) = (self.optics, self.detector);
        o.n_frames = n as u32;
        d.n_frames = n as u32;
        d.first_id = first_id;
        (o, d)
    }
}
