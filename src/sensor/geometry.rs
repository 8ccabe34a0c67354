//! Forward and inverse sensor models in f64 (thesis §2.1, §3.3). Derivations in `docs/geometry.md`.

use super::Sensor;
use crate::lanes::F64s;
use thiserror::Error;

/// Logical peak order used everywhere: x1, x2 (slits at x = -d_x, +d_x), y1, y2 (y = -d_y, +d_y).
pub const PEAK_NAMES: [&str; 4] = ["m_x1", "m_x2", "m_y1", "m_y2"];

/// Why a sun vector has no peak set, or a peak set no sun vector. Each maps to a CSV status.
#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum GeometryError {
    /// An input component is NaN or infinite.
    #[error("input is not finite")]
    NotFinite,
    /// The sun vector has zero length.
    #[error("sun vector has zero length")]
    ZeroVector,
    /// The sun is behind the sensor's mask plane (`s0z <= 0`).
    #[error("sun is behind the sensor (s0z <= 0)")]
    BehindSensor,
    /// The sun is further off boresight than the field-of-view half angle.
    #[error("sun is {zeta_deg:.3} deg off boresight, outside the {limit_deg} deg field of view")]
    OutOfFov { zeta_deg: f64, limit_deg: f64 },
    /// A strip misses both chips.
    #[error("peak {} at pixel {m:.3} falls off the array", PEAK_NAMES[*.peak])]
    OffArray { peak: usize, m: f64 },
    /// A strip crosses neither chip's line within the chip: it falls into the gap between them.
    #[error("peak {} falls into the chip gap", PEAK_NAMES[*.peak])]
    InGap { peak: usize },
    /// The peaks imply a ray that cannot have come through the glass (total internal reflection).
    #[error("peak positions imply no refracted ray (tangential component >= 1 outside the glass)")]
    NoRefraction,
}

impl GeometryError {
    /// The short status word written in CSV outputs.
    pub fn status(&self) -> &'static str {
        match self {
            GeometryError::NotFinite | GeometryError::ZeroVector => "invalid_input",
            GeometryError::BehindSensor => "behind_sensor",
            GeometryError::OutOfFov { .. } => "out_of_fov",
            GeometryError::OffArray { .. } => "off_array",
            GeometryError::InGap { .. } => "in_gap",
            GeometryError::NoRefraction => "no_solution",
        }
    }
}

/// One logical peak: continuous pixel coordinate and the chip (1 or 2) it lies on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peak {
    pub m: f64,
    pub chip: u8,
}

/// The four logical peaks of one sun vector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeakSet {
    /// In [`PEAK_NAMES`] order.
    pub peaks: [Peak; 4],
    /// x/y logical-peak pairs `(x index, y index)` closer than `field.overlap_px`:
    /// each such pair reads out as one physical peak (the 3-peak case).
    pub overlaps: [Option<(usize, usize)>; 2],
}

impl PeakSet {
    /// Pixel coordinates in [`PEAK_NAMES`] order.
    pub fn positions(&self) -> [f64; 4] {
        self.peaks.map(|p| p.m)
    }
    /// Physical peaks the array shows: 4, or 3 when two logical peaks overlap.
    pub fn physical_count(&self) -> usize {
        4 - self.overlaps.iter().filter(|o| o.is_some()).count()
    }
}

impl Sensor {
    /// Normalise `s0` and check that the sun is in front and inside the field of view.
    pub fn check_sun(&self, s0: [f64; 3]) -> Result<[f64; 3], GeometryError> {
        self.check_sun_within(s0, f64::INFINITY)
    }

