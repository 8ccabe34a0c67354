//! Peak detection and physical → logical matching (thesis §2.2, eq 2.10–2.14).
//!
//! A frame's *physical* peaks are the local maxima of eq 2.10 above a noise-aware threshold;
//! matching assigns the four *logical* peaks (x1, x2, y1, y2) to them by minimising eq 2.14's
//! Phi over every assignment, including the 3-peak case where one physical peak stands for an x
//! and a y peak, and pairs that straddle the chip gap. Decisions are in `docs/estimate.md`.
//!
//! Coordinates: a peak's *pixel coordinate* `m` is continuous on its chip (docs/geometry.md);
//! the *chip-1 coordinate* `u` of family f (0 = x, 1 = y) is `m` on chip 1 and `m + delta[f]` on
//! chip 2 — where a strip would cross chip 1's line extended. In `u` the two peaks of a pair are
//! always exactly `spacing[f]` apart, whichever chips they fall on (see [`Layout`]).

use crate::cpu::simd::{F32x8, Isa, LANES};
use crate::sensor::Sensor;
use thiserror::Error;

/// Most maxima above threshold a frame may have; more means it is not a sun image.
pub const MAX_PEAKS: usize = 16;
/// Matching considers the brightest this many physical peaks.
pub const MATCH_CANDIDATES: usize = 8;

/// Why a frame yields no logical peaks. Each maps to a CSV status word ([`Failure::status`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum Failure {
    /// A pixel value is NaN or infinite.
    #[error("frame has non-finite pixel values")]
    BadFrame,
    /// No pixel rises above the threshold: no sun in the image.
    #[error("no peak above the threshold")]
    NoPeaks,
    /// One or two physical peaks, or three that cannot be read as an x/y overlap.
    #[error("too few peaks for four logical peaks")]
    TooFewPeaks,
    /// Peaks were found but no assignment fits the slit-pair spacings (or there are more than
    /// [`MAX_PEAKS`] maxima).
    #[error("no assignment of the peaks fits the slit spacings")]
    NoMatch,
    /// Two assignments fit the spacings equally well and put the logical peaks in different places.
    #[error("two assignments of the peaks fit the slit spacings")]
    AmbiguousMatch,
}

impl Failure {
    /// The status word written in CSV outputs.
    pub fn status(&self) -> &'static str {
        match self {
            Failure::BadFrame => "bad_frame",
            Failure::NoPeaks => "no_peaks",
            Failure::TooFewPeaks => "too_few_peaks",
            Failure::NoMatch => "no_match",
            Failure::AmbiguousMatch => "ambiguous_match",
        }
    }
}

/// Thresholds and tolerances of detection and matching.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectConfig {
    /// A maximum must exceed the background by this many robust noise sigmas.
    pub k_sigma: f64,
    /// ... and by this fraction of the brightest pixel's height above the background (rejects
    /// the mask ghost, 0.5 % of the direct light, and stray-light bumps).
    pub rel_height: f64,
    /// Largest |eq 2.14 term| of a pair, `|(u2 - u1) - spacing|`, for a consistent match \[px\].
    pub spacing_tol_px: f64,
    /// Extra tolerance for a pair whose member is a merged (shared) physical peak: the merged
    /// maximum lies between the two logical peaks, at most this far from either \[px\].
    pub merge_px: f64,
    /// Two consistent assignments whose logical positions differ by more than this are
    /// ambiguous \[px\].
    pub ambiguity_px: f64,
    /// An x and a y logical peak closer than this are *blended* (merged into one maximum, or
    /// resolved but overlapping): the estimators locate both pairs from their other members \[px\].
    pub blend_px: f64,
}

impl Default for DetectConfig {
    fn default() -> Self {
        DetectConfig {
            k_sigma: 8.0,
            rel_height: 0.1,
            spacing_tol_px: 1.5,
            merge_px: 2.5,
            ambiguity_px: 1.0,
            blend_px: 3.0,
        }
    }
}

/// Where the two logical-peak families sit on the split array, in chip-1 coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Layout {
    /// Pixels in the array.
    pub pixels: usize,
    /// Pixels per chip: chip 2 starts at this index.
    pub chip: usize,
    /// Pair spacing per family, `u2 - u1` (eq 2.12/2.13 with the y spacing `D_y / sin psi`) \[px\].
    pub spacing: [f64; 2],
    /// Per family: chip-2 pixel `k` sits at chip-1 coordinate `k + delta` (gap_long, gap_trans).
    pub delta: [f64; 2],
}

impl Layout {
    /// The layout of `sensor`, from its own crossing model (so gaps are handled exactly as the
    /// forward model handles them).
    pub fn new(sensor: &Sensor) -> Layout {
        let c = |peak: usize, x: f64, chip: u8| sensor.crossing(peak, x, chip);
        Layout {
            pixels: sensor.pixels as usize,
            chip: sensor.chip_pixels() as usize,
            spacing: [c(1, 2.0 * sensor.d_x, 1) - c(0, 0.0, 1), c(3, 2.0 * sensor.d_y, 1) - c(2, 0.0, 1)],
            delta: [c(0, 0.0, 1) - c(0, 0.0, 2), c(2, 0.0, 1) - c(2, 0.0, 2)],
        }
    }

    /// The chip edge, `chip - 0.5`: pixel coordinates at or above it are on chip 2.
    pub fn edge(&self) -> f64 {
        self.chip as f64 - 0.5
    }

    /// Chip-1 coordinate of pixel coordinate `m` for family `f`.
    pub fn u_of_m(&self, f: usize, m: f64) -> f64 {
        if m >= self.edge() {
            m + self.delta[f]
        } else {
            m
        }
    }

    /// Chip-1 coordinate of pixel `k`'s centre for family `f`.
    pub fn u_of_pixel(&self, f: usize, k: usize) -> f64 {
        k as f64 + if k >= self.chip { self.delta[f] } else { 0.0 }
    }

    /// Pixel coordinate of chip-1 coordinate `u` (the chip rule of docs/geometry.md); `None` when
    /// the strip crosses neither chip's line within the chip (it lies in the gap).
    pub fn m_of_u(&self, f: usize, u: f64) -> Option<f64> {
        if u < self.edge() {
            return Some(u);
        }
        let m2 = u - self.delta[f];
        (m2 >= self.edge()).then_some(m2)
    }

    /// Family of logical peak `k` in `[x1, x2, y1, y2]` order.
    pub fn family(k: usize) -> usize {
        k / 2
    }
}

/// The frame's background level and noise, estimated robustly (most pixels see no slit).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Background {
    /// Median pixel value \[ADU\].
    pub level: f64,
    /// Noise sigma from the median absolute deviation, `1.4826 MAD` \[ADU\].
    pub noise: f64,
}

/// Median and MAD of `frame`. Frames of integer counts in `[0, 65535]` (every uint16 dataset)
/// take [`background_counts`], a rank search on their offsets as `i16` in `scratch`; any other
/// finite frame (float32 frames, an ideal render's) is copied into `scratch` as integer keys and
/// selected there ([`background_keys`]); neither allocates once `scratch` has grown. All give
/// [`background_select`]'s numbers.
pub fn background(frame: &[f32], scratch: &mut Vec<f32>) -> Background {
    let stats = FrameStats::of(frame);
    stats.background(frame, scratch)
}

crate::cpu::simd::dispatch! {
    /// [`lane_stats`] compiled for `isa` (the same bits on both).
    fn counts_stats(frame: &[f32]) -> Option<FrameStats> {
        lane_stats(frame)
    }
}

