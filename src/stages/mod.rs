//! Stage contracts: for every WGSL shader, the `#[repr(C)]` Pod blocks it shares with the host,
//! its status codes and workgroup size, used by both the GPU host ([`crate::gpu`]) and the CPU
//! twin ([`crate::cpu`]). Each block says "keep in sync" at both ends; the layouts are tested
//! against the shader's sizes.

pub mod detector;
pub mod forward;
pub mod image_normal;
pub mod nlsq;
pub mod profile;
pub mod render;