    /// [`Sensor::check_sun`], taking `s_z > surely_inside` (a cosine a margin above the edge's,
    /// see [`InverseModel`]) as inside without the exact `atan2` test: the same answer.
    fn check_sun_within(&self, s0: [f64; 3], surely_inside: f64) -> Result<[f64; 3], GeometryError> {
        if s0.iter().any(|c| !c.is_finite()) {
            return Err(GeometryError::NotFinite);
        }
        let norm = (s0[0] * s0[0] + s0[1] * s0[1] + s0[2] * s0[2]).sqrt();
        if norm == 0.0 || !norm.is_finite() {
            return Err(GeometryError::ZeroVector);
        }
        let s = s0.map(|c| c / norm);
        if s[2] <= 0.0 {
            return Err(GeometryError::BehindSensor);
        }
        if s[2] > surely_inside {
            return Ok(s);
        }
        let zeta = s[0].hypot(s[1]).atan2(s[2]);
        if zeta > self.fov_half_angle() {
            let limit_deg = self.field.fov_half_angle_deg;
            return Err(GeometryError::OutOfFov { zeta_deg: zeta.to_degrees(), limit_deg });
        }
        Ok(s)
    }

    /// Eq 2.2 (rotate by phi about +z, Snell's law on the tangential part) followed by the ray's
    /// slope inside the glass: returns `(s_x / s_z, s_y / s_z)` of the refracted direction.
    /// `s0` must be a unit vector with `s0z > 0`.
    pub fn glass_slopes(&self, s0: [f64; 3]) -> [f64; 2] {
        let (sp, cp) = self.phi.sin_cos();
        let sx = (s0[0] * cp + s0[1] * sp) / self.n_glass;
        let sy = (-s0[0] * sp + s0[1] * cp) / self.n_glass;
        let sz = (1.0 - sx * sx - sy * sy).sqrt();
        [sx / sz, sy / sz]
    }

    /// Where the four strips' centre lines lie on the array plane: `[X1, X2, Y1, Y2]` \[m\].
    /// Eq 2.3/2.4 before division by the pixel pitch: a ray through the slit at x = ∓d_x
    /// travels along -s and lands at `x = ∓d_x - h s_x / s_z` (eq 2.4 with its s_y fix for y).
    pub fn strip_lines(&self, s0: [f64; 3]) -> [f64; 4] {
        let [tx, ty] = self.glass_slopes(s0);
        let (ax, ay) = (-self.h * tx, -self.h * ty);
        [ax - self.d_x, ax + self.d_x, ay - self.d_y, ay + self.d_y]
    }

    /// Pixel coordinate where strip line `c` (an x strip if `peak < 2`, else a y strip) crosses
    /// chip `chip`'s line, ignoring the chip's extent. Chip 2's line is offset by `gap_trans * v`
    /// and its pixel m sits `gap_long` further along u (docs/geometry.md, "transverse gap").
    pub fn crossing(&self, peak: usize, c: f64, chip: u8) -> f64 {
        let (s, co) = self.psi.sin_cos();
        let (rho, along, shift) =
            if peak < 2 { (self.rho_x, co, -self.gap_trans * s) } else { (self.rho_y, s, self.gap_trans * co) };
        if chip == 1 {
            (c - rho) / (self.pixel_pitch * along)
        } else {
            ((c - rho - shift) / along - self.gap_long) / self.pixel_pitch
        }
    }

    /// Locate one strip on the split array (the chip rule of docs/geometry.md).
    pub fn locate(&self, peak: usize, c: f64) -> Result<Peak, GeometryError> {
        let edge = self.chip_pixels() as f64 - 0.5;
        let m1 = self.crossing(peak, c, 1);
        if m1 < -0.5 {
            return Err(GeometryError::OffArray { peak, m: m1 });
        }
        if m1 < edge {
            return Ok(Peak { m: m1, chip: 1 });
        }
        let m2 = self.crossing(peak, c, 2);
        if m2 < edge {
            return Err(GeometryError::InGap { peak });
        }
        if m2 > self.pixels as f64 - 0.5 {
            return Err(GeometryError::OffArray { peak, m: m2 });
        }
        Ok(Peak { m: m2, chip: 2 })
    }

