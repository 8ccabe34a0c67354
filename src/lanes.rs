//! `[f(0), f(1), ..]` for kernels written as element loops: [`array`](fn@array) is
//! `std::array::from_fn` as a loop that inlines into the caller, so a kernel compiled for AVX2
//! (`cpu::simd::dispatch!`) runs it as vector operations (`from_fn` itself is a generic the
//! compiler may keep out of line, compiled for the baseline only). And [`F64s`], the f64 lanes of the inverse model and the
//! angle: in the base layer, so the sensor's geometry can use them.

/// `[f(0), f(1), ..]` as a loop that inlines into the caller's instruction set.
#[inline(always)]
pub fn array<T: Copy, const N: usize>(f: impl Fn(usize) -> T) -> [T; N] {
    let mut a = [f(0); N];
    for (i, v) in a.iter_mut().enumerate().skip(1) {
        *v = f(i);
    }
    a
}

/// `N` f64 lanes for the f64 kernels (the inverse model and the angle in a calibration's cost):
/// a plain array whose every operation is a loop of its own, which a function compiled for AVX2
/// (`cpu::simd::dispatch!`) runs as `N / 4` vector instructions; a compound per-lane closure is
/// left to the SLP vectoriser, which kept most of it scalar. Each operation is the IEEE one of
/// `f64` (no contraction to a fused multiply-add), so a lane holds the bits of the same
/// expression evaluated on one `f64`. Masks are lanes of all-ones or all-zeros bits. More lanes
/// than a register holds are independent chains side by side: a kernel bound by the latency of
/// its divisions and roots then keeps the divider busy.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(32))]
pub struct F64s<const N: usize>(pub [f64; N]);

/// Four f64 lanes: one AVX2 register.
pub type F64x4 = F64s<4>;

impl<const N: usize> Default for F64s<N> {
    fn default() -> F64s<N> {
        F64s([0.0; N])
    }
}

macro_rules! f64s_binary {
    ($trait:ident, $method:ident) => {
        impl<const N: usize> std::ops::$trait for F64s<N> {
            type Output = F64s<N>;
            #[inline(always)]
            fn $method(self, o: F64s<N>) -> F64s<N> {
                let mut r = [0.0; N];
                for (i, v) in r.iter_mut().enumerate() {
                    *v = std::ops::$trait::$method(self.0[i], o.0[i]);
                }
                F64s(r)
            }
        }
        impl<const N: usize> std::ops::$trait<f64> for F64s<N> {
            type Output = F64s<N>;
            #[inline(always)]
            fn $method(self, o: f64) -> F64s<N> {
                std::ops::$trait::$method(self, F64s::splat(o))
            }
        }
        impl<const N: usize> std::ops::$trait<F64s<N>> for f64 {
            type Output = F64s<N>;
            #[inline(always)]
            fn $method(self, o: F64s<N>) -> F64s<N> {
                std::ops::$trait::$method(F64s::splat(self), o)
            }
        }
    };
}
f64s_binary!(Add, add);
f64s_binary!(Sub, sub);
f64s_binary!(Mul, mul);
f64s_binary!(Div, div);

/// Both masks (lane by lane, on the bits).
impl<const N: usize> std::ops::BitAnd for F64s<N> {
    type Output = F64s<N>;
    #[inline(always)]
    fn bitand(self, o: F64s<N>) -> F64s<N> {
        self.bits(o, |a, b| a & b)
    }
}

/// Either mask.
impl<const N: usize> std::ops::BitOr for F64s<N> {
    type Output = F64s<N>;
    #[inline(always)]
    fn bitor(self, o: F64s<N>) -> F64s<N> {
        self.bits(o, |a, b| a | b)
    }
}

impl<const N: usize> std::ops::Neg for F64s<N> {
    type Output = F64s<N>;
    #[inline(always)]
    fn neg(self) -> F64s<N> {
        self.map(|v| -v)
    }
}

