//! CPU twin of `shaders/detector.wgsl` (the detector stage), in the shader's shape and f32:
//! bindings (params, gain table, electrons, counts, ideal), one invocation per (frame, pixel).
//!
//! Expected charge `lambda = gain[m] * electrons + dark_e * dark[m]` (the gain table holds a
//! sensor's gain pattern, then its dark pattern); the ideal frame is `lambda / g + bias`
//! \[ADU\] with no draw, rounding or clipping. The noisy frame draws shot noise (Poisson,
//! photon and dark together), adds read noise (Gaussian), converts, rounds and saturates at
//! full scale.
//! Draws are Philox4x32-10 keyed by (seed; frame id, pixel, draw): independent of batching.

use crate::cpu::simd::{array, LANES};
use crate::philox::{box_muller, philox4x32, philox4x32_lanes, uniform};
use crate::stages::detector::{DetectorParams, FLAG_READ, FLAG_SHOT};
use rayon::prelude::*;

/// Below this mean the Poisson draw is exact inversion (`e^-lambda` stays a normal f32, and the
/// GPU flushes subnormals); above, the Cornish–Fisher quantile of a normal draw, which matches
/// the Poisson mean, variance, skewness and kurtosis to O(1/lambda) — see docs/render.md.
pub const POISSON_EXACT_BELOW: f32 = 30.0;

/// Poisson draw of mean `lambda` from uniforms `u` (inversion) or `(u, u2)` (Cornish–Fisher).
#[inline(always)]
pub fn poisson(lambda: f32, u: f32, u2: f32) -> f32 {
    if lambda <= 0.0 {
        return 0.0;
    }
    if lambda < POISSON_EXACT_BELOW {
        // Sequential inversion from the mode keeps the loop short and f32 sums accurate.
        let mut k = 0.0f32;
        let mut p = (-lambda).exp();
        let mut cdf = p;
        while u > cdf && k < 1000.0 {
            k += 1.0;
            p *= lambda / k;
            cdf += p;
        }
        return k;
    }
    cornish_fisher(lambda, u, u2)
}

/// The Cornish–Fisher branch of [`poisson`] (any `lambda > 0`; [`poisson`] takes it from
/// [`POISSON_EXACT_BELOW`]).
#[inline(always)]
fn cornish_fisher(lambda: f32, u: f32, u2: f32) -> f32 {
    let z = box_muller(u, u2);
    let r = lambda.sqrt();
    let z2 = z * z;
    let w = r * z + (z2 - 1.0) / 6.0 + z * (z2 - 3.0) / (24.0 * r) - z * (2.0 * z2 - 5.0) / (36.0 * r);
    (lambda + w + 0.5).floor().max(0.0)
}

/// One invocation: (count, ideal ADU) of pixel `m` in frame `f` of the batch.
/// `gain` and `dark` are the pixel's entries of the gain and dark patterns.
#[inline(always)]
pub fn detector_pixel(p: &DetectorParams, gain: f32, dark: f32, electrons: f32, f: u32, m: u32) -> (u32, f32) {
    let lambda = expected_charge(p, gain, dark, electrons);
    let ideal = ideal_adu(p, lambda);
    if p.flags == 0 {
        let q = (ideal + 0.5).floor().clamp(0.0, p.full_scale);
        return (q as u32, ideal);
    }
    let r = philox4x32([p.first_id + f, m, 0, 0], [p.key0, p.key1]).map(uniform);
    let mut charge = if p.flags & FLAG_SHOT != 0 { poisson(lambda, r[0], r[1]) } else { lambda };
    if p.flags & FLAG_READ != 0 {
        charge += p.read_noise_e * box_muller(r[2], r[3]);
    }
    let adu = (charge * p.inv_e_per_adu + p.bias_adu + 0.5).floor().clamp(0.0, p.full_scale);
    (adu as u32, ideal)
}

/// Expected charge of a pixel [e-]: its gain times the optics' electrons plus its dark charge.
#[inline(always)]
fn expected_charge(p: &DetectorParams, gain: f32, dark: f32, electrons: f32) -> f32 {
    gain * electrons + p.dark_e * dark
}

/// The ideal value [ADU] of an expected charge: no draw, rounding or clipping.
#[inline(always)]
fn ideal_adu(p: &DetectorParams, lambda: f32) -> f32 {
    lambda * p.inv_e_per_adu + p.bias_adu
}

