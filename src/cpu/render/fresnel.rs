//! Scalar Fresnel diffraction by one slit, for the optics stage's `diffraction = "fresnel"`, in
//! f64 (shaders/render.wgsl has the same steps in f32): the Fresnel integrals, the single-slit
//! pattern across a strip, and its integral over a pixel's chords.
//!
//! A slit of width `w` lit by a plane wave casts, a distance `L` behind it in glass (wavelength
//! `lambda / n`), the pattern `I(q) = ((C(u2) - C(u1))^2 + (S(u2) - S(u1))^2) / 2`, `u = (edge - q)
//! / s`, `s = sqrt(lambda L_eff / (2 n))`, relative to the open beam (Born & Wolf §8.7.3).
//! Oblique light: `L = depth h / cos(theta_r)` along the ray, and the across-strip coordinate on
//! the array meets the wavefront at the angle whose tangent is the ray's slope `t` across the
//! strip, so the quadratic phase of the Fresnel kernel in array coordinates carries `cos^2`:
//! `L_eff = L (1 + t^2)` (docs/render.md). The pattern is energy-preserving: `∫ I dq = w`.

// Cephes' and the Gauss–Legendre coefficients are kept as published, beyond f64's digits.
#![allow(clippy::excessive_precision)]

/// Half-width of the pattern that is integrated, beyond each geometric edge, in Fresnel scales
/// `s`. Each edge's wave falls as `1 / (2 pi^2 u^2)` in the shadow, so the light left out is
/// `s / (pi^2 w) (1/K + 1/(K + w/s))` of the strip's (0.35 % for `s` = 30 um, `w` = 140 um;
/// tests/diffraction.rs). Keep in sync with `FRESNEL_WINDOW` in shaders/render.wgsl.
pub const FRESNEL_WINDOW: f64 = 10.0;

/// Most Gauss–Legendre panels on one smooth piece of a strip integral (keep in sync with
/// `MAX_PANELS` in shaders/render.wgsl, where they are unrolled: no loop back edges).
pub const MAX_PANELS: usize = 4;

/// Panels a piece `[c, d]` of a strip `w` wide gets at Fresnel scale `s`: one for each fringe.
/// The pattern's fastest oscillation, the beat of the two edges' waves (and, inside the strip,
/// each edge's wave against the geometric one at most `w` from it), has phase rate
/// `pi w / s^2`: `w (d - c) / (2 s^2)` fringes, at most [`MAX_PANELS`]. The shadow of one edge
/// alone does not oscillate.
pub fn panels(c: f64, d: f64, w: f64, s: f64) -> usize {
    if !(s > 0.0) {
        return 1;
    }
    (w * (d - c) / (2.0 * s * s)).ceil().clamp(1.0, MAX_PANELS as f64) as usize
}

/// Gauss–Legendre nodes (positive half) and weights of the 8-point rule on [-1, 1].
const GL8: [(f64, f64); 4] = [
    (0.183_434_642_495_649_8, 0.362_683_783_378_362_0),
    (0.525_532_409_916_329_0, 0.313_706_645_877_887_3),
    (0.796_666_477_413_626_7, 0.222_381_034_453_374_5),
    (0.960_289_856_497_536_3, 0.101_228_536_290_376_3),
];

/// Horner evaluation of `c[0] x^(n-1) + ... + c[n-1]`.
fn poly(c: &[f64], x: f64) -> f64 {
    c.iter().fold(0.0, |acc, &k| acc * x + k)
}