impl<const N: usize> F64s<N> {
    /// Every lane `v`.
    #[inline(always)]
    pub fn splat(v: f64) -> F64s<N> {
        F64s([v; N])
    }

    #[inline(always)]
    fn map(self, f: impl Fn(f64) -> f64) -> F64s<N> {
        let mut r = [0.0; N];
        for (i, v) in r.iter_mut().enumerate() {
            *v = f(self.0[i]);
        }
        F64s(r)
    }

    #[inline(always)]
    fn compare(self, o: F64s<N>, f: impl Fn(f64, f64) -> bool) -> F64s<N> {
        let mut r = [0.0; N];
        for (i, v) in r.iter_mut().enumerate() {
            *v = f64::from_bits(if f(self.0[i], o.0[i]) { !0 } else { 0 });
        }
        F64s(r)
    }

    #[inline(always)]
    fn bits(self, o: F64s<N>, f: impl Fn(u64, u64) -> u64) -> F64s<N> {
        let mut r = [0.0; N];
        for (i, v) in r.iter_mut().enumerate() {
            *v = f64::from_bits(f(self.0[i].to_bits(), o.0[i].to_bits()));
        }
        F64s(r)
    }

    #[inline(always)]
    pub fn sqrt(self) -> F64s<N> {
        self.map(f64::sqrt)
    }
    #[inline(always)]
    pub fn abs(self) -> F64s<N> {
        self.map(f64::abs)
    }

    /// Mask of the lanes where `self > o` (and so on below; false where either is NaN).
    #[inline(always)]
    pub fn cmp_gt(self, o: impl Into<F64s<N>>) -> F64s<N> {
        self.compare(o.into(), |a, b| a > b)
    }
    #[inline(always)]
    pub fn cmp_ge(self, o: impl Into<F64s<N>>) -> F64s<N> {
        self.compare(o.into(), |a, b| a >= b)
    }
    #[inline(always)]
    pub fn cmp_lt(self, o: impl Into<F64s<N>>) -> F64s<N> {
        self.compare(o.into(), |a, b| a < b)
    }
    #[inline(always)]
    pub fn cmp_le(self, o: impl Into<F64s<N>>) -> F64s<N> {
        self.compare(o.into(), |a, b| a <= b)
    }
    #[inline(always)]
    pub fn cmp_eq(self, o: impl Into<F64s<N>>) -> F64s<N> {
        self.compare(o.into(), |a, b| a == b)
    }
    #[inline(always)]
    pub fn cmp_ne(self, o: impl Into<F64s<N>>) -> F64s<N> {
        self.compare(o.into(), |a, b| a != b)
    }
    /// Mask of the lanes whose sign bit is set (`-0.0` and negative NaNs included).
    #[inline(always)]
    pub fn sign_negative(self) -> F64s<N> {
        self.bits(self, |a, _| if a >> 63 == 1 { !0 } else { 0 })
    }

    /// `self` is a mask: `t` where set, `f` elsewhere (as `F32x8::blend`).
    #[inline(always)]
    pub fn blend(self, t: impl Into<F64s<N>>, f: impl Into<F64s<N>>) -> F64s<N> {
        let (t, f) = (t.into(), f.into());
        (self & t) | f.bits(self, |y, m| y & !m)
    }

    /// Whether any lane of a mask is set.
    #[inline(always)]
    pub fn any(self) -> bool {
        self.0.iter().any(|v| v.to_bits() != 0)
    }

    /// A mask's lanes as booleans.
    #[inline(always)]
    pub fn lanes(self) -> [bool; N] {
        self.0.map(|v| v.to_bits() != 0)
    }
}

impl<const N: usize> From<f64> for F64s<N> {
    #[inline(always)]
    fn from(v: f64) -> F64s<N> {
        F64s::splat(v)
    }
}