/// The ideal frames alone, [`detector_main`]'s `ideal` bit for bit without the counts: for what
/// needs no noise, such as the Fisher information of the noise-free frame. With the noise on,
/// the counts' draws are about an eighth of a frame's render (445 default-quality frames on one
/// thread: 18.0 -> 16.1 ms); with it off, only their rounding and buffer (18.2 -> 17.7 ms).
pub fn ideal_main(p: &DetectorParams, gain: &[f32], electrons: &[f32], ideal: &mut [f32]) {
    let px = p.pixels as usize;
    let (gain, dark) = gain.split_at(px);
    ideal.par_chunks_mut(px).zip(electrons.par_chunks(px)).for_each(|(i, e)| {
        for m in 0..px {
            i[m] = ideal_adu(p, expected_charge(p, gain[m], dark[m], e[m]));
        }
    });
}

/// The stage over a batch of one sensor, rayon over frames; `gain` is its gain table (gains, then
/// dark factors, `2 * pixels`).
pub fn detector_main(p: &DetectorParams, gain: &[f32], electrons: &[f32], counts: &mut [u32], ideal: &mut [f32]) {
    let px = p.pixels as usize;
    let isa = crate::cpu::simd::Isa::current();
    counts
        .par_chunks_mut(px)
        .zip(ideal.par_chunks_mut(px))
        .enumerate()
        .for_each(|(f, (c, i))| detector_frame(isa, p, gain, &electrons[f * px..(f + 1) * px], f as u32, c, i));
}

crate::cpu::simd::dispatch! {
    /// One frame of [`detector_main`] on a chosen instruction set: [`detector_pixel`] eight
    /// pixels at a time in lanes (Philox rounds, uniforms, [`cornish_fisher`] and the read-noise
    /// normal as element loops over the lanes), the exact inversion of a small mean run per
    /// pixel where a lane needs it. The same operations as [`detector_pixel`] either way (no FMA
    /// contraction; `floor` is exact), so the same counts.
    fn detector_frame(p: &DetectorParams, gain: &[f32], electrons: &[f32], f: u32, counts: &mut [u32], ideal: &mut [f32]) {
        let (gain, dark) = gain.split_at(electrons.len());
        let n = electrons.len();
        let whole = n - n % LANES;
        for m0 in (0..whole).step_by(LANES) {
            let r = m0..m0 + LANES;
            let lanes = detector_lanes(p, &gain[r.clone()], &dark[r.clone()], &electrons[r.clone()], f, m0 as u32);
            for l in 0..LANES {
                (counts[m0 + l], ideal[m0 + l]) = lanes[l];
            }
        }
        for m in whole..n {
            (counts[m], ideal[m]) = detector_pixel(p, gain[m], dark[m], electrons[m], f, m as u32);
        }
    }
}

