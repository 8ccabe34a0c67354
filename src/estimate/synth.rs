//! Model-matched frames: the NLSQ's own image model (four Gaussians sampled at pixel centres,
//! eq 2.17–2.19, widths from a [`WidthModel`]) at the true peak positions of a sun vector, plus
//! a constant background, with optional Poisson shot noise and Gaussian read noise in
//! electrons. They are what the Cramér–Rao comparison and the 1e-4 px recovery checks need: frames
//! where the estimator's model is exactly right, so only noise (or nothing) separates the
//! estimate from the truth. Physically rendered frames come from [`crate::render`].

use super::width_model::WidthModel;
use super::NoiseModel;
use crate::detect::Layout;
use crate::sensor::{GeometryError, Sensor};
use rand::Rng;
use rand_distr::{Distribution, Normal, Poisson};

/// What a model-matched frame looks like.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthSpec {
    /// Peak height above the background at normal incidence \[ADU\]; scaled by the sun's
    /// cosine (the renderer's peaks are ~2700 ADU at the boresight).
    pub amplitude_adu: f64,
    /// Background level \[ADU\] (bias + dark + stray in a rendered frame).
    pub background_adu: f64,
    /// Peak widths.
    pub width: WidthModel,
}

impl Default for SynthSpec {
    fn default() -> Self {
        SynthSpec { amplitude_adu: 2700.0, background_adu: 70.0, width: WidthModel::default() }
    }
}

/// The truth of one model-matched frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthTruth {
    /// Chip-1 coordinates `[u_x1, u_x2, u_y1, u_y2]`.
    pub u: [f64; 4],
    /// Pixel coordinates `[m_x1, m_x2, m_y1, m_y2]`.
    pub m: [f64; 4],
    /// Peak heights `a1..a4` \[ADU\].
    pub amp: [f64; 4],
}

/// The truth for sun vector `s0`: the forward model's peaks and `amplitude × s0z` heights.
pub fn truth(sensor: &Sensor, spec: &SynthSpec, s0: [f64; 3]) -> Result<SynthTruth, GeometryError> {
    let layout = Layout::new(sensor);
    let set = sensor.forward(s0)?;
    let m = set.positions();
    let u = std::array::from_fn(|k| layout.u_of_m(Layout::family(k), m[k]));
    let s = sensor.check_sun(s0)?;
    Ok(SynthTruth { u, m, amp: [spec.amplitude_adu * s[2]; 4] })
}

/// Expected value of every pixel \[ADU\]: background plus the four sampled Gaussians, each pixel
/// at its chip-1 coordinate, each pair sharing the width of its first peak's position (eq 3.7).
pub fn expected_frame(layout: &Layout, width: &WidthModel, u: [f64; 4], amp: [f64; 4], bg: f64) -> Vec<f64> {
    (0..layout.pixels)
        .map(|k| {
            let mut v = bg;
            for (j, (&uj, &aj)) in u.iter().zip(&amp).enumerate() {
                let f = Layout::family(j);
                let sigma = width.family(f).sigma(u[2 * f]);
                let e = layout.u_of_pixel(f, k) - uj;
                v += aj * (-0.5 * e * e / (sigma * sigma)).exp();
            }
            v
        })
        .collect()
}

/// One noisy draw of `expected` \[ADU\]: Poisson electrons of the signal above bias, Gaussian
/// read noise, converted back to ADU; rounded to counts when the model is quantised.
pub fn draw(expected: &[f64], noise: &NoiseModel, rng: &mut impl Rng) -> Vec<f32> {
    let g = noise.e_per_adu;
    let read = Normal::new(0.0, noise.read_noise_e.max(0.0)).expect("finite read noise");
    expected
        .iter()
        .map(|&mu| {
            let lambda = ((mu - noise.bias_adu) * g).max(0.0);
            let e = if noise.shot_noise && lambda > 0.0 {
                Poisson::new(lambda).map(|p| p.sample(rng)).unwrap_or(lambda)
            } else {
                lambda
            };
            let adu = (e + read.sample(rng)) / g + noise.bias_adu;
            (if noise.quantised { adu.round() } else { adu }) as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn draws_have_the_model_variance() {
        let noise =
            NoiseModel { e_per_adu: 15.0, read_noise_e: 30.0, bias_adu: 40.0, shot_noise: true, quantised: false };
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        for mu in [60.0, 500.0, 2700.0] {
            let n = 20_000;
            let d = draw(&vec![mu; n], &noise, &mut rng);
            let mean = d.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
            let var = d.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let want = noise.variance(mu);
            assert!((mean - mu).abs() < 5.0 * (want / n as f64).sqrt(), "{mu}: mean {mean}");
            assert!((var / want - 1.0).abs() < 0.05, "{mu}: var {var} vs {want}");
        }
    }

    #[test]
    fn expected_frame_peaks_at_the_truth() {
        let s = Sensor::ss411();
        let t = truth(&s, &SynthSpec::default(), [0.1, -0.2, 1.0]).unwrap();
        let f = expected_frame(&Layout::new(&s), &WidthModel::default(), t.u, t.amp, 70.0);
        for &m in &t.m {
            let k = m.round() as usize;
            assert!(f[k] > 70.0 + 0.6 * t.amp[0], "{m}: {}", f[k]);
        }
    }
}