    /// Forward model: sun vector (mounting frame, need not be unit) → the four logical peaks.
    pub fn forward(&self, s0: [f64; 3]) -> Result<PeakSet, GeometryError> {
        let s = self.check_sun(s0)?;
        let lines = self.strip_lines(s);
        let mut peaks = [Peak { m: 0.0, chip: 1 }; 4];
        for (k, &c) in lines.iter().enumerate() {
            peaks[k] = self.locate(k, c)?;
        }
        Ok(PeakSet { peaks, overlaps: self.overlaps(&peaks.map(|p| p.m)) })
    }

    /// x/y pairs closer than `field.overlap_px` (x–x and y–y pairs are held apart by the mask).
    pub fn overlaps(&self, m: &[f64; 4]) -> [Option<(usize, usize)>; 2] {
        let mut out = [None; 2];
        let mut n = 0;
        for i in 0..2 {
            for j in 2..4 {
                if (m[i] - m[j]).abs() < self.field.overlap_px && n < 2 {
                    out[n] = Some((i, j));
                    n += 1;
                }
            }
        }
        out
    }

    /// Array-plane coordinate (x for x peaks, y for y peaks) of the pixel position `m`:
    /// the inverse of [`Sensor::crossing`], with the chip taken from `m` itself.
    pub fn pixel_to_plane(&self, peak: usize, m: f64) -> f64 {
        self.plane_coordinate(peak, m, self.psi.sin_cos())
    }

    /// [`Sensor::pixel_to_plane`] with `(sin psi, cos psi)` given.
    fn plane_coordinate(&self, peak: usize, m: f64, (s, c): (f64, f64)) -> f64 {
        let chip2 = m >= self.chip_pixels() as f64 - 0.5;
        let tau = m * self.pixel_pitch + if chip2 { self.gap_long } else { 0.0 }; // eq 3.9
        let g = if chip2 { self.gap_trans } else { 0.0 }; // eq 3.10, f(G, G_T) made explicit
        if peak < 2 {
            self.rho_x + tau * c - g * s
        } else {
            self.rho_y + tau * s + g * c
        }
    }

    /// Inverse model (eq 2.5–2.9, then eq 2.2 inverted): peak positions `[m_x1, m_x2, m_y1, m_y2]`
    /// → unit sun vector in the mounting frame. For many peak sets, [`Sensor::inverse_model`].
    pub fn inverse(&self, m: [f64; 4]) -> Result<[f64; 3], GeometryError> {
        self.inverse_model().apply(m)
    }

    /// Eq 2.7–2.9 and inverse refraction: glass slopes `(s_x/s_z, s_y/s_z)` → unit `s0`.
    pub fn sun_from_slopes(&self, t: [f64; 2]) -> Result<[f64; 3], GeometryError> {
        self.inverse_model().sun_from_slopes(t)
    }

    /// The inverse model of this parameter set with its trigonometry evaluated once.
    pub fn inverse_model(&self) -> InverseModel<'_> {
        // A unit vector with s_z more than 1e-12 above cos(FOV) lies over 1e-12 rad inside the
        // edge: far beyond the few-ulp error of the exact test, so both tests agree there.
        let fov = self.fov_half_angle();
        let surely_inside = if fov < 1.5 { fov.cos() + 1e-12 } else { f64::INFINITY };
        InverseModel { sensor: self, psi: self.psi.sin_cos(), phi: self.phi.sin_cos(), surely_inside }
    }
}

/// [`Sensor::inverse`] for many peak sets of one parameter set (a calibration's cost, a dataset's
/// estimates): `sin`/`cos` of psi and phi and the FOV edge's cosine evaluated once, the same bits.
#[derive(Debug, Clone, Copy)]
pub struct InverseModel<'a> {
    sensor: &'a Sensor,
    psi: (f64, f64),
    phi: (f64, f64),
    surely_inside: f64,
}