impl<const N: usize> From<[f64; N]> for F64s<N> {
    #[inline(always)]
    fn from(v: [f64; N]) -> F64s<N> {
        F64s(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values where f64 arithmetic and comparisons have edges: signed zeros, infinities, NaN,
    /// subnormals, the largest finite value, and ordinary numbers of both signs.
    const EDGES: [f64; 12] =
        [0.0, -0.0, 1.0, -2.5, f64::INFINITY, f64::NEG_INFINITY, f64::NAN, 5e-324, -1e-310, f64::MAX, 0.66, 3.0];

    fn quads() -> impl Iterator<Item = ([f64; 4], [f64; 4])> {
        let n = EDGES.len();
        (0..n * n).map(move |i| {
            let a = std::array::from_fn(|l| EDGES[(i + l) % n]);
            let b = std::array::from_fn(|l| EDGES[(i / n + 3 * l) % n]);
            (a, b)
        })
    }

    type Compare = fn(f64, f64) -> bool;

    fn same_bits(got: F64x4, want: [f64; 4]) -> bool {
        got.0.iter().zip(want).all(|(g, w)| g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()))
    }

    /// Every operation lane by lane against the same operation on one f64: arithmetic to the
    /// bit (any NaN for NaN), comparisons as Rust's (false with a NaN, `!=` true), the blend, the
    /// masks' `and`/`or`/`any`, and the sign bit of zeros and NaNs.
    #[test]
    fn operations_are_the_f64_ones_lane_by_lane() {
        for (a, b) in quads() {
            let (x, y): (F64x4, F64x4) = (F64s(a), F64s(b));
            let each = |f: fn(f64, f64) -> f64| std::array::from_fn(|l| f(a[l], b[l]));
            assert!(same_bits(x + y, each(|p, q| p + q)), "{a:?} + {b:?}");
            assert!(same_bits(x - y, each(|p, q| p - q)), "{a:?} - {b:?}");
            assert!(same_bits(x * y, each(|p, q| p * q)), "{a:?} * {b:?}");
            assert!(same_bits(x / y, each(|p, q| p / q)), "{a:?} / {b:?}");
            assert!(same_bits(2.0 - x, a.map(|p| 2.0 - p)) && same_bits(x / 3.0, a.map(|p| p / 3.0)));
            assert!(same_bits(-x, a.map(|p| -p)) && same_bits(x.sqrt(), a.map(f64::sqrt)));
            assert!(same_bits(x.abs(), a.map(f64::abs)));
            let cmp: [(F64x4, Compare); 6] = [
                (x.cmp_gt(y), |p, q| p > q),
                (x.cmp_ge(y), |p, q| p >= q),
                (x.cmp_lt(y), |p, q| p < q),
                (x.cmp_le(y), |p, q| p <= q),
                (x.cmp_eq(y), |p, q| p == q),
                (x.cmp_ne(y), |p, q| p != q),
            ];
            for (mask, f) in cmp {
                let want: [bool; 4] = std::array::from_fn(|l| f(a[l], b[l]));
                assert_eq!(mask.lanes(), want, "{a:?} {b:?}");
                assert!(mask.0.iter().all(|v| v.to_bits() == 0 || v.to_bits() == !0));
                assert_eq!(mask.any(), want.iter().any(|&w| w));
                let picked = mask.blend(x, y);
                assert!(same_bits(picked, std::array::from_fn(|l| if want[l] { a[l] } else { b[l] })));
            }
            let (p, q) = (x.cmp_gt(y), x.cmp_lt(y));
            let both: [bool; 4] = std::array::from_fn(|l| p.lanes()[l] & q.lanes()[l]);
            let either: [bool; 4] = std::array::from_fn(|l| p.lanes()[l] | q.lanes()[l]);
            assert_eq!((p & q).lanes(), both);
            assert_eq!((p | q).lanes(), either);
            assert_eq!(x.sign_negative().lanes(), a.map(f64::is_sign_negative));
        }
        assert!(!F64x4::splat(0.0).any() && F64x4::splat(1.0).cmp_ge(F64x4::splat(1.0)).any());
        assert_eq!(F64x4::splat(-f64::NAN).sign_negative().lanes(), [true; 4]);
    }
}
