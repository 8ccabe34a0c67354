//! CPU twins of the WGSL shaders, one file per shader stage, same names and binding order.

pub mod detector;
pub mod forward;
pub mod image_normal;
pub mod nlsq;
pub mod nlsq_lanes;
pub mod profile;
pub mod profile_lanes;
pub mod render;
