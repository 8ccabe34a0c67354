//! `manifest.json`: how a dataset was made (sensor, render switches, counts, files). Written by
//! `suncal render`; read back for its sensor and checked against the files it names. Only
//! `"sensor"` is required of a hand-made dataset; every other entry, when present, must agree
//! with the files.

use crate::sensor::Sensor;
use serde::{Deserialize, Serialize};

/// The render settings of a synthetic dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RenderInfo {
    pub seed: u64,
    pub noise: bool,
    pub optics_only: bool,
    pub repeats: usize,
    pub sample_scale: u32,
    pub disc_samples: usize,
    /// `"annulus"`, `"sun"` or `"platform"`: where the field points came from.
    pub source: String,
    /// Id of the first frame: frame `i`'s noise is keyed by (seed, first_id + i).
    #[serde(default)]
    pub first_id: u32,
}

/// Sizes of the dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Counts {
    pub points: usize,
    pub frames: usize,
    pub pixels: u32,
    pub saturated_pixels: u64,
}

/// The files of the dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Files {
    /// `frames.npy`, absent for a noise-off render.
    pub frames: Option<String>,
    pub ideal: String,
    pub truth: String,
}

/// The whole manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    #[serde(default)]
    pub suncal_version: Option<String>,
    pub sensor: Sensor,
    #[serde(default)]
    pub render: Option<RenderInfo>,
    #[serde(default)]
    pub backend: Option<String>,
    #[serde(default)]
    pub counts: Option<Counts>,
    #[serde(default)]
    pub files: Option<Files>,
    #[serde(default)]
    pub wall_time_s: Option<f64>,
}

impl Manifest {
    /// Pretty JSON, the form written to disk.
    pub fn to_json(&self) -> String {
        // A Manifest holds only strings, numbers and plain structs: serialising cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}
