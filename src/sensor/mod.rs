//! The sensor: its parameters (Table 2.1, Table 3.2 and the physical ones later stages need),
//! the forward model (sun vector → logical peak positions, eq 2.2–2.4 corrected, eq 3.9/3.10)
//! and the inverse model (peak positions → sun vector, eq 2.5–2.9 plus inverse refraction and gaps).
//!
//! Frame and sign conventions are fixed in `docs/geometry.md`; in short: `s0` points from the
//! sensor toward the sun in the mounting frame, boresight +z, so a sun in view has `s0z > 0`.

pub mod config;
pub mod detector;
pub mod geometry;
pub mod noise;
pub mod source;

pub use config::{load_sensor, parse_sensor, ConfigError};
pub use detector::Detector;
pub use geometry::{GeometryError, Peak, PeakSet, PEAK_NAMES};
pub use noise::NoiseModel;
pub use source::Source;

use serde::{Deserialize, Serialize};

/// Every parameter that describes one sensor. SI units, angles in radians.
///
/// The twelve top-level fields are the calibration model of Table 2.1 / Table 3.2; the sections
/// hold the physical description that the renderer and the detector model need, each with a
/// documented default so that a file with only the twelve keys is a complete sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sensor {
    /// Array-mask offset: right-handed rotation about +z from mounting frame to mask frame (eq 2.2).
    pub phi: f64,
    /// Image-array angle: the array direction is `u = (cos psi, sin psi)` in the array plane.
    pub psi: f64,
    /// x location of pixel 0's centre in the array plane \[m\].
    pub rho_x: f64,
    /// y location of pixel 0's centre in the array plane \[m\].
    pub rho_y: f64,
    /// Mask-to-array distance, the glass thickness \[m\].
    pub h: f64,
    /// Half the distance between the two x slits (the slits lie at x = ±d_x) \[m\].
    /// Table 2.1 calls it "half-slit width"; eq 2.3 uses it as this half spacing.
    pub d_x: f64,
    /// Half the distance between the two y slits (y = ±d_y) \[m\].
    pub d_y: f64,
    /// Refraction index of the mask glass.
    pub n_glass: f64,
    /// Pixel pitch along the array, gamma (aka Delta T) \[m\].
    pub pixel_pitch: f64,
    /// Number of pixels: two chips of `pixels / 2` end to end.
    pub pixels: u32,
    /// Longitudinal gap G between the chips, along the array (eq 3.9) \[m\].
    pub gap_long: f64,
    /// Transverse gap G_T: chip 2's line is offset by `gap_trans * v`,
    /// `v = (-sin psi, cos psi)` \[m\].
    pub gap_trans: f64,

    /// Field of view and peak-overlap rules.
    #[serde(default)]
    pub field: Field,
    /// The slit mask's own geometry.
    #[serde(default)]
    pub slits: Slits,
    /// The photosensitive area of one pixel.
    #[serde(default)]
    pub pixel: PixelArea,
    /// How the sensor sits on the lab's rotary platform (eq 2.42).
    #[serde(default)]
    pub mounting: crate::mounting::LabMounting,
    /// Alignment of the sensor frame to the truth frame of sun-vector sets:
    /// `s_sensor = Rx(rx) Ry(ry) Rz(rz) s_truth` (zero: the frames coincide).
    #[serde(default)]
    pub boresight: crate::mounting::BoresightMounting,
    /// The light source (solar disc or lamp) as the renderer samples it.
    #[serde(default)]
    pub source: Source,
    /// Detector and noise model of the renderer.
    #[serde(default)]
    pub detector: Detector,
}

/// Field-of-view limits and the 3-peak rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Field {
    /// Half-angle of the field of view \[deg\]; the SS-411 has a 70 deg half angle (140 deg arc).
    pub fov_half_angle_deg: f64,
    /// Two logical peaks closer than this \[px\] read out as one physical peak (the 3-peak case).
    /// Default 3 px: eq 2.10's 5-pixel window cannot report two maxima 2 px apart, and two
    /// Gaussians of sigma 1.15 px merge into one maximum below 2 sigma = 2.3 px.
    pub overlap_px: f64,
}

impl Default for Field {
    fn default() -> Self {
        Field { fov_half_angle_deg: 70.0, overlap_px: 3.0 }
    }
}

/// The slits of the mask (a # pattern on the glass's top face).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Slits {
    /// Each slit's own width \[m\]. Assumption: 140 um, chosen so the renderer's noise-free peaks
    /// have a Gaussian-fit sigma of 1.15 px at the boresight (the thesis' NLSQ width); a 100 um
    /// slit gives 0.84 px (docs/render.md, `examples/width_study.rs`).
    pub width: f64,
    /// Each slit's length \[m\]. Assumption: long enough that its ends never reach the array.
    pub length: f64,
    /// Propagation from the slits to the array: `"none"` (geometric optics: each strip is the
    /// slit's box) or `"fresnel"` (scalar Fresnel diffraction of every wavelength sample through
    /// the glass, docs/render.md).
    pub diffraction: String,
}

impl Default for Slits {
    fn default() -> Self {
        Slits { width: 140e-6, length: 12e-3, diffraction: "none".into() }
    }
}

/// One pixel's photosensitive area (TSL1401-class: 55.5 um along by 63.5 um across the array).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PixelArea {
    /// Active length along the array \[m\]; the rest of the pitch is dead space.
    pub active_length: f64,
    /// Active height across the array \[m\].
    pub active_height: f64,
}

impl Default for PixelArea {
    fn default() -> Self {
        PixelArea { active_length: 55.5e-6, active_height: 63.5e-6 }
    }
}

impl Sensor {
    /// The embedded default sensor, `assets/ss411.toml` (thesis Table 2.1 values).
    pub fn ss411() -> Sensor {
        parse_sensor(DEFAULT_SENSOR_TOML, "assets/ss411.toml").expect("embedded default sensor is valid")
    }

    /// A sensor preset by name: `ss411` (the default) or `ss256`, from the files under `assets/`
    /// embedded in the binary; `None` for any other name.
    pub fn preset(name: &str) -> Option<Sensor> {
        let (text, file) = PRESETS.iter().find(|p| p.0 == name).map(|p| (p.1, p.2))?;
        Some(parse_sensor(text, file).expect("embedded sensor presets are valid"))
    }

    /// Pixels per chip; chip 1 is `0..chip_pixels`, chip 2 `chip_pixels..pixels`.
    pub fn chip_pixels(&self) -> u32 {
        self.pixels / 2
    }

    /// Field-of-view half angle \[rad\].
    pub fn fov_half_angle(&self) -> f64 {
        self.field.fov_half_angle_deg.to_radians()
    }

    /// The array direction u and its normal v in the array plane.
    pub fn array_axes(&self) -> ([f64; 2], [f64; 2]) {
        let (s, c) = self.psi.sin_cos();
        ([c, s], [-s, c])
    }
}

/// The text of the embedded default sensor file.
pub const DEFAULT_SENSOR_TOML: &str = include_str!("../../assets/ss411.toml");

/// The embedded sensor presets: (name, TOML text, file it came from).
pub const PRESETS: [(&str, &str, &str); 2] = [
    ("ss411", DEFAULT_SENSOR_TOML, "assets/ss411.toml"),
    ("ss256", include_str!("../../assets/ss256.toml"), "assets/ss256.toml"),
];
