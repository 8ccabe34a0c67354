//! Philox4x32-10 counter-based random numbers (Salmon et al., SC'11), bit-identical to
//! `shaders/philox.wgsl`: a draw depends only on (seed, frame id, pixel, draw index), so a frame
//! is the same whatever the backend, batch size, chunking, thread count or shard.

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// High and low halves of the 64-bit product (the WGSL twin builds it from 16-bit halves).
#[inline(always)]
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

/// [`philox4x32`] on eight counters at once, word `j` of lane `l` in `counter[j][l]`: the same
/// rounds as element loops over the lanes, which compile to vector multiplies (the 64-bit
/// products of `vpmuludq`) in an AVX2 clone. The same words as eight calls.
#[inline(always)]
pub fn philox4x32_lanes<const L: usize>(counter: [[u32; L]; 4], key: [u32; 2]) -> [[u32; L]; 4] {
    let mut c = counter;
    let mut k = key;
    for _ in 0..10 {
        let mut next = [[0u32; L]; 4];
        for l in 0..L {
            let (hi0, lo0) = mulhilo(M0, c[0][l]);
            let (hi1, lo1) = mulhilo(M1, c[2][l]);
            next[0][l] = hi1 ^ c[1][l] ^ k[0];
            next[1][l] = lo1;
            next[2][l] = hi0 ^ c[3][l] ^ k[1];
            next[3][l] = lo0;
        }
        c = next;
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

/// `ln x` for a positive normal f32 (every [`uniform`]), within 1 ulp (Cephes' `logf`: `x =
/// m 2^e` with `m` in `[sqrt(1/2), sqrt 2)`, a degree-9 polynomial in `m - 1`, `e ln 2` in two
/// parts). Plain f32 operations, never fused, and no branch (the mantissa fold is a select), so
/// the lanes of [`crate::cpu::detector`] give its bits and every platform the same noise; a
/// libm `logf` differs between C libraries. Zero, negative, subnormal and non-finite inputs are
/// outside its domain (no [`uniform`] is one).
#[inline(always)]
#[allow(clippy::excessive_precision)] // the coefficients as published
pub fn ln(x: f32) -> f32 {
    const P: [f32; 9] = [
        7.037_683_6e-2,
        -1.151_461_0e-1,
        1.167_699_9e-1,
        -1.242_014_1e-1,
        1.424_932_3e-1,
        -1.666_805_8e-1,
        2.000_071_5e-1,
        -2.499_999_4e-1,
        3.333_333_1e-1,
    ];
    let b = x.to_bits();
    let m = f32::from_bits(b & 0x007f_ffff | 0x3f80_0000); // in [1, 2)
    let big = m > std::f32::consts::SQRT_2;
    let f = if big { 0.5 * m } else { m } - 1.0;
    let e = ((b >> 23) as i32 - 127 + big as i32) as f32;
    let z = f * f;
    let p = P.iter().fold(0.0, |acc, &c| acc * f + c);
    let y = f * z * p + e * -2.121_944_4e-4 - 0.5 * z;
    f + y + e * 0.693_359_4
}

/// `cos 2πu` for `u` in `[0, 1]` (every [`uniform`]), within 2e-7 absolutely: the turn folded
/// exactly to `|r| <= 1/8` of a quadrant (Sterbenz: each subtraction is exact), then Cephes'
/// `sinf`/`cosf` polynomials on `|2πr| <= π/4`. Branch-free and unfused, as [`ln`]; the
/// argument is taken in turns so no `2π` reduction error enters.
#[inline(always)]
#[allow(clippy::excessive_precision)] // the coefficients as published
pub fn cos_turns(u: f32) -> f32 {
    let a = if u > 0.5 { 1.0 - u } else { u }; // cos 2πu = cos 2π(1 - u); a in [0, 1/2]
    let q = if a > 0.375 {
        2.0
    } else if a > 0.125 {
        1.0
    } else {
        0.0
    };
    let x = (a - 0.25 * q) * std::f32::consts::TAU;
    let x2 = x * x;
    let sin = x + x * x2 * ((-1.951_529_6e-4 * x2 + 8.332_160_9e-3) * x2 - 1.666_665_5e-1);
    let cos = 1.0 - 0.5 * x2 + x2 * x2 * ((2.443_315_7e-5 * x2 - 1.388_731_6e-3) * x2 + 4.166_664_6e-2);
    // cos(x + q π/2): q = 0 cos, 1 -sin, 2 -cos.
    if q == 1.0 {
        -sin
    } else if q == 2.0 {
        -cos
    } else {
        cos
    }
}

/// A standard normal from two uniforms (the cosine branch of Box–Muller), in f32 through [`ln`]
/// and [`cos_turns`], as the shader computes it.
#[inline(always)]
pub fn box_muller(u0: f32, u1: f32) -> f32 {
    (-2.0 * ln(u0)).sqrt() * cos_turns(u1)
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

    /// Eight counters in lanes give the words of eight single calls.
    #[test]
    fn lanes_give_the_single_calls_words() {
        let key = [0xa409_3822, 0x299f_31d0];
        let counter: [[u32; 8]; 4] = std::array::from_fn(|j| {
            std::array::from_fn(|l| (j as u32 + 1).wrapping_mul(0x9e37_79b9) ^ (l as u32 * 7919))
        });
        let lanes = philox4x32_lanes(counter, key);
        for l in 0..8 {
            let one = philox4x32(std::array::from_fn(|j| counter[j][l]), key);
            assert_eq!(one, std::array::from_fn(|j| lanes[j][l]), "lane {l}");
        }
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
        let (mut s, mut s2, mut s4, n) = (0.0f64, 0.0f64, 0.0f64, 100_000u32);
        for i in 0..n {
            let u = uniforms4(k, i, 0, 0);
            let z = box_muller(u[0], u[1]) as f64;
            s += z;
            s2 += z * z;
            s4 += z.powi(4);
        }
        let m = n as f64;
        assert!((s / m).abs() < 0.02);
        assert!((s2 / m - 1.0).abs() < 0.03);
        assert!((s4 / m - 3.0).abs() < 0.15, "kurtosis {}", s4 / m);
    }

    /// Units in the last place of `want`'s f32 neighbourhood between `got` and `want`.
    fn ulps(got: f32, want: f64) -> f64 {
        let w = want as f32;
        let ulp = (w.abs().next_up() - w.abs()) as f64;
        (got as f64 - want).abs() / ulp
    }

    /// Every uniform the generator can give (all 2^24), against f64 libm: `ln` within 1 ulp, and
    /// (on a coarser grid) the same bound across the normal range beyond the uniforms.
    #[test]
    fn ln_is_within_an_ulp_of_the_f64_logarithm() {
        let mut worst = 0.0f64;
        for k in 0..1u32 << 24 {
            let u = uniform(k << 8);
            worst = worst.max(ulps(ln(u), (u as f64).ln()));
        }
        assert!(worst <= 1.0, "worst {worst} ulp over the uniforms");
        let mut worst = 0.0f64;
        for b in (0x0080_0000u32..0x7f80_0000).step_by(997) {
            let x = f32::from_bits(b);
            let want = (x as f64).ln();
            if want.abs() > 1e-30 {
                worst = worst.max(ulps(ln(x), want));
            }
        }
        assert!(worst <= 1.0, "worst {worst} ulp over the normal range");
        // Exact where the logarithm is exactly representable from the exponent alone.
        assert_eq!(ln(1.0), 0.0);
    }

    /// `cos_turns` over every uniform against f64 `cos(2πu)`: within 2e-7 absolutely and 2 ulp
    /// where `|cos| > 1/2`, and symmetric about the half turn; the quadrant points exact.
    #[test]
    fn cos_turns_matches_the_f64_cosine_at_every_uniform() {
        let (mut abs, mut rel) = (0.0f64, 0.0f64);
        for k in 0..1u32 << 24 {
            let u = uniform(k << 8);
            let want = (std::f64::consts::TAU * u as f64).cos();
            let got = cos_turns(u);
            abs = abs.max((got as f64 - want).abs());
            if want.abs() > 0.5 {
                rel = rel.max(ulps(got, want));
            }
        }
        assert!(abs < 2e-7 && rel <= 2.0, "worst {abs:e} absolute, {rel} ulp");
        for (u, c) in [(0.0, 1.0), (0.25, 0.0), (0.5, -1.0), (0.75, 0.0), (1.0, 1.0)] {
            assert_eq!(cos_turns(u), c, "cos_turns({u})");
        }
        assert_eq!(cos_turns(0.3).to_bits(), cos_turns(0.7).to_bits());
    }
}