/// [`detector_pixel`] for the eight pixels `m0..m0 + 8`, bit for bit.
#[inline(always)]
fn detector_lanes(
    p: &DetectorParams,
    gain: &[f32],
    dark: &[f32],
    electrons: &[f32],
    f: u32,
    m0: u32,
) -> [(u32, f32); LANES] {
    // `simd::array` and loops, not `from_fn` and `map`: those may stay out of line, compiled
    // for the baseline only.
    let lambda: [f32; LANES] = array(|l| expected_charge(p, gain[l], dark[l], electrons[l]));
    let ideal: [f32; LANES] = array(|l| ideal_adu(p, lambda[l]));
    let adc = |x: f32| (x + 0.5).floor().clamp(0.0, p.full_scale) as u32;
    if p.flags == 0 {
        return array(|l| (adc(ideal[l]), ideal[l]));
    }
    let counter = [[p.first_id + f; LANES], array(|l| m0 + l as u32), [0; LANES], [0; LANES]];
    let bits = philox4x32_lanes(counter, [p.key0, p.key1]);
    let u: [[f32; LANES]; 4] = array(|j| array(|l| uniform(bits[j][l])));
    let mut charge = lambda;
    if p.flags & FLAG_SHOT != 0 {
        for l in 0..LANES {
            charge[l] = cornish_fisher(lambda[l].max(f32::MIN_POSITIVE), u[0][l], u[1][l]);
        }
        for l in 0..LANES {
            if !(lambda[l] >= POISSON_EXACT_BELOW) {
                charge[l] = poisson(lambda[l], u[0][l], u[1][l]);
            }
        }
    }
    if p.flags & FLAG_READ != 0 {
        for l in 0..LANES {
            charge[l] += p.read_noise_e * box_muller(u[2][l], u[3][l]);
        }
    }
    array(|l| (adc(charge[l] * p.inv_e_per_adu + p.bias_adu), ideal[l]))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both instruction sets of the stage give the counts and ideal values of
    /// [`detector_pixel`] one pixel at a time, bit for bit, over charges from 0 (and negative) to
    /// far above the Poisson switch, with each noise source on and off, on a frame whose length
    /// leaves a tail past the last eight.
    #[test]
    fn instruction_sets_give_the_same_frames() {
        use crate::cpu::simd::Isa;
        let px = 253;
        let mut electrons: Vec<f32> = (0..px).map(|m| (m as f32 * 0.37).powi(3) * (1.0 + (m % 7) as f32)).collect();
        electrons[9] = -50.0; // a negative mean: no charge drawn
        let gain: Vec<f32> = (0..2 * px).map(|k| 0.9 + 0.2 * ((k * 37 % 101) as f32 / 101.0)).collect();
        for flags in [0, FLAG_SHOT, FLAG_READ, FLAG_SHOT | FLAG_READ] {
            let p = DetectorParams {
                inv_e_per_adu: 1.0 / 15.0,
                bias_adu: 40.0,
                read_noise_e: 30.0,
                dark_e: 12.0,
                full_scale: 4095.0,
                key0: 7,
                key1: 9,
                first_id: 3,
                pixels: px as u32,
                n_frames: 1,
                flags,
                gain_offset: 0,
                first_frame: 0,
                n_blocks: 1,
                _pad: [0; 2],
            };
            let run = |isa| {
                let (mut c, mut i) = (vec![0u32; px], vec![0f32; px]);
                detector_frame(isa, &p, &gain, &electrons, 5, &mut c, &mut i);
                (c, i.iter().map(|v| v.to_bits()).collect::<Vec<_>>())
            };
            let one_at_a_time: (Vec<u32>, Vec<u32>) = (0..px)
                .map(|m| {
                    let (q, x) = detector_pixel(&p, gain[m], gain[px + m], electrons[m], 5, m as u32);
                    (q, x.to_bits())
                })
                .unzip();
            assert_eq!(run(Isa::Baseline), one_at_a_time, "flags {flags}");
            assert_eq!(run(Isa::Avx2), one_at_a_time, "flags {flags}");
            let mut alone = vec![0f32; px];
            ideal_main(&p, &gain, &electrons, &mut alone);
            assert_eq!(
                alone.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                one_at_a_time.1,
                "ideal alone, flags {flags}"
            );
        }
        assert!(electrons.iter().any(|&e| e > 1e5) && electrons.iter().filter(|&&e| e < 30.0).count() > 5);
    }

    #[test]
    fn poisson_moments_match_on_both_branches() {
        let key = crate::philox::key(5);
        for lambda in [0.3f32, 4.0, 29.0, 31.0, 99.0, 150.0, 5000.0] {
            let n = 40_000u32;
            let (mut s, mut s2) = (0.0f64, 0.0f64);
            for i in 0..n {
                let u = philox4x32([i, 1, 0, 0], key).map(uniform);
                let k = poisson(lambda, u[0], u[1]) as f64;
                s += k;
                s2 += k * k;
            }
            let mean = s / n as f64;
            let var = s2 / n as f64 - mean * mean;
            let l = lambda as f64;
            // 5 standard errors of the mean and of the variance.
            assert!(
                (mean - l).abs() < 5.0 * (l / n as f64).sqrt() + 0.5 / 12f64.sqrt() / 100.0,
                "lambda {l}: mean {mean}"
            );
            let se_var = l * (2.0 / n as f64).sqrt() * (1.0 + 1.0 / (2.0 * l)).sqrt();
            assert!((var - l).abs() < 5.0 * se_var + 1.0 / 12.0, "lambda {l}: var {var}");
        }
    }

    #[test]
    fn cornish_fisher_branch_has_poisson_skewness() {
        // Third central moment of Poisson is lambda; a plain normal draw would give 0.
        let (key, lambda, n) = (crate::philox::key(8), 50.0f32, 200_000u32);
        let draws: Vec<f64> = (0..n)
            .map(|i| {
                let u = philox4x32([i, 2, 0, 0], key).map(uniform);
                poisson(lambda, u[0], u[1]) as f64
            })
            .collect();
        let mean = draws.iter().sum::<f64>() / n as f64;
        let m3 = draws.iter().map(|k| (k - mean).powi(3)).sum::<f64>() / n as f64;
        let se = (6.0 * (lambda as f64).powi(3) / n as f64).sqrt();
        assert!((m3 - lambda as f64).abs() < 4.0 * se, "third moment {m3}, se {se}");
    }

    #[test]
    fn poisson_small_mean_probabilities() {
        // P(0) = e^-lambda exactly at the inversion's first step.
        let lambda = 2.0f32;
        let p0 = (-lambda).exp();
        assert_eq!(poisson(lambda, p0 * 0.999, 0.5), 0.0);
        assert_eq!(poisson(lambda, p0 * 1.001, 0.5), 1.0);
    }
}
