//! Eight f32 lanes for the CPU twins that run frames as invocations, and the runtime choice of
//! the instructions they compile to.
//!
//! [`F32x8`] is a plain `[f32; 8]` whose operations are element loops the compiler turns into
//! vector instructions: every operation is `#[inline(always)]`, so a kernel is vectorised for
//! whatever target features the function it is inlined into carries. [`dispatch!`] compiles a
//! kernel twice, once for the build's baseline (SSE2 on x86-64: two 4-lane halves) and once with
//! AVX2 + FMA enabled (one 8-lane register), and picks one at run time from the CPU
//! (`is_x86_feature_detected!`, cached by std), so one portable binary runs at the pace of the
//! machine it is on. No operation contracts to a fused multiply-add and the exponential is a
//! polynomial of the same operations, so both instruction sets give bit-identical lanes
//! (`tests` below, and the lanes parity tests, run both).
//!
//! Masks are lanes of all-ones or all-zeros bits, as the GPU's `select` and SSE compares.

use std::ops::{Add, AddAssign, BitAnd, BitAndAssign, BitOr, Div, Mul, MulAssign, Neg, Not, Sub, SubAssign};

/// Lanes per vector: one AVX register of f32.
pub const LANES: usize = 8;

/// Eight f32 lanes (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[repr(C, align(32))]
pub struct F32x8([f32; LANES]);

const TRUE: u32 = !0;

// Plain loops, not `std::array::from_fn`: a generic helper the compiler declines to inline is
// compiled once, for the baseline, and would drop the AVX2 clone back to SSE2 halves.
#[inline(always)]
fn map(a: F32x8, f: impl Fn(f32) -> f32) -> F32x8 {
    let mut o = [0.0; LANES];
    for i in 0..LANES {
        o[i] = f(a.0[i]);
    }
    F32x8(o)
}

#[inline(always)]
fn zip(a: F32x8, b: F32x8, f: impl Fn(f32, f32) -> f32) -> F32x8 {
    let mut o = [0.0; LANES];
    for i in 0..LANES {
        o[i] = f(a.0[i], b.0[i]);
    }
    F32x8(o)
}

#[inline(always)]
fn bits(a: F32x8, b: F32x8, f: impl Fn(u32, u32) -> u32) -> F32x8 {
    zip(a, b, |x, y| f32::from_bits(f(x.to_bits(), y.to_bits())))
}

#[inline(always)]
fn mask(c: bool) -> f32 {
    f32::from_bits(if c { TRUE } else { 0 })
}

impl F32x8 {
    /// All lanes 0.
    pub const ZERO: F32x8 = F32x8([0.0; LANES]);

    /// Every lane `v`.
    #[inline(always)]
    pub fn splat(v: f32) -> F32x8 {
        F32x8([v; LANES])
    }

    /// The lanes as an array.
    #[inline(always)]
    pub fn to_array(self) -> [f32; LANES] {
        self.0
    }

    /// Lane `l` is `f(l)` (a loop that inlines into the instruction set's clone).
    #[inline(always)]
    pub fn from_fn(f: impl Fn(usize) -> f32) -> F32x8 {
        F32x8(array(f))
    }

    /// The mask set in lanes `l` where `f(l)`.
    #[inline(always)]
    pub fn mask_from_fn(f: impl Fn(usize) -> bool) -> F32x8 {
        F32x8(array(|l| mask(f(l))))
    }

    /// A mask's lanes as booleans.
    #[inline(always)]
    pub fn lanes(self) -> [bool; LANES] {
        self.0.map(|v| v.to_bits() != 0)
    }

    /// Mask of lanes where `self > o` (and so on below; false where either is NaN).
    #[inline(always)]
    pub fn cmp_gt(self, o: impl Into<F32x8>) -> F32x8 {
        zip(self, o.into(), |a, b| mask(a > b))
    }
    #[inline(always)]
    pub fn cmp_ge(self, o: impl Into<F32x8>) -> F32x8 {
        zip(self, o.into(), |a, b| mask(a >= b))
    }
    #[inline(always)]
    pub fn cmp_lt(self, o: impl Into<F32x8>) -> F32x8 {
        zip(self, o.into(), |a, b| mask(a < b))
    }
    #[inline(always)]
    pub fn cmp_le(self, o: impl Into<F32x8>) -> F32x8 {
        zip(self, o.into(), |a, b| mask(a <= b))
    }
    #[inline(always)]
    pub fn cmp_eq(self, o: impl Into<F32x8>) -> F32x8 {
        zip(self, o.into(), |a, b| mask(a == b))
    }

