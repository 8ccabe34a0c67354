//! The detector's noise in ADU as the estimators and the Cramér–Rao bound see it.

use super::Sensor;

/// The detector's noise model in ADU, for the NLSQ weights and the Cramér–Rao bound:
/// `var(I) = max(I - bias, 0) / g + (read / g)^2 (+ 1/12 for integer frames)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseModel {
    /// Conversion gain g [e- per ADU].
    pub e_per_adu: f64,
    /// Read noise [e- rms].
    pub read_noise_e: f64,
    /// Electrical offset \[ADU\] (carries no shot noise).
    pub bias_adu: f64,
    /// Photon and dark shot noise present.
    pub shot_noise: bool,
    /// Frames are rounded to integer counts (adds 1/12 ADU² of quantisation noise).
    pub quantised: bool,
}

impl NoiseModel {
    /// The noise model of a sensor's `[detector]` section (integer frames).
    pub fn from_sensor(s: &Sensor) -> NoiseModel {
        let d = &s.detector;
        NoiseModel {
            e_per_adu: d.e_per_adu,
            read_noise_e: if d.read_noise { d.read_noise_e } else { 0.0 },
            bias_adu: d.bias_adu,
            shot_noise: d.shot_noise,
            quantised: true,
        }
    }

    /// ADU² of shot variance per ADU of signal, `1 / g` (0 without shot noise).
    pub fn inv_gain(&self) -> f64 {
        if self.shot_noise {
            1.0 / self.e_per_adu
        } else {
            0.0
        }
    }

    /// Variance that does not depend on the signal: read noise and quantisation \[ADU²\],
    /// never below 1e-3 ADU² so that weights stay finite on noise-free frames.
    pub fn floor_variance(&self) -> f64 {
        let read = self.read_noise_e / self.e_per_adu;
        (read * read + if self.quantised { 1.0 / 12.0 } else { 0.0 }).max(1e-3)
    }

    /// Variance of a pixel whose expected value is `mean` \[ADU²\].
    pub fn variance(&self, mean: f64) -> f64 {
        (mean - self.bias_adu).max(0.0) * self.inv_gain() + self.floor_variance()
    }
}
