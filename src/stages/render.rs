//! Contract of `shaders/render.wgsl` (the optics stage: expected electrons per pixel), shared by
//! its CPU twin [`crate::cpu::render`] and its host [`crate::gpu::render`].
//!
//! Bindings: 0 = [`OpticsParams`] blocks (uniform array of [`MAX_BLOCKS`]: one per sensor of the
//! batch; downlevel devices allow only 4 storage buffers a stage), 1 = disc
//! table [`DiscSample`] (read, every block's samples end to end), 2 = sun vectors `[f32; 4]`
//! (read; `w` holds the bits of the frame's block index), 3 = electrons `f32` (read_write). One
//! workgroup per frame on a 2-D grid. A single-sensor batch is block 0 with `w = 0.0` (its bits
//! are 0), which is what [`pack_suns`] writes.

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
/// 8-box loop of `lit_area`; plus the ray-table fill. With diffraction each box is one strip
/// integral (x and y strips) or two (crossings), 12 in all, each a 3 × 3 loop over its pieces.
pub fn optics_loop_edges(pixels: u32, n_disc: usize, ghost: bool, diffraction: bool) -> u64 {
    let depths = if ghost { 2 } else { 1 };
    let per_depth = if diffraction { 9 + 12 * (3 + 9) } else { 9 };
    let strides = pixels.div_ceil(OPTICS_WORKGROUP).max(1) as u64;
    let n = n_disc as u64;
    strides * (1 + n * (1 + depths * per_depth)) + n.div_ceil(OPTICS_WORKGROUP as u64) + 1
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
    /// Frames of the whole batch (read from block 0).
    pub n_frames: u32,
    /// First entry of this block's samples in the disc table.
    pub disc_offset: u32,
    /// Propagation from the slits to the array: [`DIFFRACTION_NONE`] (geometric strips) or
    /// [`DIFFRACTION_FRESNEL`] (each strip's scalar Fresnel single-slit pattern).
    pub diffraction: u32,
    /// Keeps the block a multiple of 16 bytes (a uniform array's stride).
    pub _pad: [u32; 3],
}

/// [`OpticsParams::diffraction`]: geometric optics, the strips are boxes.
pub const DIFFRACTION_NONE: u32 = 0;
/// [`OpticsParams::diffraction`]: scalar Fresnel diffraction by each slit (`[slits] diffraction
/// = "fresnel"`; `crate::cpu::render::fresnel`).
pub const DIFFRACTION_FRESNEL: u32 = 1;

/// One stratified sample of the source: angular offsets along the tangent basis, weight, the
/// glass index at the sample's wavelength, and that vacuum wavelength \[m\] (diffraction).
/// Keep in sync with `struct DiscSample` in shaders/render.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct DiscSample {
    pub a: f32,
    pub b: f32,
    pub weight: f32,
    pub n: f32,
    pub lambda: f32,
    /// Keeps a sample 32 bytes (two 16-byte rows).
    pub _pad: [f32; 3],
}

/// A frame batch's sun vectors as the shaders read them (xyz, w unused).
pub fn pack_suns(suns: &[[f64; 3]]) -> Vec<[f32; 4]> {
    suns.iter().map(|s| [s[0] as f32, s[1] as f32, s[2] as f32, 0.0]).collect()
}

/// Frames of one batch: ADC counts and the ideal expected value \[ADU\], row-major
/// `[frame][pixel]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Frames {
    pub counts: Vec<u32>,
    pub ideal: Vec<f32>,
}

/// Everything the two render stages read besides the sun vectors: both parameter blocks (their
/// batch fields `n_frames`, `first_id` are set per dispatch), the disc table and the gain table
/// (`pixels` gains, then `pixels` dark factors).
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

    /// True when the optics stage diffracts (scalar Fresnel strips).
    pub fn diffraction(&self) -> bool {
        self.optics.diffraction == DIFFRACTION_FRESNEL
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

/// Most sensor blocks one dispatch holds (`MAX_BLOCKS` in shaders/render.wgsl and
/// shaders/detector.wgsl): 7 KiB and 4 KiB of uniform arrays, within downlevel's 16 KiB.
pub const MAX_BLOCKS: usize = 64;

/// `frames` consecutive frames of a batch rendered with setup `setup`, their noise ids from
/// `first_id` (a sweep point's frames).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchPart {
    pub setup: usize,
    pub first_id: u32,
    pub frames: usize,
}

/// What one dispatch of several sensors reads: a block pair per part, every setup's disc table
/// and gain pattern end to end (offsets in the blocks). All setups share one pixel count.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderBatch {
    pub optics: Vec<OpticsParams>,
    pub detector: Vec<DetectorParams>,
    pub disc: Vec<DiscSample>,
    pub gain: Vec<f32>,
}

impl RenderBatch {
    /// The blocks of `parts` over `setups`; `Err` when the setups' pixel counts differ, a part
    /// names no setup, or there is no part.
    pub fn new(setups: &[RenderSetup], parts: &[BatchPart]) -> Result<RenderBatch, String> {
        let Some(px) = setups.first().map(|s| s.pixels()) else { return Err("a batch needs a setup".into()) };
        if parts.is_empty() || parts.len() > MAX_BLOCKS {
            return Err(format!("a batch holds 1..={MAX_BLOCKS} parts, not {}", parts.len()));
        }
        if setups.iter().any(|s| s.pixels() != px || s.gain.len() != 2 * px as usize) {
            return Err("the sensors of one batch must share their pixel count".into());
        }
        let (mut disc, mut gain, mut offsets) = (Vec::new(), Vec::new(), Vec::new());
        for s in setups {
            offsets.push((disc.len() as u32, gain.len() as u32));
            disc.extend_from_slice(&s.disc);
            gain.extend_from_slice(&s.gain);
        }
        let total: usize = parts.iter().map(|p| p.frames).sum();
        let (mut optics, mut detector, mut first_frame) = (Vec::new(), Vec::new(), 0usize);
        for part in parts {
            let s = setups.get(part.setup).ok_or_else(|| format!("batch part names setup {}", part.setup))?;
            let (mut o, mut d) = s.params(part.first_id, total);
            o.disc_offset = offsets[part.setup].0;
            d.gain_offset = offsets[part.setup].1;
            d.first_frame = first_frame as u32;
            d.n_blocks = parts.len() as u32;
            optics.push(o);
            detector.push(d);
            first_frame += part.frames;
        }
        Ok(RenderBatch { optics, detector, disc, gain })
    }

    /// Frames of the batch.
    pub fn frames(&self) -> usize {
        self.optics[0].n_frames as usize
    }

    /// Pixels per frame.
    pub fn pixels(&self) -> u32 {
        self.optics[0].pixels
    }

    /// The parts' sun vectors (concatenated in part order) with each frame's block index in `w`.
    pub fn tag(parts: &[BatchPart], suns: &[[f32; 4]]) -> Vec<[f32; 4]> {
        let blocks = parts.iter().enumerate().flat_map(|(b, p)| std::iter::repeat_n(b as u32, p.frames));
        suns.iter().zip(blocks).map(|(s, b)| [s[0], s[1], s[2], f32::from_bits(b)]).collect()
    }
}