    /// `self` is a mask: `t` where set, `f` elsewhere.
    #[inline(always)]
    pub fn blend(self, t: F32x8, f: F32x8) -> F32x8 {
        let mut o = [0.0; LANES];
        for i in 0..LANES {
            let m = self.0[i].to_bits();
            o[i] = f32::from_bits((m & t.0[i].to_bits()) | (!m & f.0[i].to_bits()));
        }
        F32x8(o)
    }

    /// Whether any lane of a mask is set.
    #[inline(always)]
    pub fn any(self) -> bool {
        self.0.iter().fold(0, |m, v| m | v.to_bits()) != 0
    }

    /// Whether every lane of a mask is set.
    #[inline(always)]
    pub fn all(self) -> bool {
        self.0.iter().fold(TRUE, |m, v| m & v.to_bits()) == TRUE
    }

    /// Bit `i` set where lane `i` of a mask is (SSE's `movmskps`).
    #[inline(always)]
    pub fn bitmask(self) -> u32 {
        // The lane loop (kept for other targets) compiles to a dozen shifts and ORs on AVX2: the
        // compiler does not see the sign-bit gather. `movmskps` on each half is two instructions.
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_loadu_ps, _mm_movemask_ps};
            // SAFETY: SSE is in x86-64's baseline; the loads read the eight lanes of `self`.
            let (lo, hi) = unsafe {
                let p = self.0.as_ptr();
                (_mm_movemask_ps(_mm_loadu_ps(p)), _mm_movemask_ps(_mm_loadu_ps(p.add(4))))
            };
            (lo | hi << 4) as u32
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let mut m = 0;
            for i in 0..LANES {
                m |= (self.0[i].to_bits() >> 31) << i;
            }
            m
        }
    }

    /// Mask of lanes holding an integer, for lanes of magnitude below 2^22 (elsewhere: false
    /// or true as rounding falls; callers bound the range first).
    #[inline(always)]
    pub fn is_integer(self) -> F32x8 {
        const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23
        map(self, |a| mask((a + ROUND) - ROUND == a))
    }

    /// Largest lane.
    #[inline(always)]
    pub fn max_lane(self) -> f32 {
        self.0.iter().fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m })
    }

    /// Smallest lane.
    #[inline(always)]
    pub fn min_lane(self) -> f32 {
        self.0.iter().fold(f32::INFINITY, |m, &v| if v < m { v } else { m })
    }

    /// Per lane `self > o ? self : o` (SSE's `maxps`; `o` where either is NaN).
    #[inline(always)]
    pub fn max(self, o: F32x8) -> F32x8 {
        zip(self, o, |a, b| if a > b { a } else { b })
    }

    /// Per lane `self < o ? self : o` (SSE's `minps`).
    #[inline(always)]
    pub fn min(self, o: F32x8) -> F32x8 {
        zip(self, o, |a, b| if a < b { a } else { b })
    }

    #[inline(always)]
    pub fn abs(self) -> F32x8 {
        map(self, |a| f32::from_bits(a.to_bits() & 0x7fff_ffff))
    }

    #[inline(always)]
    pub fn sqrt(self) -> F32x8 {
        map(self, f32::sqrt)
    }

    /// Mask of finite lanes.
    #[inline(always)]
    pub fn is_finite(self) -> F32x8 {
        map(self, |a| mask(a.is_finite()))
    }

    /// `self * m + a`, rounded twice: never fused, so that every instruction set gives the same
    /// lanes.
    #[inline(always)]
    pub fn mul_add(self, m: F32x8, a: F32x8) -> F32x8 {
        self * m + a
    }

    /// `e^x` per lane, about 1 ulp over the normal range (Cephes' `expf`: `2^k e^r` with
    /// `k = round(x log2 e)`, `|r| <= ln 2 / 2`, a degree-5 minimax polynomial for `e^r`).
    /// Arguments are clamped to `[-87, 88]`: below, the result is `e^-87` ~ 1.6e-38 instead of
    /// a subnormal or 0; NaN stays NaN.
    #[inline(always)]
    #[allow(clippy::excessive_precision)] // the coefficients as published
    pub fn exp(self) -> F32x8 {
        const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting it rounds to nearest
        const P: [f32; 6] =
            [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 5.000_000_1e-1];
        map(self, |x| {
            let x = if x > 88.0 { 88.0 } else { x };
            let x = if x < -87.0 { -87.0 } else { x };
            let k = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
            let r = x - k * 0.693_359_4 - k * -2.121_944_4e-4;
            let p = P.iter().fold(0.0, |acc, &c| acc * r + c);
            let e = (p * r) * r + r + 1.0;
            // 2^k from the bits of 2^23 + 127 + k (an integer float): its low bits are k + 127.
            let scale = f32::from_bits(((k + (8_388_608.0 + 127.0)).to_bits() - 0x4b00_0000) << 23);
            e * scale
        })
    }
}

