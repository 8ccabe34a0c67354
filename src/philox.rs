//! Philox4x32-10 counter-based random numbers (Salmon et al., SC'11), bit-identical to
//! `shaders/philox.wgsl`: a draw depends only on (seed, frame id, pixel, draw index), so a frame
//! is the same whatever the backend, batch size, chunking, thread count or shard.

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// High and low halves of the 64-bit product (the WGSL twin builds it from 16-bit halves).
fn mulhilo(a: u32, b: u32) -> (u32, u32) {
    let p = a as u64 * b as u64;
    ((p >> 32) as u32, p as u32)
}

/// Ten rounds of Philox4x32 on `counter` under `key`.
#[inline(always)]
pub fn philox4x32(counter: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let (mut c, mut k) = (counter, key);
    for _ in 0..10 {
        let (hi0, lo0) = mulhilo(M0, c[0]);
        let (hi1, lo1) = mulhilo(M1, c[2]);
        c = [hi1 ^ c[1] ^ k[0], lo1, hi0 ^ c[3] ^ k[1], lo0];
        k = [k[0].wrapping_add(W0), k[1].wrapping_add(W1)];
    }
    c
}

/// A uniform in the open interval (0, 1) from the top 24 bits, exact in f32.
#[inline(always)]
pub fn uniform(x: u32) -> f32 {
    ((x >> 8) as f32 + 0.5) * (1.0 / 16_777_216.0)
}

/// The key of a 64-bit seed.
pub fn key(seed: u64) -> [u32; 2] {
    [seed as u32, (seed >> 32) as u32]
}

/// Four uniforms for (frame, pixel, draw).
pub fn uniforms4(key: [u32; 2], frame: u32, pixel: u32, draw: u32) -> [f32; 4] {
    philox4x32([frame, pixel, draw, 0], key).map(uniform)
}

/// Two standard normals from two uniforms (Box–Muller), in f32 as the shader computes them.
#[inline(always)]
pub fn box_muller(u0: f32, u1: f32) -> (f32, f32) {
    let r = (-2.0 * u0.ln()).sqrt();
    let a = std::f32::consts::TAU * u1;
    (r * a.cos(), r * a.sin())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Known-answer vectors of the Random123 distribution (kat_vectors, philox4x32 10 rounds).
    #[test]
    fn random123_known_answers() {
        assert_eq!(philox4x32([0; 4], [0; 2]), [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]);
        assert_eq!(philox4x32([u32::MAX; 4], [u32::MAX; 2]), [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]);
        assert_eq!(
            philox4x32([0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344], [0xa4093822, 0x299f31d0]),
            [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]
        );
    }

    #[test]
    fn uniforms_are_open_and_unbiased() {
        let k = key(42);
        let (mut sum, mut sum2, n) = (0.0f64, 0.0f64, 100_000u32);
        for i in 0..n {
            let u = uniforms4(k, i, 7, 0);
            for &x in &u {
                assert!(x > 0.0 && x < 1.0);
                sum += x as f64;
                sum2 += (x as f64).powi(2);
            }
        }
        let m = sum / (4 * n) as f64;
        let var = sum2 / (4 * n) as f64 - m * m;
        // Standard error of the mean of 4e5 uniforms is 4.6e-4.
        assert!((m - 0.5).abs() < 2e-3, "{m}");
        assert!((var - 1.0 / 12.0).abs() < 1e-3, "{var}");
    }

    #[test]
    fn box_muller_is_standard_normal() {
        let k = key(9);
        let (mut s, mut s2, mut s4, n) = (0.0f64, 0.0f64, 0.0f64, 50_000u32);
        for i in 0..n {
            let u = uniforms4(k, i, 0, 0);
            let (a, b) = box_muller(u[0], u[1]);
            for z in [a as f64, b as f64] {
                s += z;
                s2 += z * z;
                s4 += z.powi(4);
            }
        }
        let m = (2 * n) as f64;
        assert!((s / m).abs() < 0.02);
        assert!((s2 / m - 1.0).abs() < 0.03);
        assert!((s4 / m - 3.0).abs() < 0.15, "kurtosis {}", s4 / m);
    }
}
