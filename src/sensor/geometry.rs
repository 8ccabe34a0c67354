//! Forward and inverse sensor models in f64 (thesis §2.1, §3.3). Derivations in `docs/geometry.md`.

use super::Sensor;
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

    /// Where the four strips' centre lines lie on the array plane: `[X1, X2, Y1, Y2]` [m].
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

    /// [`InverseModel::apply`] of four peak sets at once, as four lanes: the same operations in
    /// the same order per lane, in loops the compiler turns into vector divisions and square
    /// roots. A lane is `Some` where `apply` gives `Ok` by its common path (on the array, refracted,
    /// s_z clear of the FOV edge), with `apply`'s bits; `None` where the caller must ask `apply`
    /// (an error, or a sun within 1e-12 of the edge's cosine).
    pub fn apply_lanes(&self, m: &[[f64; 4]; 4]) -> [Option<[f64; 3]>; 4] {
        let sensor = self.sensor;
        let (s, c) = self.psi;
        let (sp, cp) = self.phi;
        let (hi, edge) = (sensor.pixels as f64 - 0.5, sensor.chip_pixels() as f64 - 0.5);
        let mut plain = [true; 4];
        let mut plane = [[0.0; 4]; 4]; // [peak][lane]
        for (k, pk) in plane.iter_mut().enumerate() {
            for l in 0..4 {
                let v = m[l][k];
                plain[l] &= v.is_finite() && v >= -0.5 && v <= hi;
                // As `Sensor::plane_coordinate`.
                let chip2 = v >= edge;
                let tau = v * sensor.pixel_pitch + if chip2 { sensor.gap_long } else { 0.0 };
                let g = if chip2 { sensor.gap_trans } else { 0.0 };
                pk[l] = if k < 2 { sensor.rho_x + tau * c - g * s } else { sensor.rho_y + tau * s + g * c };
            }
        }
        let mut out = [[0.0; 3]; 4];
        let mut sz = [0.0; 4];
        let (mut t0, mut t1) = ([0.0; 4], [0.0; 4]);
        for l in 0..4 {
            t0[l] = -(0.5 * (plane[0][l] + plane[1][l])) / sensor.h;
            t1[l] = -(0.5 * (plane[2][l] + plane[3][l])) / sensor.h;
            sz[l] = 1.0 / (1.0 + t0[l] * t0[l] + t1[l] * t1[l]).sqrt();
        }
        let mut norm = [0.0; 4];
        for l in 0..4 {
            // As `sun_from_slopes`, then `check_sun_within`.
            let (sx, sy) = (t0[l] * sz[l], t1[l] * sz[l]);
            let x = sensor.n_glass * (sx * cp - sy * sp);
            let y = sensor.n_glass * (sx * sp + sy * cp);
            let tan2 = x * x + y * y;
            plain[l] &= tan2 < 1.0;
            out[l] = [x, y, (1.0 - tan2).sqrt()];
            let o = out[l];
            norm[l] = (o[0] * o[0] + o[1] * o[1] + o[2] * o[2]).sqrt();
        }
        for l in 0..4 {
            let o = out[l];
            plain[l] &= o.iter().all(|v| v.is_finite()) && norm[l] != 0.0 && norm[l].is_finite();
            out[l] = o.map(|v| v / norm[l]);
            plain[l] &= out[l][2] > 0.0 && out[l][2] > self.surely_inside;
        }
        std::array::from_fn(|l| plain[l].then_some(out[l]))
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

/// Unit vector at `zeta` off boresight and `azimuth` from +x toward +y [rad].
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
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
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
            for (l, got) in model.apply_lanes(&m).into_iter().enumerate() {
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