impl From<[f32; LANES]> for F32x8 {
    #[inline(always)]
    fn from(a: [f32; LANES]) -> F32x8 {
        F32x8(a)
    }
}

impl From<f32> for F32x8 {
    #[inline(always)]
    fn from(v: f32) -> F32x8 {
        F32x8::splat(v)
    }
}

macro_rules! arith {
    ($tr:ident, $f:ident, $tra:ident, $fa:ident, $op:tt) => {
        impl $tr for F32x8 {
            type Output = F32x8;
            #[inline(always)]
            fn $f(self, o: F32x8) -> F32x8 {
                zip(self, o, |a, b| a $op b)
            }
        }
        impl $tra for F32x8 {
            #[inline(always)]
            fn $fa(&mut self, o: F32x8) {
                *self = *self $op o;
            }
        }
    };
}
arith!(Add, add, AddAssign, add_assign, +);
arith!(Sub, sub, SubAssign, sub_assign, -);
arith!(Mul, mul, MulAssign, mul_assign, *);

impl Div for F32x8 {
    type Output = F32x8;
    #[inline(always)]
    fn div(self, o: F32x8) -> F32x8 {
        zip(self, o, |a, b| a / b)
    }
}

impl Neg for F32x8 {
    type Output = F32x8;
    #[inline(always)]
    fn neg(self) -> F32x8 {
        map(self, |a| -a)
    }
}

impl BitAnd for F32x8 {
    type Output = F32x8;
    #[inline(always)]
    fn bitand(self, o: F32x8) -> F32x8 {
        bits(self, o, |a, b| a & b)
    }
}

impl BitAndAssign for F32x8 {
    #[inline(always)]
    fn bitand_assign(&mut self, o: F32x8) {
        *self = *self & o;
    }
}

impl BitOr for F32x8 {
    type Output = F32x8;
    #[inline(always)]
    fn bitor(self, o: F32x8) -> F32x8 {
        bits(self, o, |a, b| a | b)
    }
}

impl Not for F32x8 {
    type Output = F32x8;
    #[inline(always)]
    fn not(self) -> F32x8 {
        map(self, |a| f32::from_bits(!a.to_bits()))
    }
}

pub use crate::lanes::array;

/// The instruction sets a [`dispatch!`]ed kernel is compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// The build's baseline (SSE2 on x86-64).
    Baseline,
    /// AVX2 and FMA (x86-64-v3).
    Avx2,
}

impl Isa {
    /// The best this CPU runs, unless `SUNCAL_SIMD=baseline` asks for the baseline.
    pub fn detect() -> Isa {
        if std::env::var_os("SUNCAL_SIMD").is_some_and(|v| v == "baseline") {
            return Isa::Baseline;
        }
        if avx2_available() {
            Isa::Avx2
        } else {
            Isa::Baseline
        }
    }

    /// [`Isa::detect`], once per process.
    pub fn current() -> Isa {
        static ISA: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
        *ISA.get_or_init(Isa::detect)
    }

    /// `"avx2+fma"` or the baseline's name.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx2 => "avx2+fma",
            Isa::Baseline if cfg!(all(target_feature = "avx2", target_feature = "fma")) => "avx2+fma (build)",
            Isa::Baseline if cfg!(target_arch = "x86_64") => "sse2",
            Isa::Baseline => "portable",
        }
    }
}