/// The Fresnel integrals `(C(x), S(x))`, `C(x) = ∫_0^x cos(pi t^2 / 2) dt`, `S` with `sin`
/// (Abramowitz & Stegun 7.3.1, 7.3.2). Rational approximations of Cephes' `fresnl`
/// (S. L. Moshier): below `x^2 = 2.5625` in `x^4`; above, through the auxiliary functions `f`,
/// `g` (A&S 7.3.5, 7.3.6) in `1 / (pi x^2)^2`: `C = 1/2 + f sin(pi x^2/2) - g cos(pi x^2/2)`.
/// Relative error about 2e-15. Odd in `x`.
pub fn fresnel_integrals(x: f64) -> (f64, f64) {
    let ax = x.abs();
    let x2 = ax * ax;
    let (c, s) = if x2 < 2.5625 {
        let t = x2 * x2;
        let s = ax * x2 * poly(&SN, t) / poly(&SD, t);
        let c = ax * poly(&CN, t) / poly(&CD, t);
        (c, s)
    } else if ax > 36974.0 {
        (0.5, 0.5)
    } else {
        let t = std::f64::consts::PI * x2;
        let u = 1.0 / (t * t);
        let f = 1.0 - u * poly(&FN, u) / poly(&FD, u);
        let g = poly(&GN, u) / (t * poly(&GD, u));
        let (sn, cs) = (std::f64::consts::FRAC_PI_2 * x2).sin_cos();
        let pt = std::f64::consts::PI * ax;
        (0.5 + (f * sn - g * cs) / pt, 0.5 - (f * cs + g * sn) / pt)
    };
    if x < 0.0 {
        (-c, -s)
    } else {
        (c, s)
    }
}

// Cephes fresnl coefficients, highest power first (keep in sync with shaders/render.wgsl).
const SN: [f64; 6] = [
    -2.991_819_194_010_198_537_26e3,
    7.088_400_452_577_385_768_63e5,
    -6.297_414_862_058_625_065_37e7,
    2.548_908_805_733_763_591_04e9,
    -4.429_795_180_596_977_791_03e10,
    3.180_162_978_765_678_179_86e11,
];
const SD: [f64; 7] = [
    1.0,
    2.813_762_688_899_943_156_96e2,
    4.558_478_108_065_325_816_75e4,
    5.173_438_887_700_964_007_30e6,
    4.193_202_458_981_112_311_29e8,
    2.244_117_956_453_409_209_40e10,
    6.073_663_894_900_846_390_49e11,
];
const CN: [f64; 6] = [
    -4.988_431_145_735_735_486_51e-8,
    9.504_280_628_298_596_051_34e-6,
    -6.451_914_356_839_650_509_62e-4,
    1.888_433_193_967_038_500_64e-2,
    -2.055_259_009_550_138_917_93e-1,
    9.999_999_999_999_999_988_22e-1,
];
const CD: [f64; 7] = [
    3.999_829_689_724_959_803_67e-12,
    9.154_392_157_746_574_787_99e-10,
    1.250_018_624_795_988_214_74e-7,
    1.222_627_890_241_790_309_97e-5,
    8.680_295_429_417_843_006_06e-4,
    4.121_420_907_221_997_929_36e-2,
    1.000_000_000_000_000_001_18e0,
];
const FN: [f64; 10] = [
    4.215_435_550_436_775_465_06e-1,
    1.434_079_197_807_588_852_61e-1,
    1.152_209_550_735_857_588_35e-2,
    3.450_179_397_825_740_279_00e-4,
    4.636_137_492_878_673_220_88e-6,
    3.055_689_837_902_576_058_27e-8,
    1.023_045_141_649_072_334_65e-10,
    1.720_107_432_681_618_288_79e-13,
    1.342_832_762_330_627_589_25e-16,
    3.763_297_112_699_878_890_06e-20,
];
const FD: [f64; 11] = [
    1.0,
    7.515_863_983_533_789_471_75e-1,
    1.168_889_258_591_913_821_42e-1,
    6.440_515_265_088_586_110_05e-3,
    1.559_344_091_641_530_208_73e-4,
    1.846_275_673_489_305_458_70e-6,
    1.126_992_247_639_990_352_61e-8,
    3.601_400_295_893_713_704_04e-11,
    5.887_545_336_215_784_100_10e-14,
    4.520_014_340_741_297_014_96e-17,
    1.254_432_370_900_112_643_84e-20,
];
const GN: [f64; 11] = [
    5.044_420_736_433_832_658_87e-1,
    1.971_028_335_255_234_117_09e-1,
    1.876_485_840_925_752_492_93e-2,
    6.840_793_809_153_930_901_72e-4,
    1.151_388_261_118_842_809_31e-5,
    9.828_524_436_884_222_238_54e-8,
    4.453_444_158_617_501_447_38e-10,
    1.082_680_411_390_208_703_18e-12,
    1.375_554_606_332_617_998_68e-15,
    8.363_544_356_306_774_215_31e-19,
    1.869_587_101_627_832_351_06e-22,
];
const GD: [f64; 12] = [
    1.0,
    1.474_957_599_251_283_245_29e0,
    3.377_489_891_200_199_704_51e-1,
    2.536_037_414_203_387_951_22e-2,
    8.146_791_071_843_061_790_49e-4,
    1.275_450_756_677_291_187_02e-5,
    1.043_145_896_575_719_905_85e-7,
    4.606_807_281_465_204_282_11e-10,
    1.102_732_150_662_402_707_57e-12,
    1.387_965_312_595_788_712_58e-15,
    8.391_588_162_831_187_073_63e-19,
    1.869_587_101_627_832_363_42e-22,
];