/// The pass over a frame of counts, in integer lanes: the bits of non-negative floats order
/// as the floats do, so the brightest and faintest pixel are a `max` and `min` of bits, and a
/// count is a bit pattern at most 65535.0's that is an integer. The largest pattern bounds them
/// all, so the loop tests only integrality (exact below 2^22 by rounding); a negative value (sign
/// bit), a NaN or an infinity has a pattern above 65535.0's. `None` for any other frame. One flat
/// fold of three reductions, which the compiler keeps in vector lanes (a loop over lanes inside a
/// loop over octets it vectorised across the octets, with a transpose per four).
#[inline(always)]
fn lane_stats(frame: &[f32]) -> Option<FrameStats> {
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: `(v + ROUND) - ROUND == v` for |v| below 2^22
    const TOP: u32 = 0x477f_ff00; // 65535.0
    let (hi, lo, fraction) = frame.iter().fold((0u32, u32::MAX, 0u32), |(hi, lo, fraction), &v| {
        let b = v.to_bits();
        (hi.max(b), lo.min(b), fraction | ((v + ROUND) - ROUND != v) as u32)
    });
    (hi <= TOP && fraction == 0 && !frame.is_empty()).then(|| FrameStats {
        finite: true,
        top: f32::from_bits(hi),
        low: f32::from_bits(lo),
        counts: true,
    })
}

/// The pass over any frame (scalar): finiteness, brightest and faintest pixel, and whether
/// every pixel is an integer count in `[0, 65535]`.
fn any_stats(frame: &[f32]) -> FrameStats {
    let mut st = FrameStats { finite: true, top: f32::NEG_INFINITY, low: f32::INFINITY, counts: true };
    for &v in frame {
        st.finite &= v.is_finite();
        st.counts &= (0.0..=65535.0).contains(&v) && v.floor() == v;
        st.top = st.top.max(v);
        st.low = st.low.min(v);
    }
    st
}

/// What one pass over a frame tells detection: whether every pixel is finite, the brightest and
/// faintest pixel, and whether every pixel is an integer count in `[0, 65535]`.
struct FrameStats {
    finite: bool,
    top: f32,
    low: f32,
    counts: bool,
}

impl FrameStats {
    /// One pass in eight lanes on this CPU's best instruction set for a frame of counts (every
    /// uint16 dataset), a scalar pass for any other.
    fn of(frame: &[f32]) -> FrameStats {
        counts_stats(Isa::current(), frame).unwrap_or_else(|| any_stats(frame))
    }

    /// [`FrameStats::of`] inlined into the caller's instruction set.
    #[inline(always)]
    fn of_inline(frame: &[f32]) -> FrameStats {
        lane_stats(frame).unwrap_or_else(|| any_stats(frame))
    }

    /// Median and MAD: [`counts_background`] for a frame of counts, [`background_keys`] for
    /// any other finite frame, copy and select for the rest.
    #[inline(always)]
    fn background(&self, frame: &[f32], scratch: &mut Vec<f32>) -> Background {
        if self.counts {
            return counts_background(frame, self.low as u32, scratch);
        }
        if self.finite {
            return background_keys(frame, scratch);
        }
        background_select(frame, scratch)
    }
}

/// Median and MAD of a finite frame, exactly as [`background_select`] finds them, selected on
/// integer keys: the floats' `total_cmp` order as unsigned integers, then the deviations' bits
/// (not negative), so each comparison of the two selects is one integer compare instead of
/// `total_cmp`'s transform of both sides (1.24x on float frames of 256 pixels, BENCHMARKS.md).
/// The lower middle value is the keys' maximum below the median where `median_in_place` folds
/// `f32::max`: the same value, but for the sign of a zero, which the mean with the upper middle
/// value (not below it) does not keep.
pub fn background_keys(frame: &[f32], scratch: &mut Vec<f32>) -> Background {
    if frame.is_empty() {
        return background_select(frame, scratch);
    }
    scratch.clear();
    scratch.resize(frame.len(), 0.0);
    let keys: &mut [u32] = bytemuck::cast_slice_mut(scratch.as_mut_slice());
    for (k, &v) in keys.iter_mut().zip(frame) {
        *k = order_key(v);
    }
    let level = median_of_keys(keys, from_order_key);
    let at = level as f32;
    for k in keys.iter_mut() {
        *k = (from_order_key(*k) - at).abs().to_bits();
    }
    let mad = median_of_keys(keys, f32::from_bits);
    Background { level, noise: 1.4826 * mad }
}

/// [`median_in_place`] on order keys, `value` the float of a key.
#[inline(always)]
fn median_of_keys(keys: &mut [u32], value: impl Fn(u32) -> f32) -> f64 {
    let n = keys.len();
    let (_, &mut hi, _) = keys.select_nth_unstable(n / 2);
    if n % 2 == 1 {
        return value(hi) as f64;
    }
    let lo = keys[..n / 2].iter().copied().fold(0, u32::max);
    0.5 * (value(lo) as f64 + value(hi) as f64)
}

/// `f32::total_cmp`'s order as unsigned integers: the sign bit set for non-negative floats,
/// every bit flipped for negative ones.
#[inline(always)]
fn order_key(v: f32) -> u32 {
    let b = v.to_bits();
    b ^ (((b as i32) >> 31) as u32 | 0x8000_0000)
}

/// The float of an [`order_key`].
#[inline(always)]
fn from_order_key(k: u32) -> f32 {
    f32::from_bits(if k & 0x8000_0000 != 0 { k ^ 0x8000_0000 } else { !k })
}

/// Median and MAD by copy and select (any frame): the reference the others are held to.
pub fn background_select(frame: &[f32], scratch: &mut Vec<f32>) -> Background {
    scratch.clear();
    scratch.extend_from_slice(frame);
    let level = median_in_place(scratch);
    for v in scratch.iter_mut() {
        *v = (*v - level as f32).abs();
    }
    let mad = median_in_place(scratch);
    Background { level, noise: 1.4826 * mad }
}

fn median_in_place(v: &mut [f32]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let n = v.len();
    let (_, &mut hi, _) = v.select_nth_unstable_by(n / 2, f32::total_cmp);
    if n % 2 == 1 {
        return hi as f64;
    }
    let lo = v[..n / 2].iter().copied().fold(f32::NEG_INFINITY, f32::max);
    0.5 * (lo as f64 + hi as f64)
}

/// [`rank_background`] pads its 16-bit lanes to whole groups of this many (one AVX2 register).
const RANK_GROUP: usize = 16;
/// Offsets from the frame's minimum are clamped here: below it every count of
/// [`rank_background`] is exact, and twice it still fits an `i16`.
const RANK_CLAMP: i16 = 16_383;

/// Median and MAD of a frame of integer counts in `[0, 65535]`, exactly as
/// [`background_select`] finds them, without a sort: `rank_background`, and the key select
/// ([`background_keys`]) for the frames it leaves (a median or MAD far above the minimum).
pub fn background_counts(frame: &[f32], scratch: &mut Vec<f32>) -> Background {
    let lo = frame.iter().copied().fold(f32::INFINITY, f32::min) as u32;
    counts_background(frame, lo, scratch)
}

std::thread_local! {
    /// The last frame's median offset and doubled MAD on this thread: where
    /// [`rank_background`]'s searches start. Frames of one set have alike backgrounds, so this
    /// saves most of the counts (14 to 6 a frame on the SS-411 set, BENCHMARKS.md); the answers
    /// do not depend on it.
    static RANK_HINTS: std::cell::Cell<(i16, i16)> = const { std::cell::Cell::new((8, 6)) };
}

/// [`background_counts`] given the frame's minimum `lo`.
#[inline(always)]
fn counts_background(frame: &[f32], lo: u32, scratch: &mut Vec<f32>) -> Background {
    rank_background(frame, lo, scratch).unwrap_or_else(|| background_keys(frame, scratch))
}

