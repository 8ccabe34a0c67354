//! `[f(0), f(1), ..]` for kernels written as element loops: [`array`] is `std::array::from_fn`
//! as a loop that inlines into the caller, so a kernel compiled for AVX2 (`cpu::simd::dispatch!`)
//! runs it as vector operations (`from_fn` itself is a generic the compiler may keep out of line,
//! compiled for the baseline only). In the base layer, so the sensor's f64 lanes use it too.

/// `[f(0), f(1), ..]` as a loop that inlines into the caller's instruction set.
#[inline(always)]
pub fn array<T: Copy, const N: usize>(f: impl Fn(usize) -> T) -> [T; N] {
    let mut a = [f(0); N];
    for (i, v) in a.iter_mut().enumerate().skip(1) {
        *v = f(i);
    }
    a
}