impl InverseModel<'_> {
    /// Eq 2.5–2.9, then eq 2.2 inverted: `[m_x1, m_x2, m_y1, m_y2]` → unit sun vector.
    pub fn apply(&self, m: [f64; 4]) -> Result<[f64; 3], GeometryError> {
        let sensor = self.sensor;
        if m.iter().any(|v| !v.is_finite()) {
            return Err(GeometryError::NotFinite);
        }
        let hi = sensor.pixels as f64 - 0.5;
        if let Some(k) = (0..4).find(|&k| m[k] < -0.5 || m[k] > hi) {
            return Err(GeometryError::OffArray { peak: k, m: m[k] });
        }
        // Eq 2.5/2.6 generalised to the split array: A = -h s_x/s_z, B = -h s_y/s_z.
        let plane = |k: usize| sensor.plane_coordinate(k, m[k], self.psi);
        let a = 0.5 * (plane(0) + plane(1));
        let b = 0.5 * (plane(2) + plane(3));
        self.sun_from_slopes([-a / sensor.h, -b / sensor.h])
    }

    /// [`InverseModel::apply`] of `N` peak sets at once, as `N` lanes, stored by component
    /// (`m[peak][lane]` in, `s[axis][lane]` out): the same operations in the same order per lane,
    /// as [`F64s`] operations (a chip is a select) that a kernel compiled for AVX2 runs in
    /// `N / 4` registers side by side. Lane `l` of the mask is set where `apply` gives `Ok` by
    /// its common path (on the array, refracted, s_z clear of the FOV edge), and the lane then
    /// holds `apply`'s bits; where it is clear the caller must ask `apply` (an error, or a sun
    /// within 1e-12 of the edge's cosine).
    #[inline(always)]
    pub fn apply_soa<const N: usize>(&self, m: &[[f64; N]; 4]) -> ([[f64; N]; 3], [bool; N]) {
        let sensor = self.sensor;
        let (s, c) = self.psi;
        let (sp, cp) = self.phi;
        let (hi, edge) = (sensor.pixels as f64 - 0.5, sensor.chip_pixels() as f64 - 0.5);
        let (pitch, gap_long, gap_trans) = (sensor.pixel_pitch, sensor.gap_long, sensor.gap_trans);
        let m = m.map(F64s);
        // On the array: `v >= -0.5 && v <= hi`, false for NaN and both infinities.
        let on = m.iter().fold(F64s::splat(f64::from_bits(!0)), |on, p| on & p.cmp_ge(-0.5) & p.cmp_le(hi));
        // As `Sensor::plane_coordinate`, the chip a select (`- g s` is `+ g (-s)`, the same bits).
        let mut plane = [F64s::default(); 4];
        for (k, (p, m)) in plane.iter_mut().zip(m).enumerate() {
            let (rho, cos, sin) = if k < 2 { (sensor.rho_x, c, -s) } else { (sensor.rho_y, s, c) };
            let chip2 = m.cmp_ge(edge);
            let tau = m * pitch + chip2.blend(gap_long, 0.0);
            let g = chip2.blend(gap_trans, 0.0);
            *p = rho + tau * cos + g * sin;
        }
        let [p0, p1, p2, p3] = plane;
        let t0 = -(0.5 * (p0 + p1)) / sensor.h;
        let t1 = -(0.5 * (p2 + p3)) / sensor.h;
        // As `sun_from_slopes`, then `check_sun_within`.
        let sz = 1.0 / (1.0 + t0 * t0 + t1 * t1).sqrt();
        let (sx, sy) = (t0 * sz, t1 * sz);
        let x = sensor.n_glass * (sx * cp - sy * sp);
        let y = sensor.n_glass * (sx * sp + sy * cp);
        let tan2 = x * x + y * y;
        let z = (1.0 - tan2).sqrt();
        let norm = (x * x + y * y + z * z).sqrt();
        let unit = [x / norm, y / norm, z / norm];
        // A finite, non-zero norm (`0 < norm < inf`, false for NaN) means finite components; a
        // unit z above `surely_inside` (> 0) a lit sun clear of the field's edge.
        let inside =
            tan2.cmp_lt(1.0) & norm.cmp_gt(0.0) & norm.cmp_lt(f64::INFINITY) & unit[2].cmp_gt(self.surely_inside);
        (unit.map(|u| u.0), (inside & on).lanes())
    }

    /// Eq 2.7–2.9 and inverse refraction: glass slopes `(s_x/s_z, s_y/s_z)` → unit `s0`.
    pub fn sun_from_slopes(&self, t: [f64; 2]) -> Result<[f64; 3], GeometryError> {
        let sz = 1.0 / (1.0 + t[0] * t[0] + t[1] * t[1]).sqrt(); // eq 2.7, s_z > 0 convention
        let (sx, sy) = (t[0] * sz, t[1] * sz); // eq 2.8, 2.9
        let (sp, cp) = self.phi;
        let n_glass = self.sensor.n_glass;
        let x = n_glass * (sx * cp - sy * sp);
        let y = n_glass * (sx * sp + sy * cp);
        let tan2 = x * x + y * y;
        if tan2 >= 1.0 {
            return Err(GeometryError::NoRefraction);
        }
        let s = [x, y, (1.0 - tan2).sqrt()];
        self.sensor.check_sun_within(s, self.surely_inside)
    }
}