/// The median and MAD of a frame of counts by counting instead of sorting. An order statistic
/// of rank `r` is the smallest `t` with more than `r` values at or below it, and such a count
/// over a frame is 16 pixels a compare in 16-bit lanes. So the offsets from the minimum `lo`
/// are stored once as `i16` (clamped to [`RANK_CLAMP`]); the median's middle ranks are found
/// by a doubling then bisecting search over `t` from the last frame's answer
/// ([`RANK_HINTS`]); the deviations `|v - median|` are the integers `|2 v - 2 median|`
/// (half-units), searched the same way. The count at `t - 1` on which the bisection ends tells
/// whether the lower middle rank of an even count is the same value; where it is not, it is
/// the largest value below. `None` (the caller selects instead) for an empty frame, one of more
/// than 65535 pixels, or one whose median or MAD reaches the clamp, where the clamped counts
/// would differ from the true ones. (The median's own clamp test is implied by the MAD's: with
/// the median at the clamp, half the offsets are there, and their deviations reach its edge.)
#[inline(always)]
fn rank_background(frame: &[f32], lo: u32, scratch: &mut Vec<f32>) -> Option<Background> {
    let n = frame.len();
    if n == 0 || n > u16::MAX as usize {
        return None; // a count is a `u16`
    }
    // The scratch's floats hold the offsets, two to a float, padded to whole groups.
    let need = n.div_ceil(RANK_GROUP) * RANK_GROUP / 2;
    if scratch.len() < need {
        scratch.resize(need, 0.0);
    }
    let lanes: &mut [i16] = bytemuck::cast_slice_mut(&mut scratch[..need]);
    let ranks = if n % 2 == 1 { [n / 2, n / 2] } else { [n / 2 - 1, n / 2] };
    // Offsets without a float-to-int conversion: for an integer count `c >= lo` below 2^23,
    // `min(c - lo, clamp) + 2^23` is exact and its low 15 bits are the offset.
    let lo_f = lo as f32;
    // (The mask, a no-op on offsets, lets the compiler narrow eight lanes with one pack.)
    let offset = |v: f32| (((v - lo_f).min(RANK_CLAMP as f32) + 8_388_608.0).to_bits() & 0x7FFF) as i16;
    for (d, &v) in lanes.iter_mut().zip(frame) {
        *d = offset(v);
    }
    // Padding above every probe: never counted.
    lanes[n..].fill(i16::MAX);
    // Median offsets: every offset is at or below the clamp, so the search ends there at most.
    let (x_hint, e_hint) = RANK_HINTS.get();
    let (x1, below) = order_statistic(lanes, ranks[1], RANK_CLAMP, x_hint);
    if x1 >= RANK_CLAMP {
        return None;
    }
    let x0 = lower_middle(lanes, ranks[0], x1, below);
    let s = x0 + x1; // twice the median's offset, at most 2 RANK_CLAMP - 2
    for d in lanes[..n].iter_mut() {
        *d = (2 * *d - s).abs();
    }
    // A clamped offset's deviation is at least `2 RANK_CLAMP - s`, below its true one: the
    // counts below that are exact.
    let edge = 2 * RANK_CLAMP - s;
    let (e1, below) = order_statistic(lanes, ranks[1], s.max(edge), e_hint);
    if e1 >= edge {
        return None;
    }
    RANK_HINTS.set((x1, e1));
    let e0 = lower_middle(lanes, ranks[0], e1, below);
    let level = lo as f64 + 0.5 * (x0 as f64 + x1 as f64);
    let mad = 0.25 * (e0 as f64 + e1 as f64);
    Some(Background { level, noise: 1.4826 * mad })
}

/// Values of `lanes` at or below `t` (padding, `i16::MAX`, is above every `t` searched). One
/// flat reduction, which the compiler keeps in 16-bit vector lanes; `lanes` has at most 65535
/// values that count.
#[inline(always)]
fn count_at_most(lanes: &[i16], t: i16) -> usize {
    lanes.iter().fold(0u16, |c, &d| c.wrapping_add((d <= t) as u16)) as usize
}

/// The order statistic of rank `r` of `lanes`' values, all in `[0, top]` (but padding): the
/// smallest `t` with more than `r` values at or below it, and the count at or below `t - 1`.
/// Steps that double away from `guess` bracket it, bisection closes the bracket: about
/// `2 log2 |x - guess|` counts, so a good guess (the last frame's answer) saves most of them.
/// The answer does not depend on the guess.
#[inline(always)]
fn order_statistic(lanes: &[i16], r: usize, top: i16, guess: i16) -> (i16, usize) {
    let count = |t: i32| count_at_most(lanes, t as i16);
    let top = top as i32;
    // Invariant: count(a) <= r < count(b), with count(-1) = 0.
    let (mut a, mut count_a, mut b);
    let g = (guess as i32).clamp(0, top);
    let c = count(g);
    let mut step = 1;
    if c > r {
        b = g;
        loop {
            let t = b - step;
            if t < 0 {
                (a, count_a) = (-1, 0);
                break;
            }
            let c = count(t);
            if c <= r {
                (a, count_a) = (t, c);
                break;
            }
            (b, step) = (t, 2 * step);
        }
    } else {
        (a, count_a) = (g, c);
        loop {
            if a >= top {
                return (top as i16, count_a); // not reached while `top` bounds every value
            }
            let t = (a + step).min(top);
            let c = count(t);
            if c > r {
                b = t;
                break;
            }
            (a, count_a, step) = (t, c, 2 * step);
        }
    }
    while b - a > 1 {
        let m = a + (b - a) / 2;
        let c = count(m);
        if c > r {
            b = m;
        } else {
            (a, count_a) = (m, c);
        }
    }
    (b as i16, count_a)
}

/// The order statistic of rank `r0 = r1 - 1` given that of `r1`, `x1`, and `below`, the count of
/// values under `x1`: `x1` again if at most `r0` values lie under it, else the largest of them.
/// Every value is at least 0 (offsets and deviations; padding is above `x1`) and one lies under
/// `x1`, so a value at or above it may count as 0: a mask, which the compiler keeps in 16-bit
/// lanes (a choice of `i16::MIN` there it compiled to a branch a pixel).
#[inline(always)]
fn lower_middle(lanes: &[i16], r0: usize, x1: i16, below: usize) -> i16 {
    if below <= r0 {
        return x1;
    }
    lanes.iter().fold(0, |m, &d| m.max(d & -i16::from(d < x1)))
}

/// One physical peak: the pixel of the maximum and a 3-point refined position.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PhysicalPeak {
    /// Pixel index of the maximum.
    pub index: usize,
    /// Vertex of the parabola through the maximum and its two neighbours, within ±0.5 px \[px\].
    pub position: f64,
    /// Height of the maximum above the background \[ADU\].
    pub height: f64,
}

/// The physical peaks of one frame (eq 2.11's P), in increasing position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub background: Background,
    /// Pixels must exceed this \[ADU\].
    pub threshold: f64,
    pub peaks: [PhysicalPeak; MAX_PEAKS],
    pub count: usize,
}

impl Detection {
    /// The peaks found.
    pub fn peaks(&self) -> &[PhysicalPeak] {
        &self.peaks[..self.count]
    }
}

/// Eq 2.10 with a deliberate tie rule: pixel `n` is a maximum when it is *strictly* greater
/// than the (up to) two pixels on its left and *at least* as great as the two on its right.
/// A plateau of equal values (two equal pixels of a uint16 frame with the peak half-way between
/// them) thus yields exactly one maximum, its leftmost pixel, instead of none.
#[inline(always)]
pub fn is_maximum(frame: &[f32], n: usize) -> bool {
    let v = frame[n];
    let left = n.saturating_sub(2)..n;
    let right = (n + 1)..(n + 3).min(frame.len());
    left.into_iter().all(|j| v > frame[j]) && right.into_iter().all(|j| v >= frame[j])
}

