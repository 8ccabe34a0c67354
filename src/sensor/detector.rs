//! The detector: signal level, gain, ADC, noise sources and fixed pattern of the linear array,
//! and the physical ranges of the `[source]` and `[detector]` sections.

use super::source::{Source, MAX_DISC_SAMPLES};
use serde::{Deserialize, Serialize};

/// Detector and noise model; each effect switchable. Defaults: a TSL1401-class array behind a
/// 12-bit converter, documented in `docs/render.md`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Detector {
    /// Electrons a pixel fully inside a strip collects at normal incidence, full sun, one exposure.
    pub signal_e: f64,
    /// Conversion gain [electrons per ADU].
    pub e_per_adu: f64,
    /// ADC bit depth; counts saturate at `2^bits - 1`.
    pub adc_bits: u32,
    /// Electrical offset \[ADU\].
    pub bias_adu: f64,
    /// Read noise [electrons rms].
    pub read_noise_e: f64,
    /// Mean dark charge per exposure \[electrons\].
    pub dark_e: f64,
    /// Fixed-pattern gain nonuniformity (PRNU), relative rms.
    pub prnu: f64,
    /// Dark-signal nonuniformity (DSNU): rms of the per-pixel dark charge as a fraction of
    /// `dark_e` (a fixed pattern like PRNU; 0: every pixel collects `dark_e`).
    pub dsnu: f64,
    /// Serial seed of the gain and dark patterns: one physical sensor keeps them across datasets.
    pub serial_seed: u64,
    /// Stray light: smooth background as a fraction of `signal_e`, scaled by the sun's cosine.
    pub stray_fraction: f64,
    /// Internal-reflection ghost: array → mask underside → array, relative intensity.
    pub ghost_fraction: f64,
    /// Responsivity of the two pixels next to the chip gap (Fig 2.3 shows them warped).
    pub edge_response: f64,
    /// Shift of those two pixels' active areas away from the gap \[m\].
    pub edge_shift: f64,
    /// Photon and dark shot noise on/off.
    pub shot_noise: bool,
    /// Read noise on/off.
    pub read_noise: bool,
}

impl Default for Detector {
    fn default() -> Self {
        Detector {
            signal_e: 40_000.0,
            e_per_adu: 15.0,
            adc_bits: 12,
            bias_adu: 40.0,
            read_noise_e: 30.0,
            dark_e: 300.0,
            prnu: 0.01,
            dsnu: 0.1,
            serial_seed: 411,
            stray_fraction: 0.005,
            ghost_fraction: 0.005,
            edge_response: 0.9,
            edge_shift: 0.0,
            shot_noise: true,
            read_noise: true,
        }
    }
}

/// Physical ranges of the source and detector sections, as (key, reason).
pub fn validate(s: &Source, d: &Detector) -> Result<(), (String, String)> {
    let bad = |k: &str, v: f64, rule: &str| Err((k.to_string(), format!("{v} is not physical: must be {rule}")));
    if !(s.angular_diameter_deg >= 0.0 && s.angular_diameter_deg < 20.0) {
        return bad("source.angular_diameter_deg", s.angular_diameter_deg, "in [0, 20) deg");
    }
    if !(0.0..=1.0).contains(&s.limb_darkening) {
        return bad("source.limb_darkening", s.limb_darkening, "in [0, 1]");
    }
    if !(s.temperature_k > 500.0 && s.temperature_k < 50_000.0) {
        return bad("source.temperature_k", s.temperature_k, "in (500, 50000) K");
    }
    if s.dispersion != "bk7" && s.dispersion != "none" {
        return Err(("source.dispersion".into(), format!("'{}' is not one of \"bk7\", \"none\"", s.dispersion)));
    }
    if s.rings == 0 || s.sectors == 0 || s.rings.checked_mul(s.sectors).is_none_or(|n| n > MAX_DISC_SAMPLES) {
        let msg = format!("rings * sectors must be in 1..={MAX_DISC_SAMPLES}");
        return Err(("source.rings".into(), msg));
    }
    for (k, v, max) in [("detector.signal_e", d.signal_e, 1e9), ("detector.e_per_adu", d.e_per_adu, 1e6)] {
        if !(v > 0.0 && v <= max) {
            return bad(k, v, &format!("in (0, {max:e}] electrons"));
        }
    }
    if !(1..=16).contains(&d.adc_bits) {
        return Err(("detector.adc_bits".into(), format!("{} must be in 1..=16 (frames are uint16)", d.adc_bits)));
    }
    let nonneg = [
        ("detector.bias_adu", d.bias_adu),
        ("detector.read_noise_e", d.read_noise_e),
        ("detector.dark_e", d.dark_e),
        ("detector.prnu", d.prnu),
        ("detector.dsnu", d.dsnu),
        ("detector.stray_fraction", d.stray_fraction),
        ("detector.ghost_fraction", d.ghost_fraction),
        ("detector.edge_response", d.edge_response),
    ];
    for (k, v) in nonneg {
        if !(v >= 0.0 && v.is_finite()) {
            return bad(k, v, ">= 0");
        }
    }
    // Upper ends: a charge or a fraction beyond these is a slip, not a detector.
    for (k, v, max) in [
        ("detector.bias_adu", d.bias_adu, 65_535.0),
        ("detector.read_noise_e", d.read_noise_e, 1e6),
        ("detector.dark_e", d.dark_e, 1e9),
        ("detector.stray_fraction", d.stray_fraction, 1.0),
        ("detector.ghost_fraction", d.ghost_fraction, 1.0),
        ("detector.edge_response", d.edge_response, 10.0),
    ] {
        if v > max {
            return bad(k, v, &format!("<= {max}"));
        }
    }
    if d.prnu >= 0.2 {
        return bad("detector.prnu", d.prnu, "< 0.2");
    }
    // A fraction of the mean dark charge: beyond 1 the clipped pattern no longer has its rms.
    if d.dsnu > 1.0 {
        return bad("detector.dsnu", d.dsnu, "<= 1 (a fraction of dark_e, rms)");
    }
    if !(d.edge_shift.abs() <= 1e-3) {
        return bad("detector.edge_shift", d.edge_shift, "finite, |edge_shift| <= 1e-3 m");
    }
    Ok(())
}