/// Angle between two vectors, `atan2(|a×b|, a·b)`: accurate at every angle, unlike `acos`.
pub fn angle_between(a: [f64; 3], b: [f64; 3]) -> f64 {
    let c = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let cross = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
    let dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    cross.atan2(dot)
}

/// [`angle_between`] of `N` pairs of vectors stored by component (`a[axis][lane]`): the same
/// cross and dot products, the angle by [`atan2_lanes`] (within 2 ulp of the scalar's, not its
/// bits). [`F64s`] operations, for kernels compiled for AVX2.
#[inline(always)]
pub fn angle_between_lanes<const N: usize>(a: &[[f64; N]; 3], b: &[[f64; N]; 3]) -> [f64; N] {
    let (a, b) = (a.map(F64s), b.map(F64s));
    let c0 = a[1] * b[2] - a[2] * b[1];
    let c1 = a[2] * b[0] - a[0] * b[2];
    let c2 = a[0] * b[1] - a[1] * b[0];
    let cross = (c0 * c0 + c1 * c1 + c2 * c2).sqrt();
    let dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    atan2_lanes(cross.0, dot.0)
}

/// `atan2(|y|, x)` per lane: the angle in `[0, pi]` whose tangent is `|y| / x` (what an angle
/// between vectors needs), within 2 ulp of libm's `atan2`. Cephes' `atan`: the ratio of the
/// smaller to the larger magnitude, in `[0, 1]`, reduced by `pi/4` above 0.66 and evaluated by
/// its degree 4/5 rational function; the octant and the sign of `x` restored with the low bits
/// of `pi/2` and `pi`. NaN stays NaN; two infinities give NaN (libm: `pi/4` or `3 pi/4`).
#[inline(always)]
#[allow(clippy::excessive_precision)] // the coefficients as published
pub fn atan2_lanes<const N: usize>(y: [f64; N], x: [f64; N]) -> [f64; N] {
    const P: [f64; 5] = [
        -8.750608600031904122785e-1,
        -1.615753718733365076637e1,
        -7.500855792314704667340e1,
        -1.228866684490136173410e2,
        -6.485021904942025371773e1,
    ];
    // Monic: the leading 1 is implied.
    const Q: [f64; 5] = [
        2.485846490142306297962e1,
        1.650270098316988542046e2,
        4.328810604912902668951e2,
        4.853903996359136964868e2,
        1.945506571482613964425e2,
    ];
    // pi/2 less its f64 rounding.
    const MOREBITS: f64 = 6.123233995736765886130e-17;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
    let (y, x) = (F64s(y), F64s(x));
    let (ay, ax) = (y.abs(), x.abs());
    let swap = ay.cmp_gt(ax);
    let (num, den) = (swap.blend(ax, ay), swap.blend(ay, ax));
    // Both zero: the angle 0, as libm's (`num * 0` keeps a NaN).
    let t = den.cmp_eq(0.0).blend(num * 0.0, num / den);
    let reduce = t.cmp_gt(0.66);
    // Only ratios above 0.66 (angles within about 12 degrees of 45 or 135) are reduced: skip
    // the reduction's division when no lane has one (a cost's milliradian errors never do).
    let z = if reduce.any() { reduce.blend((t - 1.0) / (t + 1.0), t) } else { t };
    let zz = z * z;
    let p = (((P[0] * zz + P[1]) * zz + P[2]) * zz + P[3]) * zz + P[4];
    let q = ((((zz + Q[0]) * zz + Q[1]) * zz + Q[2]) * zz + Q[3]) * zz + Q[4];
    let r = z * (zz * p / q) + z;
    let r = reduce.blend(FRAC_PI_4 + (r + 0.5 * MOREBITS), r);
    let r = swap.blend(FRAC_PI_2 + (MOREBITS - r), r);
    // Reflect for negative x; at x = -0 only the zero angle (pi), as libm (y != 0 there is pi/2).
    let reflect = x.sign_negative() & (x.cmp_ne(0.0) | ay.cmp_eq(0.0));
    reflect.blend(PI + (2.0 * MOREBITS - r), r).0
}