/// Of the candidates `bits` among the eight pixels from `LANES * c`, those that are maxima
/// ([`is_maximum`]): one comparison of each neighbour a lane where all four neighbours lie in the
/// frame (no branch a candidate: a frame has tens of them, and their outcomes are a coin toss),
/// pixel by pixel at the frame's ends.
#[inline(always)]
fn maxima_bits(frame: &[f32], c: usize, bits: u32) -> u32 {
    let at = LANES * c;
    if at >= 2 && at + LANES + 2 <= frame.len() {
        let load = |from: usize| F32x8::from(<[f32; LANES]>::try_from(&frame[from..from + LANES]).unwrap_or_default());
        let v = load(at);
        let rule = v.cmp_gt(load(at - 2)) & v.cmp_gt(load(at - 1)) & v.cmp_ge(load(at + 1)) & v.cmp_ge(load(at + 2));
        return bits & rule.bitmask();
    }
    let mut kept = 0;
    let mut rest = bits;
    while rest != 0 {
        let k = rest.trailing_zeros();
        rest &= rest - 1;
        kept |= u32::from(is_maximum(frame, at + k as usize)) << k;
    }
    kept
}

/// Octets of a frame [`find_peaks`] tests against the threshold together.
const SCAN_OCTETS: usize = 4;

/// The maxima among the candidates `bits` of octet `c` into `det`, in increasing position; more
/// than [`MAX_PEAKS`] is no sun image.
#[inline(always)]
fn add_maxima(det: &mut Detection, frame: &[f32], c: usize, bits: u32) -> Result<(), Failure> {
    let mut bits = if bits == 0 { 0 } else { maxima_bits(frame, c, bits) };
    while bits != 0 {
        let n = LANES * c + bits.trailing_zeros() as usize;
        bits &= bits - 1;
        if det.count == MAX_PEAKS {
            return Err(Failure::NoMatch);
        }
        let height = frame[n] as f64 - det.background.level;
        det.peaks[det.count] = PhysicalPeak { index: n, position: vertex(frame, n), height };
        det.count += 1;
    }
    Ok(())
}

/// Refined position of the maximum at `n`: the parabola vertex through `n - 1, n, n + 1`, which
/// for a two-pixel plateau is its middle. Clamped to ±0.5 px; the pixel itself at the array ends.
#[inline(always)]
fn vertex(frame: &[f32], n: usize) -> f64 {
    if n == 0 || n + 1 >= frame.len() {
        return n as f64;
    }
    let (a, b, c) = (frame[n - 1] as f64, frame[n] as f64, frame[n + 1] as f64);
    let den = a - 2.0 * b + c;
    if den >= 0.0 {
        return n as f64;
    }
    n as f64 + (0.5 * (a - c) / den).clamp(-0.5, 0.5)
}

/// Find the physical peaks of `frame`: the robust background, the threshold
/// `level + max(k_sigma noise, rel_height (max - level))`, then eq 2.10 above it. Fails only for
/// a non-finite pixel or more than [`MAX_PEAKS`] maxima; see [`detect`] for the count check.
/// Runs on this CPU's best instruction set ([`find_peaks_on`]).
pub fn find_peaks(frame: &[f32], cfg: &DetectConfig, scratch: &mut Vec<f32>) -> Result<Detection, Failure> {
    find_peaks_on(Isa::current(), frame, cfg, scratch)
}

crate::cpu::simd::dispatch! {
    /// [`find_peaks`] compiled for `isa`, the frame pass, rank search and candidate mask inlined
    /// into it: integer and comparison lanes and the same f64 operations, so the same
    /// detection on both instruction sets (`detection_is_the_same_on_both_instruction_sets`).
    pub fn find_peaks_on(frame: &[f32], cfg: &DetectConfig, scratch: &mut Vec<f32>) -> Result<Detection, Failure> {
        let stats = FrameStats::of_inline(frame);
        if !stats.finite {
            return Err(Failure::BadFrame);
        }
        let background = stats.background(frame, scratch);
        let top = stats.top as f64;
        let rise = (cfg.k_sigma * background.noise).max(cfg.rel_height * (top - background.level));
        let threshold = background.level + rise;
        let mut det = Detection { background, threshold, peaks: [PhysicalPeak::default(); MAX_PEAKS], count: 0 };
        // `v as f64 > threshold` is `v > t` for the largest f32 `t` not above the threshold, so
        // eight pixels at a time give a mask of the candidates, exactly.
        let t = threshold as f32;
        let t = if t as f64 > threshold { t.next_down() } else { t };
        let octet = |o: &[f32]| F32x8::from(<[f32; LANES]>::try_from(o).unwrap_or_default());
        let groups = frame.chunks_exact(LANES * SCAN_OCTETS);
        let (whole, last) = (groups.len(), groups.remainder().chunks_exact(LANES));
        // Four octets at a time: their brightest pixel a lane first, and the octets' masks only
        // where that rises above the threshold (most of a frame is dark background).
        for (g, group) in groups.enumerate() {
            let lanes: [F32x8; SCAN_OCTETS] = std::array::from_fn(|k| octet(&group[LANES * k..LANES * (k + 1)]));
            if !lanes.into_iter().fold(F32x8::splat(f32::NEG_INFINITY), F32x8::max).cmp_gt(t).any() {
                continue;
            }
            for (k, v) in lanes.into_iter().enumerate() {
                add_maxima(&mut det, frame, SCAN_OCTETS * g + k, v.cmp_gt(t).bitmask())?;
            }
        }
        let rest = last.remainder();
        for (k, o) in last.enumerate() {
            add_maxima(&mut det, frame, SCAN_OCTETS * whole + k, octet(o).cmp_gt(t).bitmask())?;
        }
        let tail = rest.iter().enumerate().fold(0u32, |m, (k, &v)| m | ((v > t) as u32) << k);
        add_maxima(&mut det, frame, frame.len() / LANES, tail)?;
        Ok(det)
    }
}

/// [`find_peaks`], then at least three physical peaks (eq 2.11: P has 4, or 3 with an overlap).
pub fn detect(frame: &[f32], cfg: &DetectConfig, scratch: &mut Vec<f32>) -> Result<Detection, Failure> {
    let det = find_peaks(frame, cfg, scratch)?;
    count_check(&det)?;
    Ok(det)
}

/// `no_peaks` for an empty detection, `too_few_peaks` for one or two peaks.
pub fn count_check(det: &Detection) -> Result<(), Failure> {
    match det.count {
        0 => Err(Failure::NoPeaks),
        1 | 2 => Err(Failure::TooFewPeaks),
        _ => Ok(()),
    }
}

/// The logical peaks of one frame at pixel resolution: the result of matching.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// Coarse chip-1 coordinates `[u_x1, u_x2, u_y1, u_y2]`; a shared peak's logical positions
    /// are its pair partner's ± the spacing.
    pub u: [f64; 4],
    /// Index (into [`Detection::peaks`]) of the physical peak each logical peak was matched to.
    pub physical: [usize; 4],
    /// The x and y logical peaks (indices into `[x1, x2, y1, y2]`) that share one physical peak.
    pub shared: Option<(usize, usize)>,
    /// The x and y logical peaks that are blended: the shared pair, or two resolved peaks
    /// closer than `blend_px` (at most one x/y pair can be: the spacings differ).
    pub blended: Option<(usize, usize)>,
    /// Eq 2.14 of the chosen assignment [px^2].
    pub phi: f64,
    /// Physical peaks the assignment explains (4, or 3 with an overlap).
    pub used: usize,
}