/// Whether the running CPU has AVX2 and FMA.
pub fn avx2_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// `dispatch!(isa, fn name(args) -> ret { body })` defines `name(isa, args)`: `body` compiled
/// once for the baseline and once with AVX2 + FMA enabled, the latter taken for [`Isa::Avx2`]
/// when the CPU has it (else the baseline). Everything the body calls that should vectorise must
/// be `#[inline(always)]`, as [`F32x8`]'s operations are.
#[macro_export]
macro_rules! simd_dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)? $body:block) => {
        $(#[$m])*
        $vis fn $name(isa: $crate::cpu::simd::Isa, $($a: $t),*) $(-> $r)? {
            #[inline(always)]
            fn body($($a: $t),*) $(-> $r)? $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            fn avx2($($a: $t),*) $(-> $r)? {
                body($($a),*)
            }
            #[cfg(target_arch = "x86_64")]
            if isa == $crate::cpu::simd::Isa::Avx2 && $crate::cpu::simd::avx2_available() {
                // SAFETY: the CPU has AVX2 and FMA (checked just above).
                return unsafe { avx2($($a),*) };
            }
            body($($a),*)
        }
    };
}
pub use crate::simd_dispatch as dispatch;

#[cfg(test)]
mod tests {
    use super::*;

    dispatch! {
        fn exp_lanes(x: &[f32], out: &mut [f32]) {
            for (o, c) in out.chunks_exact_mut(LANES).zip(x.chunks_exact(LANES)) {
                o.copy_from_slice(&F32x8::from(<[f32; LANES]>::try_from(c).unwrap()).exp().to_array());
            }
        }
    }

    /// The polynomial against f64's `exp` over the range the kernels use, in ulps of the f32
    /// result, on both instruction sets; and the two bit for bit.
    #[test]
    fn exp_is_within_two_ulps_on_every_instruction_set() {
        let x: Vec<f32> = (0..80_000).map(|i| -87.0 + 175.0 * i as f32 / 80_000.0).collect();
        let mut base = vec![0.0; x.len()];
        let mut wide = vec![0.0; x.len()];
        exp_lanes(Isa::Baseline, &x, &mut base);
        exp_lanes(Isa::Avx2, &x, &mut wide);
        assert!(base.iter().zip(&wide).all(|(a, b)| a.to_bits() == b.to_bits()), "instruction sets differ");
        let mut worst = 0.0f64;
        for (&xi, &e) in x.iter().zip(&base) {
            let exact = (xi as f64).exp();
            let ulp = (exact as f32).abs().max(f32::MIN_POSITIVE) as f64 * f32::EPSILON as f64;
            worst = worst.max((e as f64 - exact).abs() / ulp);
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
        let v = F32x8::from([f32::NAN, -1e30, 1e30, 0.0, -0.0, 1.0, -100.0, 89.0]).exp().to_array();
        assert!(v[0].is_nan() && v[1] > 0.0 && v[1] < 2e-38 && v[2].is_finite() && v[3] == 1.0 && v[4] == 1.0);
        assert!((v[5] - std::f32::consts::E).abs() <= f32::EPSILON * 3.0 && v[6] < 2e-38 && v[7] > 1e38);
    }

    #[test]
    fn masks_select_compare_and_reduce() {
        let a = F32x8::from([1.0, 2.0, 3.0, f32::NAN, -0.0, 5.0, 6.0, 7.0]);
        let b = F32x8::splat(3.0);
        let gt = a.cmp_gt(b);
        assert_eq!(gt.blend(F32x8::splat(1.0), F32x8::ZERO).to_array(), [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        assert!(gt.any() && !gt.all() && (gt | !gt).all() && !(gt & !gt).any());
        assert_eq!(a.cmp_le(3.0).blend(F32x8::splat(1.0), F32x8::ZERO).to_array()[..4], [1.0, 1.0, 1.0, 0.0]);
        assert_eq!(a.is_finite().blend(F32x8::splat(1.0), F32x8::ZERO).to_array()[3], 0.0);
        assert_eq!(a.max(b).to_array()[..4], [3.0, 3.0, 3.0, 3.0]);
        assert_eq!(F32x8::splat(-2.5).abs().to_array()[0], 2.5);
    }

    /// `bitmask` gathers the sign bits in lane order, for every pattern of set lanes and for
    /// lanes that are not masks (only the sign bit counts: -0.0 and NaNs with it set).
    #[test]
    fn bitmask_is_the_lanes_sign_bits_in_order() {
        for bits in 0..256u32 {
            let lanes = F32x8::from_fn(|l| if bits >> l & 1 == 1 { f32::from_bits(TRUE) } else { 0.0 });
            assert_eq!(lanes.bitmask(), bits);
            let odd = F32x8::from_fn(|l| if bits >> l & 1 == 1 { [-0.0, -1.0, -f32::NAN][l % 3] } else { 1.0 });
            assert_eq!(odd.bitmask(), bits);
        }
    }
}