/// Unit vector at `zeta` off boresight and `azimuth` from +x toward +y \[rad\].
pub fn sun_from_angles(zeta: f64, azimuth: f64) -> [f64; 3] {
    let (sz, cz) = zeta.sin_cos();
    let (sa, ca) = azimuth.sin_cos();
    [sz * ca, sz * sa, cz]
}

/// `s` scaled to unit length without overflow or underflow (by its largest component first, so
/// 1e200 or 1e-170 long vectors keep their direction); `None` for a zero or non-finite vector.
/// A vector already of unit length to 1e-15 is returned unchanged.
pub fn unit(s: [f64; 3]) -> Option<[f64; 3]> {
    let big = s.iter().fold(0.0_f64, |a, c| a.max(c.abs()));
    if !(big.is_finite() && big > 0.0) || s.iter().any(|c| !c.is_finite()) {
        return None;
    }
    let n2 = s[0] * s[0] + s[1] * s[1] + s[2] * s[2];
    if (n2 - 1.0).abs() < 1e-15 {
        return Some(s);
    }
    let t = s.map(|c| c / big);
    let n = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
    Some(t.map(|c| c / n))
}

/// Two unit vectors perpendicular to unit `t` and to each other.
pub fn tangent_basis(t: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let a = if t[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
    let e1 = cross3(t, a);
    let n = (e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]).sqrt();
    let e1 = e1.map(|c| c / n);
    (e1, cross3(t, e1))
}

fn cross3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[cfg(test)]
mod unit_tests {
    use super::*;