impl Match {
    /// Whether logical peak `k` is one half of a merged physical peak.
    pub fn is_shared(&self, k: usize) -> bool {
        self.shared.is_some_and(|(i, j)| i == k || j == k)
    }

    /// Whether logical peak `k` is blended with a peak of the other family (estimators then
    /// take its position from its pair partner and the spacing).
    pub fn is_blended(&self, k: usize) -> bool {
        self.blended.is_some_and(|(i, j)| i == k || j == k)
    }

    /// Coarse pixel coordinates `[m_x1, m_x2, m_y1, m_y2]` (a peak predicted in the gap keeps
    /// its chip-1 coordinate).
    pub fn m(&self, layout: &Layout) -> [f64; 4] {
        std::array::from_fn(|k| layout.m_of_u(Layout::family(k), self.u[k]).unwrap_or(self.u[k]))
    }
}

/// One candidate assignment during matching.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    idx: [usize; 4],
    u: [f64; 4],
    shared: Option<(usize, usize)>,
    phi: f64,
    used: usize,
}

/// Match the physical peaks to the logical ones (eq 2.14): every assignment of ordered pairs
/// `x1 < x2`, `y1 < y2` to the (at most [`MATCH_CANDIDATES`] brightest) physical peaks, the two
/// pairs sharing at most one peak. An assignment is *consistent* when each pair's spacing error
/// is within `spacing_tol_px` (plus `merge_px` for a pair with a shared peak). Among consistent
/// ones the assignment explaining the most physical peaks wins, then the smallest Phi; another
/// consistent one as complete that moves a logical peak by more than `ambiguity_px` makes the
/// match ambiguous.
pub fn match_peaks(layout: &Layout, det: &Detection, cfg: &DetectConfig) -> Result<Match, Failure> {
    match_pruned(layout, det, cfg, cfg.spacing_tol_px + cfg.merge_px)
}

/// [`match_peaks`] enumerating only pairs whose spacing error is within `widest` (infinite: all).
fn match_pruned(layout: &Layout, det: &Detection, cfg: &DetectConfig, widest: f64) -> Result<Match, Failure> {
    let mut order = [0usize; MAX_PEAKS];
    let n = det.count.min(MAX_PEAKS);
    for (i, o) in order.iter_mut().enumerate().take(n) {
        *o = i;
    }
    let n = if n > MATCH_CANDIDATES {
        order[..n].sort_by(|&a, &b| det.peaks[b].height.total_cmp(&det.peaks[a].height));
        order[..MATCH_CANDIDATES].sort_unstable();
        MATCH_CANDIDATES
    } else {
        n
    };
    let order = &order[..n];
    // Each peak's chip-1 coordinate in either family, once; then only the pairs whose spacing
    // error is within the widest tolerance (the others `candidate` refuses anyway), in the
    // order of the full enumeration, so ties fall as they would.
    let mut u = [[0.0; MATCH_CANDIDATES]; 2];
    for (f, uf) in u.iter_mut().enumerate() {
        for (p, &i) in order.iter().enumerate() {
            uf[p] = layout.u_of_m(f, det.peaks[i].position);
        }
    }
    // Each family's near pairs once, in enumeration order (at most 28 of 8 candidates).
    let mut near = [([(0u8, 0u8); PAIRS], 0usize); 2];
    for (f, (list, count)) in near.iter_mut().enumerate() {
        let (u, spacing) = (u[f], layout.spacing[f]);
        for (i, j) in pairs(n).filter(|&(i, j)| (u[j] - u[i] - spacing).abs() <= widest) {
            list[*count] = (i as u8, j as u8);
            *count += 1;
        }
    }
    let (xs, ys) = (&near[0].0[..near[0].1], &near[1].0[..near[1].1]);
    // Every consistent assignment in enumeration order, until `visit` asks to stop.
    let scan = |visit: &mut dyn FnMut(&Candidate) -> bool| {
        for &(x1, x2) in xs {
            for &(y1, y2) in ys {
                let pos = [x1, x2, y1, y2].map(usize::from);
                if let Some(c) = candidate(layout, &u, order, pos, cfg) {
                    if visit(&c) {
                        return;
                    }
                }
            }
        }
    };
    let mut best: Option<Candidate> = None;
    scan(&mut |c| {
        if !best.is_some_and(|b| (b.used, -b.phi) >= (c.used, -c.phi)) {
            best = Some(*c);
        }
        false
    });
    let Some(b) = best else {
        return Err(if det.count == 3 { Failure::TooFewPeaks } else { Failure::NoMatch });
    };
    let mut rival = false;
    scan(&mut |c| {
        rival = c.used == b.used && (0..4).any(|k| (c.u[k] - b.u[k]).abs() > cfg.ambiguity_px);
        rival
    });
    if rival {
        return Err(Failure::AmbiguousMatch);
    }
    let blended = b.shared.or_else(|| {
        (0..2).flat_map(|i| (2..4).map(move |j| (i, j))).find(|&(i, j)| (b.u[i] - b.u[j]).abs() < cfg.blend_px)
    });
    Ok(Match { u: b.u, physical: b.idx, shared: b.shared, blended, phi: b.phi, used: b.used })
}

/// Ordered pairs of [`MATCH_CANDIDATES`] peaks.
const PAIRS: usize = MATCH_CANDIDATES * (MATCH_CANDIDATES - 1) / 2;

/// Ordered index pairs `(i, j)`, `i < j < n`.
fn pairs(n: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..n).flat_map(move |i| (i + 1..n).map(move |j| (i, j)))
}

