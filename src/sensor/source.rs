//! The light source as the renderer samples it: the solar disc (or the lab lamp), its size,
//! limb darkening, spectrum and how finely the disc is sampled.

use serde::{Deserialize, Serialize};

/// The light source as the renderer samples it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Source {
    /// Angular diameter of the disc \[deg\]: 0.533 deg, the mean solar diameter at 1 AU.
    pub angular_diameter_deg: f64,
    /// Linear limb-darkening coefficient u in `I(mu) = 1 - u (1 - mu)`; 0 is a uniform disc
    /// (the lab's xenon lamp behind an iris), ~0.6 the visible sun.
    pub limb_darkening: f64,
    /// Equal-area rings of the stratified disc sampling.
    pub rings: u32,
    /// Sectors per ring.
    pub sectors: u32,
    /// Colour temperature of the source's blackbody spectrum \[K\] (the sun: 5778 K; a xenon arc
    /// lamp is close to 6000 K in the visible).
    pub temperature_k: f64,
    /// Glass dispersion across the detected band: `"bk7"` (Sellmeier, the crown glass whose
    /// index matches n_glass = 1.51) or `"none"` (monochromatic, pure geometry).
    pub dispersion: String,
}

impl Default for Source {
    fn default() -> Self {
        Source {
            angular_diameter_deg: 0.533,
            limb_darkening: 0.0,
            rings: 4,
            sectors: 16,
            temperature_k: 5778.0,
            dispersion: "bk7".into(),
        }
    }
}

/// Largest disc sample table a dispatch accepts: the render shader keeps it in workgroup memory
/// (16 bytes a sample within the 16352 bytes of downlevel limits).
pub const MAX_DISC_SAMPLES: u32 = 1000;