    /// Uniform draws in [0, 1) from a xorshift seeded with `x`.
    fn uniform(mut x: u64) -> impl FnMut() -> f64 {
        move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// `atan2_lanes` against libm's `atan2` (in ulps of libm's result) at a million points spread
    /// over magnitudes from 1e-300 to 1e300 and every octant, and exactly at the signed zeros,
    /// the axes and NaN.
    #[test]
    fn atan2_lanes_is_within_two_ulps_of_libm() {
        let mut next = uniform(0x9e37_79b9_7f4a_7c15u64);
        let mut worst = 0.0f64;
        for i in 0..250_000 {
            // Ratios near 1 (the octant edges) and the 0.66 reduction edge, and any magnitudes.
            let quad: [(f64, f64); 4] = std::array::from_fn(|k| {
                let mag = |u: f64| 10f64.powf(-300.0 + 600.0 * u);
                let (y, x) = match (i + k) % 3 {
                    0 => (mag(next()), mag(next())),
                    1 => {
                        let x = mag(next());
                        (x * (0.6 + 0.8 * next()), x)
                    }
                    _ => (next(), 1.0 + 1e-3 * (next() - 0.5)),
                };
                (if next() < 0.5 { y } else { -y }, if next() < 0.5 { x } else { -x })
            });
            let got = atan2_lanes(quad.map(|q| q.0), quad.map(|q| q.1));
            for (l, &(y, x)) in quad.iter().enumerate() {
                let want = y.abs().atan2(x);
                worst = worst.max((got[l] - want).abs() / (f64::EPSILON * want.abs().max(f64::MIN_POSITIVE)));
            }
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
        use std::f64::consts::{FRAC_PI_2, PI};
        let y = [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, -1.0, f64::NAN];
        let x = [1.0, -1.0, 0.0, -0.0, 0.0, -0.0, f64::INFINITY, 1.0];
        let got = atan2_lanes(y, x);
        // Eight lanes (two registers side by side) are two groups of four, bit for bit.
        let halves = [
            atan2_lanes::<4>(y[..4].try_into().unwrap(), x[..4].try_into().unwrap()),
            atan2_lanes::<4>(y[4..].try_into().unwrap(), x[4..].try_into().unwrap()),
        ]
        .concat();
        assert_eq!(got.map(f64::to_bits)[..], halves.iter().map(|v| v.to_bits()).collect::<Vec<_>>()[..]);
        assert_eq!(got[..7], [0.0, PI, 0.0, PI, FRAC_PI_2, FRAC_PI_2, 0.0]);
        assert!(got[7].is_nan() && atan2_lanes([0.0; 4], [f64::NAN; 4])[0].is_nan());
    }

    /// `angle_between_lanes` against `angle_between` on unit vectors from 1e-9 rad to pi apart.
    #[test]
    fn angle_between_lanes_is_the_scalar_to_two_ulps() {
        let mut worst = 0.0f64;
        for i in 0..4000 {
            let a: [[f64; 3]; 4] = std::array::from_fn(|l| sun_from_angles(0.001 * (i + l) as f64, 0.7 * i as f64));
            let b: [[f64; 3]; 4] = std::array::from_fn(|l| {
                sun_from_angles(0.001 * (i + l) as f64 + 10f64.powf(-9.0 + 9.5 * l as f64 / 4.0), 0.7 * i as f64 + 0.1)
            });
            let soa =
                |v: &[[f64; 3]; 4]| -> [[f64; 4]; 3] { std::array::from_fn(|k| std::array::from_fn(|l| v[l][k])) };
            let got = angle_between_lanes(&soa(&a), &soa(&b));
            for l in 0..4 {
                let want = angle_between(a[l], b[l]);
                worst = worst.max((got[l] - want).abs() / (f64::EPSILON * want));
            }
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
    }

    /// The inverse model's shortcut inside the FOV gives the exact `atan2` test's answer, on
    /// vectors within 1e-9 rad of the edge and a few ulp inside it (a shortcut that reaches even
    /// 1e-15 beyond the edge fails here).
    #[test]
    fn fov_shortcut_agrees_with_the_exact_test_at_the_edge() {
        let sensor = Sensor::ss411();
        let model = sensor.inverse_model();
        let fov = sensor.fov_half_angle();
        let mut x = 0x2545_f491_4f6c_dd1du64;
        let (mut inside, mut outside) = (0, 0);
        for i in 0..200_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let u = (x >> 11) as f64 / (1u64 << 53) as f64;
            // Offsets from 1e-17 to 1e-9 rad either side, and some scaled off unit length.
            let d = (if i % 2 == 0 { 1.0 } else { -1.0 }) * 10f64.powf(-17.0 + 8.0 * u);
            let v = if i % 4 < 2 {
                sun_from_angles(fov + d, 7.0 * u).map(|c| c * (1.0 + (i % 3) as f64 * 1e-3))
            } else {
                // s_z a few ulp above cos(FOV) with the tangential part a few ulp off unit length:
                // the vectors nearest the edge that a shortcut on s_z alone could take.
                let z = f64::from_bits(fov.cos().to_bits() + (x >> 60));
                let r = (1.0 - z * z).sqrt() * (1.0 + ((x >> 56) & 15) as f64 * f64::EPSILON - 4.0 * f64::EPSILON);
                [r * (7.0 * u).cos(), r * (7.0 * u).sin(), z]
            };
            let exact = sensor.check_sun(v);
            assert_eq!(sensor.check_sun_within(v, model.surely_inside), exact, "offset {d:e}");
            if exact.is_ok() {
                inside += 1
            } else {
                outside += 1
            }
        }
        assert!(inside > 50_000 && outside > 50_000, "{inside} inside, {outside} outside");
    }

    /// The four-lane inverse model gives `apply`'s bits wherever it answers, and declines every
    /// peak set `apply` refuses: random positions over and beyond the array (both chips, the
    /// gap), NaN and infinite positions, a sensor with gaps and a roll, suns near the FOV edge
    /// and past the refraction limit.
    #[test]
    fn inverse_lanes_equal_the_one_at_a_time_model() {
        let mut sensor = Sensor::ss411();
        (sensor.gap_long, sensor.gap_trans, sensor.phi, sensor.psi) = (3e-5, 1e-5, 0.01, 0.8);
        let model = sensor.inverse_model();
        let mut next = uniform(0x9e37_79b9_7f4a_7c15u64);
        let (mut answered, mut declined) = (0, 0);
        for case in 0..20_000 {
            let set = |next: &mut dyn FnMut() -> f64| -> [f64; 4] {
                match case % 5 {
                    // Peaks of a real sun (from the forward model), inside and near the edge.
                    0 | 1 => {
                        let zeta =
                            if case % 5 == 0 { 1.2 * next() } else { sensor.fov_half_angle() + 1e-6 * (next() - 0.5) };
                        sensor
                            .forward(sun_from_angles(zeta, 7.0 * next()))
                            .map(|p| p.positions())
                            .unwrap_or([f64::NAN; 4])
                    }
                    2 => std::array::from_fn(|_| -3.0 + 262.0 * next()),
                    3 => std::array::from_fn(|_| 127.5 + (next() - 0.5) * 1e-9),
                    _ => [f64::NAN, f64::INFINITY, 10.0, -0.5 - 1e-12].map(|v| if next() < 0.5 { v } else { 100.0 }),
                }
            };
            let m: [[f64; 4]; 4] = std::array::from_fn(|_| set(&mut next));
            let (s, plain): ([[f64; 4]; 3], [bool; 4]) =
                model.apply_soa(&std::array::from_fn(|k| std::array::from_fn(|l| m[l][k])));
            for (l, got) in (0..4).map(|l| plain[l].then_some([s[0][l], s[1][l], s[2][l]])).enumerate() {
                match got {
                    Some(v) => {
                        let want = model.apply(m[l]).expect("lanes answered where apply refuses");
                        assert_eq!(v.map(f64::to_bits), want.map(f64::to_bits), "case {case} lane {l}: {:?}", m[l]);
                        answered += 1;
                    }
                    None => declined += 1,
                }
            }
        }
        assert!(answered > 30_000 && declined > 10_000, "{answered} answered, {declined} declined");
    }

    #[test]
    fn unit_keeps_direction_at_any_scale() {
        let d = [0.6, 0.0, 0.8];
        for k in [1e200, 1e-170, 3.0, 1.0] {
            let u = unit(d.map(|c| c * k)).unwrap();
            assert!(angle_between(u, d) < 1e-15 && ((u[0] * u[0] + u[2] * u[2]) - 1.0).abs() < 1e-15, "{k}");
        }
        assert_eq!(unit([0.0; 3]), None);
        assert_eq!(unit([f64::NAN, 0.0, 1.0]), None);
        assert_eq!(unit([f64::INFINITY, 0.0, 1.0]), None);
    }
}