/// Evaluate one assignment (positions into `order`); `None` unless it is consistent.
fn candidate(
    layout: &Layout,
    u_of: &[[f64; MATCH_CANDIDATES]; 2],
    order: &[usize],
    pos: [usize; 4],
    cfg: &DetectConfig,
) -> Option<Candidate> {
    let [x1, x2, y1, y2] = pos;
    if (x1, x2) == (y1, y2) {
        return None;
    }
    let shared = match (x1 == y1 || x1 == y2, x2 == y1 || x2 == y2) {
        (false, false) => None,
        (true, false) => Some((0, if x1 == y1 { 2 } else { 3 })),
        (false, true) => Some((1, if x2 == y1 { 2 } else { 3 })),
        (true, true) => return None,
    };
    let idx = pos.map(|p| order[p]);
    let mut u: [f64; 4] = std::array::from_fn(|k| u_of[Layout::family(k)][pos[k]]);
    let e = [u[1] - u[0] - layout.spacing[0], u[3] - u[2] - layout.spacing[1]];
    for (f, ef) in e.iter().enumerate() {
        let merged = shared.is_some_and(|(i, j)| Layout::family(i) == f || Layout::family(j) == f);
        if ef.abs() > cfg.spacing_tol_px + if merged { cfg.merge_px } else { 0.0 } {
            return None;
        }
    }
    // A merged peak's logical positions follow from the partner and the spacing.
    if let Some((i, j)) = shared {
        for k in [i, j] {
            let f = Layout::family(k);
            u[k] = if k % 2 == 0 { u[k + 1] - layout.spacing[f] } else { u[k - 1] + layout.spacing[f] };
        }
    }
    let used = 4 - shared.is_some() as usize;
    Some(Candidate { idx, u, shared, phi: e[0] * e[0] + e[1] * e[1], used })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Knuth's MMIX linear congruential generator from `seed`: each call the next state.
    fn lcg(seed: u64) -> impl FnMut() -> u64 {
        let mut x = seed;
        move || {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            x
        }
    }

    /// The rank search gives copy and select's median and MAD, and hands back exactly the
    /// frames where its clamp would change them: sun-sensor-like frames, heavy ties, odd and even
    /// lengths (a padded last group), the full 16-bit range, medians and MADs on either side of
    /// the clamp, mostly bright frames; one scratch for all, as detection reuses it.
    #[test]
    fn counts_select_equals_copy_and_select() {
        let mut lcg = lcg(12345);
        let mut next = move || (lcg() >> 33) as u32;
        let mut scratch = Vec::new();
        let (mut ranked, mut handed_back) = (0, 0);
        for case in 0..1400 {
            let n = [256usize, 255, 1, 2, 7, 64, 1000, 17, 3, 4][case % 10];
            let (base, spread) = [
                (100, 3u32),
                (100, 40),
                (100, 130),
                (100, 1500),
                (100, 65536),
                (16_340, 60), // the median's offset about the clamp (some pixels at 0)
                (16_383, 1),  // the median's offset exactly at the clamp
                (0, 32_768),  // a MAD about the clamp's edge
                (65_000, 536),
            ][case % 9];
            let frame: Vec<f32> = (0..n)
                .map(|_| {
                    let v = match next() % 10 {
                        0 => next() % 65536,
                        1 if case % 9 >= 5 => 0,
                        _ => base + next() % spread,
                    };
                    v.min(65535) as f32
                })
                .collect();
            let want = background_select(&frame, &mut Vec::new());
            let lo = frame.iter().copied().fold(f32::INFINITY, f32::min) as u32;
            // Where the searches start does not change the answer.
            RANK_HINTS.set([(0, 0), (RANK_CLAMP, i16::MAX), (8, 6), (-3, 1)][case % 4]);
            match rank_background(&frame, lo, &mut scratch) {
                Some(got) => {
                    assert_eq!(got, want, "case {case}: {frame:?}");
                    ranked += 1;
                }
                None => {
                    // Sun-sensor-like frames (the first four kinds, 64 pixels or more) rank.
                    assert!(case % 9 >= 4 || n < 64, "case {case} handed back: {frame:?}");
                    handed_back += 1
                }
            }
            assert_eq!(background_counts(&frame, &mut scratch), want, "case {case}: {frame:?}");
        }
        assert!(ranked > 800 && handed_back > 300, "ranked {ranked}, handed back {handed_back}");
        // A non-integer frame goes through the copy; both agree on it too.
        let f = [1.5f32, 2.25, 9.0, 3.0];
        assert_eq!(background(&f, &mut Vec::new()), background_select(&f, &mut Vec::new()));
    }

    /// The rank search's order statistics against a sort, for every rank of small sets, with
    /// values at the search's top and padding in the last group.
    #[test]
    fn order_statistics_equal_a_sort() {
        let mut lcg = lcg(77);
        let mut next = move || (lcg() >> 33) as u32;
        for case in 0..300 {
            let n = 1 + case % 40;
            let top = [0i16, 1, 7, 100, RANK_CLAMP][case % 5];
            let values: Vec<i16> = (0..n).map(|_| (next() % (top as u32 + 1)) as i16).collect();
            let mut lanes = vec![i16::MAX; n.div_ceil(RANK_GROUP) * RANK_GROUP];
            lanes[..n].copy_from_slice(&values);
            let mut sorted = values.clone();
            sorted.sort();
            for r in 0..n {
                let guess = [0, top, top / 2, 3, -5][(case + r) % 5];
                let (x, below) = order_statistic(&lanes, r, top, guess);
                assert_eq!(x, sorted[r], "case {case}, rank {r}");
                assert_eq!(below, sorted.iter().filter(|&&v| v < x).count(), "case {case}, rank {r}");
                if r > 0 {
                    assert_eq!(lower_middle(&lanes, r - 1, x, below), sorted[r - 1], "case {case}, rank {r}");
                }
            }
        }
    }

    /// Selecting on integer keys gives copy and select's median and MAD bit for bit, directly
    /// and through [`background`], on frames made to break it: ties and plateaus, signed zeros,
    /// negative and subnormal values, a range of many decades, one pixel, more than 65535
    /// pixels, and the fractional background of an ideal render.
    #[test]
    fn key_select_equals_copy_and_select() {
        let mut lcg = lcg(4242);
        let mut next = move || lcg() >> 11;
        let unit = |x: u64| x as f64 / (1u64 << 53) as f64;
        let special = [0.0f32, -0.0, f32::MIN_POSITIVE, -1e-45, 1e-45, f32::MAX, f32::MIN, 1.0, -1.0];
        let mut zeros = 0;
        for case in 0..3000 {
            let n = [256usize, 255, 1, 2, 3, 4, 17, 512, 1000][case % 9] + if case == 7 { 70_000 } else { 0 };
            let frame: Vec<f32> = (0..n)
                .map(|_| match case % 6 {
                    // An ideal render: a smooth dark level with a few bright peaks.
                    0 => {
                        66.0 + 6.0 * unit(next()) as f32
                            + if next() % 16 == 0 { 2800.0 * unit(next()) as f32 } else { 0.0 }
                    }
                    // Few distinct values: plateaus and ties around the middle ranks.
                    1 => [1.5f32, 2.5, 2.5, 3.25][(next() % 4) as usize],
                    // Signed zeros, subnormals and extremes among ordinary values.
                    2 => {
                        if next() % 3 == 0 {
                            special[(next() % 9) as usize]
                        } else {
                            (unit(next()) as f32 - 0.5) * 10.0
                        }
                    }
                    // Many decades of magnitude, either sign.
                    3 => ((unit(next()) - 0.5) * 60.0).exp2() as f32 * if next() % 2 == 0 { 1.0 } else { -1.0 },
                    // Zeros of both signs and one other value.
                    4 => [0.0f32, -0.0, 7.0][(next() % 3) as usize],
                    // Any finite bit pattern.
                    _ => loop {
                        let v = f32::from_bits(next() as u32);
                        if v.is_finite() {
                            break v;
                        }
                    },
                })
                .collect();
            let want = background_select(&frame, &mut Vec::new());
            let bits = |b: Background| (b.level.to_bits(), b.noise.to_bits());
            let keys = background_keys(&frame, &mut Vec::new());
            assert_eq!(bits(keys), bits(want), "case {case}: {keys:?} against {want:?}");
            // A frame of counts with a negative zero takes the rank search, whose median of
            // zeros is +0 where the select may give -0: the same value.
            let got = background(&frame, &mut Vec::new());
            assert!(got.level == want.level && got.noise.to_bits() == want.noise.to_bits(), "case {case}: {got:?}");
            zeros += (want.level == 0.0) as usize;
        }
        assert!(zeros > 100, "{zeros} frames with a zero median");
    }

    /// The integer-lane pass over a frame of counts gives what the scalar pass gives, and leaves
    /// every other frame (negative zero, fractions, past 65535, NaN, infinities) to it.
    #[test]
    fn lane_stats_equal_the_scalar_pass() {
        let mut lcg = lcg(777);
        let mut next = move || (lcg() >> 33) as u32;
        let odd = [-0.0f32, 0.5, 65536.0, -1.0, f32::NAN, f32::INFINITY, 1e30, 65535.0, 0.0];
        for case in 0..400 {
            let n = [256usize, 255, 8, 9, 3, 1][case % 6];
            let mut frame: Vec<f32> = (0..n).map(|_| (next() % [50, 4096, 65536][case % 3]) as f32).collect();
            if case % 4 > 0 {
                frame[next() as usize % n] = odd[case % odd.len()];
            }
            let fast = counts_stats(Isa::current(), &frame);
            let slow = any_stats(&frame);
            if crate::cpu::simd::avx2_available() {
                let both = [Isa::Baseline, Isa::Avx2].map(|isa| counts_stats(isa, &frame).map(|s| (s.top, s.low)));
                assert_eq!(both[0], both[1], "case {case}: instruction sets differ");
            }
            let st = FrameStats::of(&frame);
            assert_eq!((st.finite, st.counts), (slow.finite, slow.counts), "case {case}");
            if slow.finite {
                assert_eq!(
                    (st.top.to_bits(), st.low.to_bits()),
                    (slow.top.to_bits(), slow.low.to_bits()),
                    "case {case}"
                );
            }
            // The lane pass takes exactly the frames of counts that are not negative zero.
            let plain = slow.counts && frame.iter().all(|v| v.to_bits() != (-0.0f32).to_bits());
            assert_eq!(fast.is_some(), plain, "case {case}: {:?}", &frame[..n.min(9)]);
        }
    }

    /// Pruning the pair enumeration changes no match, failure or tie against the full one.
    #[test]
    fn pruned_matching_equals_the_full_enumeration() {
        let mut lcg = lcg(99);
        let mut next = move || (lcg() >> 11) as f64 / (1u64 << 53) as f64;
        let layout = Layout { pixels: 256, chip: 128, spacing: [33.4, 11.1], delta: [-1.3, 0.7] };
        let cfg = DetectConfig::default();
        let mut outcomes = std::collections::HashMap::new();
        for case in 0..20_000 {
            let count = 3 + case % 7;
            let mut pos: Vec<f64> = (0..count).map(|_| 5.0 + 245.0 * next()).collect();
            // Plant near-consistent pairs so that matches, ties and ambiguities all occur.
            let (a, b) = (10.0 + 180.0 * next(), 10.0 + 200.0 * next());
            pos[0] = a;
            pos[1] = a + 33.4 + 3.0 * (next() - 0.5);
            pos[2] = b;
            if count > 3 {
                pos[3] = b + 11.1 + 3.0 * (next() - 0.5);
            }
            pos.sort_by(f64::total_cmp);
            let mut det = Detection {
                background: Background { level: 0.0, noise: 1.0 },
                threshold: 1.0,
                peaks: [PhysicalPeak::default(); MAX_PEAKS],
                count,
            };
            for (k, &p) in pos.iter().enumerate() {
                det.peaks[k] = PhysicalPeak { index: p as usize, position: p, height: 100.0 + 900.0 * next() };
            }
            let pruned = match_pruned(&layout, &det, &cfg, cfg.spacing_tol_px + cfg.merge_px);
            let full = match_pruned(&layout, &det, &cfg, f64::INFINITY);
            assert_eq!(pruned, full, "case {case}: {pos:?}");
            *outcomes.entry(pruned.map(|m| m.used).map_err(|e| e.status())).or_insert(0) += 1;
        }
        // The cases reach every outcome the enumeration decides.
        for o in [Ok(3), Ok(4), Err("no_match"), Err("ambiguous_match"), Err("too_few_peaks")] {
            assert!(outcomes.get(&o).copied().unwrap_or(0) > 20, "{o:?}: {outcomes:?}");
        }
    }

    /// The eight-pixel candidate mask finds exactly the maxima of the scalar rule, thresholds on
    /// integer counts included.
    #[test]
    fn masked_scan_equals_the_scalar_rule() {
        let mut lcg = lcg(5);
        let mut next = move || (lcg() >> 33) as u32;
        let cfg = DetectConfig { k_sigma: 2.0, rel_height: 0.01, ..DetectConfig::default() };
        let mut exact_hits = 0;
        for case in 0..3000 {
            let n = [256usize, 255, 13, 8, 3][case % 5];
            let spread = [2u32, 5, 40][case % 3];
            let frame: Vec<f32> =
                (0..n).map(|_| (50 + next() % spread + (next() % 20 == 0) as u32 * (next() % 300)) as f32).collect();
            let Ok(det) = find_peaks(&frame, &cfg, &mut Vec::new()) else { continue };
            let scalar: Vec<usize> = (0..n)
                .filter(|&k| frame[k] as f64 > det.threshold && is_maximum(&frame, k))
                .take(MAX_PEAKS + 1)
                .collect();
            if scalar.len() <= MAX_PEAKS {
                assert_eq!(det.peaks().iter().map(|p| p.index).collect::<Vec<_>>(), scalar, "case {case}");
            }
            exact_hits += frame.iter().any(|&v| v as f64 == det.threshold) as usize;
        }
        assert!(exact_hits > 50, "thresholds equal to a pixel value: {exact_hits}");
    }

    /// The AVX2 clone of detection gives the baseline's detections and failures, on frames of
    /// counts (the rank search and the key select), fractional frames and frames with a NaN.
    #[test]
    fn detection_is_the_same_on_both_instruction_sets() {
        // (Without AVX2 both calls run the baseline; CI's machines have it.)
        let mut lcg = lcg(31);
        let mut next = move || (lcg() >> 33) as u32;
        let cfg = DetectConfig { k_sigma: 3.0, rel_height: 0.02, ..DetectConfig::default() };
        let (mut found, mut failed) = (0, 0);
        for case in 0..2000 {
            let n = [256usize, 255, 17, 8, 3][case % 5];
            let spread = [3u32, 40, 130, 1500][case % 4];
            let mut frame: Vec<f32> =
                (0..n).map(|_| (100 + next() % spread + (next() % 15 == 0) as u32 * (next() % 3000)) as f32).collect();
            match case % 7 {
                0 => frame.iter_mut().for_each(|v| *v += 0.25),
                1 => frame[next() as usize % n] = f32::NAN,
                _ => {}
            }
            let [a, b] = [Isa::Baseline, Isa::Avx2].map(|isa| find_peaks_on(isa, &frame, &cfg, &mut Vec::new()));
            assert_eq!(a, b, "case {case}: {frame:?}");
            (found, failed) = (found + a.is_ok() as usize, failed + a.is_err() as usize);
        }
        assert!(found > 500 && failed > 100, "detections {found}, failures {failed}");
    }

    fn gauss_frame(centres: &[(f64, f64)], n: usize, bg: f32) -> Vec<f32> {
        (0..n)
            .map(|k| {
                bg + centres
                    .iter()
                    .map(|&(c, a)| (a * (-(k as f64 - c).powi(2) / (2.0 * 1.15f64.powi(2))).exp()) as f32)
                    .sum::<f32>()
            })
            .collect()
    }

    #[test]
    fn ties_give_exactly_one_maximum() {
        // A peak half-way between two pixels: equal integer values at 10 and 11.
        let f = [5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 60.0, 900.0, 2000.0, 2000.0, 900.0, 60.0, 5.0, 5.0f32];
        let maxima: Vec<usize> = (0..f.len()).filter(|&n| is_maximum(&f, n)).collect();
        assert!(maxima.contains(&10) && !maxima.contains(&11), "{maxima:?}");
        assert_eq!(vertex(&f, 10), 10.5);
        // The strict eq 2.10 would find nothing at the peak.
        let strict = (2..f.len() - 2).filter(|&n| (1..=2).all(|d| f[n] > f[n - d] && f[n] > f[n + d])).count();
        assert_eq!(strict, 0);
        let mut s = Vec::new();
        let mut frame = vec![5.0f32; 64];
        frame[20..36].copy_from_slice(&f);
        frame[40..56].copy_from_slice(&f);
        frame[2..18].copy_from_slice(&f);
        let d = detect(&frame, &DetectConfig::default(), &mut s).unwrap();
        let idx: Vec<usize> = d.peaks().iter().map(|p| p.index).collect();
        assert_eq!(idx, vec![12, 30, 50]);
    }

    #[test]
    fn threshold_ignores_ghosts_and_noise() {
        // Peaks of 2000 ADU, a 10 ADU ghost bump, background 70: only the four peaks.
        let f =
            gauss_frame(&[(40.0, 2000.0), (73.4, 2000.0), (150.0, 10.0), (100.0, 2000.0), (111.1, 2000.0)], 256, 70.0);
        let d = detect(&f, &DetectConfig::default(), &mut Vec::new()).unwrap();
        assert_eq!(d.count, 4);
        assert!((d.background.level - 70.0).abs() < 1e-3);
        let flat = vec![70.0f32; 256];
        assert_eq!(detect(&flat, &DetectConfig::default(), &mut Vec::new()).unwrap_err(), Failure::NoPeaks);
        let mut nan = flat.clone();
        nan[3] = f32::NAN;
        assert_eq!(detect(&nan, &DetectConfig::default(), &mut Vec::new()).unwrap_err(), Failure::BadFrame);
    }

    #[test]
    fn median_of_even_and_odd() {
        assert_eq!(median_in_place(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median_in_place(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
    }

    fn layout() -> Layout {
        Layout { pixels: 256, chip: 128, spacing: [33.4, 11.13], delta: [0.0, 0.0] }
    }

    fn det_of(centres: &[f64]) -> Detection {
        let f = gauss_frame(&centres.iter().map(|&c| (c, 2000.0)).collect::<Vec<_>>(), 256, 70.0);
        detect(&f, &DetectConfig::default(), &mut Vec::new()).unwrap()
    }

    #[test]
    fn four_peaks_match_in_every_order() {
        let cfg = DetectConfig::default();
        // x1 < y1 < y2 < x2, and x1 < x2 < y1 < y2.
        for (m, want) in [
            ([100.0, 133.4, 110.0, 121.13], [100.0, 133.4, 110.0, 121.13]),
            ([20.0, 53.4, 150.0, 161.13], [20.0, 53.4, 150.0, 161.13]),
            ([150.0, 183.4, 60.0, 71.13], [150.0, 183.4, 60.0, 71.13]),
        ] {
            let d = det_of(&m);
            let r = match_peaks(&layout(), &d, &cfg).unwrap();
            assert_eq!(r.used, 4);
            for k in 0..4 {
                assert!((r.u[k] - want[k]).abs() < 0.05, "{m:?}: {:?}", r.u);
            }
        }
    }

    #[test]
    fn three_peaks_are_an_overlap() {
        // x1 and y1 one pixel apart merge into one maximum.
        let d = det_of(&[100.0, 133.4, 101.0, 112.13]);
        assert_eq!(d.count, 3);
        let r = match_peaks(&layout(), &d, &DetectConfig::default()).unwrap();
        assert_eq!(r.shared, Some((0, 2)));
        assert!((r.u[0] - 100.0).abs() < 0.05 && (r.u[2] - 101.0).abs() < 0.05, "{:?}", r.u);
    }

    #[test]
    fn pairs_straddling_the_gap_use_the_gap_offset() {
        // Chip-2 pixels sit 1.2 px further along (a longitudinal gap).
        let l = Layout { delta: [1.2, 1.2], ..layout() };
        // x1 at u = 110 (chip 1), x2 at u = 143.4, i.e. pixel 142.2 on chip 2.
        let d = det_of(&[110.0, 142.2, 60.0, 71.13]);
        let r = match_peaks(&l, &d, &DetectConfig::default()).unwrap();
        assert!((r.u[1] - 143.4).abs() < 0.05, "{:?}", r.u);
        assert!((r.m(&l)[1] - 142.2).abs() < 0.05);
        // Ignoring the gap the spacing is 1.2 px short: still within tolerance, but Phi shows it.
        let r0 = match_peaks(&layout(), &d, &DetectConfig::default()).unwrap();
        assert!(r0.phi > 1.0 && r.phi < 0.01, "{} {}", r0.phi, r.phi);
        // A 2 px gap ignored is no match at all.
        let d = det_of(&[110.0, 141.4, 60.0, 71.13]);
        assert_eq!(match_peaks(&layout(), &d, &DetectConfig::default()).unwrap_err(), Failure::NoMatch);
        let l2 = Layout { delta: [2.0, 2.0], ..layout() };
        assert!(match_peaks(&l2, &d, &DetectConfig::default()).is_ok());
    }

    #[test]
    fn failures_are_named() {
        let cfg = DetectConfig::default();
        // Three peaks that are no overlap: a y peak is missing.
        let d = det_of(&[100.0, 133.4, 60.0]);
        assert_eq!(match_peaks(&layout(), &d, &cfg).unwrap_err(), Failure::TooFewPeaks);
        // Four peaks with wrong spacings.
        let d = det_of(&[20.0, 70.0, 150.0, 190.0]);
        assert_eq!(match_peaks(&layout(), &d, &cfg).unwrap_err(), Failure::NoMatch);
        // A second y pair candidate 11.13 px further: two equally good assignments.
        let d = det_of(&[20.0, 53.4, 150.0, 161.13, 172.26]);
        assert_eq!(match_peaks(&layout(), &d, &cfg).unwrap_err(), Failure::AmbiguousMatch);
        // A spurious fifth peak that fits nothing is ignored.
        let d = det_of(&[20.0, 53.4, 150.0, 161.13, 220.0]);
        let r = match_peaks(&layout(), &d, &cfg).unwrap();
        assert!((r.u[3] - 161.13).abs() < 0.05);
    }

    #[test]
    fn layout_of_the_default_sensor() {
        let s = Sensor::ss411();
        let l = Layout::new(&s);
        let want_x = 2.0 * s.d_x / (s.pixel_pitch * s.psi.cos());
        let want_y = 2.0 * s.d_y / (s.pixel_pitch * s.psi.sin()); // eq 2.13 with D_y / sin psi
        assert!((l.spacing[0] - want_x).abs() < 1e-9 && (l.spacing[1] - want_y).abs() < 1e-9);
        assert!(l.delta.iter().all(|d| d.abs() < 1e-9), "{:?}", l.delta);
        let mut g = s.clone();
        (g.gap_long, g.gap_trans, g.psi) = (2e-5, 1e-5, 0.8);
        let l = Layout::new(&g);
        // The closed forms of docs/geometry.md's chip-2 derivation (docs/estimate.md quotes them).
        let want = [
            (g.gap_long - g.gap_trans * g.psi.tan()) / g.pixel_pitch,
            (g.gap_long + g.gap_trans / g.psi.tan()) / g.pixel_pitch,
        ];
        assert!(
            (l.delta[0] - want[0]).abs() < 1e-9 && (l.delta[1] - want[1]).abs() < 1e-9,
            "{:?} vs {want:?}",
            l.delta
        );
        // Every peak of every sun direction sits at u = m (+ delta on chip 2), spacing apart.
        for zeta in [0.0f64, 0.3, 0.6] {
            for az in [0.0f64, 1.0, 2.5, 4.0] {
                let s0 = crate::sensor::geometry::sun_from_angles(zeta, az);
                let Ok(p) = g.forward(s0) else { continue };
                let u: Vec<f64> = (0..4).map(|k| l.u_of_m(k / 2, p.peaks[k].m)).collect();
                assert!((u[1] - u[0] - l.spacing[0]).abs() < 1e-9 && (u[3] - u[2] - l.spacing[1]).abs() < 1e-9);
                for k in 0..4 {
                    assert!((l.m_of_u(k / 2, u[k]).unwrap() - p.peaks[k].m).abs() < 1e-9);
                }
            }
        }
    }
}