/// The single-slit pattern at `q` of a strip with geometric edges `ql < qr` and Fresnel scale
/// `s > 0`, relative to the open beam: `((C(u2) - C(u1))^2 + (S(u2) - S(u1))^2) / 2`,
/// `u1 = (ql - q) / s`, `u2 = (qr - q) / s` (→ 1 deep inside a wide strip, 1/4 at an edge).
pub fn slit_intensity(q: f64, ql: f64, qr: f64, s: f64) -> f64 {
    let (c1, s1) = fresnel_integrals((ql - q) / s);
    let (c2, s2) = fresnel_integrals((qr - q) / s);
    0.5 * ((c2 - c1).powi(2) + (s2 - s1).powi(2))
}

/// The pixel's active rectangle as a strip sees it: the strip's across axis `a` and along axis
/// `b` on the rectangle's axes u (half length `hl`) and v (half height `hh`): `au = a·u`, ...
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Footprint {
    pub au: f64,
    pub av: f64,
    pub bu: f64,
    pub bv: f64,
    pub hl: f64,
    pub hh: f64,
}

impl Footprint {
    /// For an x strip (narrow in x, long in y) of a pixel turned by psi.
    pub fn x_strip(cos_psi: f64, sin_psi: f64, hl: f64, hh: f64) -> Footprint {
        Footprint { au: cos_psi, av: -sin_psi, bu: sin_psi, bv: cos_psi, hl, hh }
    }

    /// For a y strip (narrow in y, long in x).
    pub fn y_strip(cos_psi: f64, sin_psi: f64, hl: f64, hh: f64) -> Footprint {
        Footprint { au: sin_psi, av: cos_psi, bu: cos_psi, bv: -sin_psi, hl, hh }
    }

    /// The rectangle's across extent `[-e, e]` and its inner corners `±e2`: the chord is linear
    /// on `[-e, -e2]`, `[-e2, e2]` and `[e2, e]`.
    pub fn extent(&self) -> (f64, f64) {
        let (a, b) = (self.hl * self.au.abs(), self.hh * self.av.abs());
        (a + b, (a - b).abs())
    }

    /// Length of the rectangle's chord along the strip at across coordinate `q`, within the
    /// along interval `[t0, t1]`.
    pub fn chord(&self, q: f64, t0: f64, t1: f64) -> f64 {
        let slab = |a: f64, b: f64, h: f64| {
            let (m, r) = (-q * a / b, h / b.abs());
            (m - r, m + r)
        };
        let (lo1, hi1) = slab(self.au, self.bu, self.hl);
        let (lo2, hi2) = slab(self.av, self.bv, self.hh);
        (hi1.min(hi2).min(t1) - lo1.max(lo2).max(t0)).max(0.0)
    }
}

