//! Contract of `shaders/detector.wgsl` (noise, gain pattern and ADC), shared by its CPU twin
//! [`crate::cpu::detector`] and its host [`crate::gpu::render`].
//!
//! Bindings: 0 = [`DetectorParams`] blocks (uniform array of
//! [`crate::stages::render::MAX_BLOCKS`], one per sensor of the batch in frame order), 1 = gain
//! table `f32`: per sensor its gain pattern then its dark pattern (`2 * pixels`), end to end,
//! 2 = electrons `f32` (read), 3 = counts `u32`, 4 = ideal `f32`
//! (read_write). A frame's block is the last whose `first_frame` is at or before it.

use bytemuck::{Pod, Zeroable};

/// WGSL source of the detector stage.
pub const DETECTOR_WGSL: &str = include_str!("../../shaders/detector.wgsl");

/// Threads per detector workgroup (`WG` in shaders/detector.wgsl); one workgroup per frame.
pub const DETECTOR_WORKGROUP: u32 = 64;

// Keep in sync with `struct DetectorParams` in shaders/detector.wgsl.
/// Parameters of the detector stage.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct DetectorParams {
    pub inv_e_per_adu: f32,
    pub bias_adu: f32,
    pub read_noise_e: f32,
    pub dark_e: f32,
    pub full_scale: f32,
    pub key0: u32,
    pub key1: u32,
    pub first_id: u32,
    pub pixels: u32,
    pub n_frames: u32,
    /// Bit 0: shot noise, bit 1: read noise (both off: no random draws at all).
    pub flags: u32,
    /// First entry of this block's gain pattern in the gain table (its dark pattern follows,
    /// `pixels` entries later).
    pub gain_offset: u32,
    /// Index in the batch of this block's first frame: frame `f` has id
    /// `first_id + f - first_frame`.
    pub first_frame: u32,
    /// Blocks in the batch (read from block 0).
    pub n_blocks: u32,
    /// To the 16-byte stride of a uniform array.
    pub _pad: [u32; 2],
}

/// Shot-noise flag of [`DetectorParams::flags`].
pub const FLAG_SHOT: u32 = 1;
/// Read-noise flag of [`DetectorParams::flags`].
pub const FLAG_READ: u32 = 2;
