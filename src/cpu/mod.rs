//! CPU twins of the WGSL shaders, one file per shader stage, same names and binding order; the
//! lanes paths of two of them, and `simd`, the eight-lane type they share.

pub mod detector;
pub mod forward;
pub mod image_normal;
pub mod nlsq;
pub mod nlsq_lanes;
pub mod profile;
pub mod profile_lanes;
pub mod render;
pub mod simd;