/// 8-point Gauss–Legendre rule of `f` over `[a, b]`.
fn gauss8(a: f64, b: f64, f: impl Fn(f64) -> f64) -> f64 {
    let (m, r) = (0.5 * (a + b), 0.5 * (b - a));
    r * GL8.iter().map(|&(x, w)| w * (f(m - r * x) + f(m + r * x))).sum::<f64>()
}

/// `∫ I(q) chord(q) dq`: a strip's lit "area" of one pixel with diffraction, the strip's edges
/// `ql < qr` across it and the along interval `[t0, t1]` in coordinates relative to the pixel
/// centre, Fresnel scale `s` (0: the geometric box, exactly). The integrand is cut into pieces
/// where it is smooth: the chord's three linear parts, each cut again at the two geometric edges
/// and truncated to the window `[ql - K s, qr + K s]` (K = [`FRESNEL_WINDOW`]); an 8-point
/// Gauss–Legendre rule on each piece.
pub fn strip_integral(f: &Footprint, ql: f64, qr: f64, s: f64, t0: f64, t1: f64) -> f64 {
    let (e, e2) = f.extent();
    let win = FRESNEL_WINDOW * s;
    let (lo, hi) = ((-e).max(ql - win), e.min(qr + win));
    if !(lo < hi && t0 < t1) {
        return 0.0;
    }
    let breaks = [-e, -e2, e2, e];
    let mut sum = 0.0;
    for k in 0..3 {
        let (a, b) = (breaks[k].max(lo), breaks[k + 1].min(hi));
        if !(a < b) {
            continue;
        }
        for (j, (c, d)) in [(a, b.min(ql)), (a.max(ql), b.min(qr)), (a.max(qr), b)].into_iter().enumerate() {
            if !(c < d) {
                continue;
            }
            if s > 0.0 {
                let n = panels(c, d, qr - ql, s);
                let h = (d - c) / n as f64;
                for k in 0..n {
                    let b = if k + 1 == n { d } else { c + (k + 1) as f64 * h };
                    sum += gauss8(c + k as f64 * h, b, |q| slit_intensity(q, ql, qr, s) * f.chord(q, t0, t1));
                }
            } else if j == 1 {
                sum += gauss8(c, d, |q| f.chord(q, t0, t1));
            }
        }
    }
    sum
}

/// Fresnel scale `s = sqrt(lambda_g L (1 + t^2) / 2)` of a strip for glass wavelength
/// `lambda_g`, path length `L` along the ray and the ray's slope `t` across the strip.
pub fn fresnel_scale(lambda_g: f64, path: f64, t: f64) -> f64 {
    (0.5 * lambda_g * path * (1.0 + t * t)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fresnel_integrals_limits_and_symmetry() {
        assert_eq!(fresnel_integrals(0.0), (0.0, 0.0));
        let (c, s) = fresnel_integrals(1e4);
        assert!((c - 0.5).abs() < 1e-4 && (s - 0.5).abs() < 1e-4);
        let (c1, s1) = fresnel_integrals(1.3);
        let (c2, s2) = fresnel_integrals(-1.3);
        assert_eq!((c1, s1), (-c2, -s2));
    }

    #[test]
    fn the_geometric_box_is_integrated_exactly() {
        let psi = 0.8f64;
        let f = Footprint::x_strip(psi.cos(), psi.sin(), 27.75, 31.75);
        let (e, _) = f.extent();
        // The whole rectangle inside a wide strip: its area.
        let a = strip_integral(&f, -2.0 * e, 2.0 * e, 0.0, -1e3, 1e3);
        assert!((a - 4.0 * 27.75 * 31.75).abs() < 1e-9 * a, "{a}");
    }
}
