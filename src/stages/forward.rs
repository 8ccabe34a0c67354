//! Contract of `shaders/forward.wgsl` (the forward model for a batch of sun vectors in f32),
//! shared by its CPU twin [`crate::cpu::forward`] and its host [`crate::gpu::forward`].
//!
//! Bindings: 0 = [`ForwardParams`] (uniform), 1 = sun vectors `[f32; 4]` (storage, read),
//! 2 = [`ForwardOut`] (storage, read_write).

use crate::sensor::{GeometryError, PeakSet, Sensor};
use bytemuck::{Pod, Zeroable};
use rayon::prelude::*;

/// WGSL source of the forward kernel.
pub const FORWARD_WGSL: &str = include_str!("../../shaders/forward.wgsl");

/// Threads per workgroup, `@workgroup_size` in the shader.
pub const WORKGROUP_SIZE: u32 = 64;

/// Most sun vectors per dispatch: 32 MiB of output, well inside lavapipe's 128 MiB per binding.
pub const MAX_CHUNK: usize = 1 << 20;

/// Status codes written by the shader; keep in sync with shaders/forward.wgsl.
pub const STATUS_OK: u32 = 0;
/// [`GeometryError::NotFinite`] or [`GeometryError::ZeroVector`].
pub const STATUS_INVALID_INPUT: u32 = 1;
/// [`GeometryError::BehindSensor`].
pub const STATUS_BEHIND_SENSOR: u32 = 2;
/// [`GeometryError::OutOfFov`].
pub const STATUS_OUT_OF_FOV: u32 = 3;
/// [`GeometryError::OffArray`].
pub const STATUS_OFF_ARRAY: u32 = 4;
/// [`GeometryError::InGap`].
pub const STATUS_IN_GAP: u32 = 5;
/// [`GeometryError::NoRefraction`] (never produced by the forward model).
pub const STATUS_NO_SOLUTION: u32 = 6;

/// Status code of a forward-model error.
pub fn status_code(e: &GeometryError) -> u32 {
    match e {
        GeometryError::NotFinite | GeometryError::ZeroVector => STATUS_INVALID_INPUT,
        GeometryError::BehindSensor => STATUS_BEHIND_SENSOR,
        GeometryError::OutOfFov { .. } => STATUS_OUT_OF_FOV,
        GeometryError::OffArray { .. } => STATUS_OFF_ARRAY,
        GeometryError::InGap { .. } => STATUS_IN_GAP,
        GeometryError::NoRefraction => STATUS_NO_SOLUTION,
    }
}

/// The CSV status word of a code: `"ok"` or the matching [`GeometryError::status`].
pub fn status_name(code: u32) -> &'static str {
    match code {
        STATUS_OK => "ok",
        STATUS_INVALID_INPUT => "invalid_input",
        STATUS_BEHIND_SENSOR => "behind_sensor",
        STATUS_OUT_OF_FOV => "out_of_fov",
        STATUS_OFF_ARRAY => "off_array",
        STATUS_IN_GAP => "in_gap",
        STATUS_NO_SOLUTION => "no_solution",
        _ => "unknown",
    }
}

/// Uniform parameters of the forward kernel, derived from a [`Sensor`] in f64.
/// Keep in sync with `struct ForwardParams` in shaders/forward.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct ForwardParams {
    /// Rotation by phi folded with 1/n: `(cos/n, sin/n, -sin/n, cos/n)`.
    pub rot: [f32; 4],
    /// Per peak: pixels per unit glass slope, `-h / (pitch * along)`.
    pub scale: [f32; 4],
    /// Per peak: chip-1 pixel at zero slope.
    pub offset1: [f32; 4],
    /// Per peak: chip-2 pixel at zero slope, gaps included.
    pub offset2: [f32; 4],
    /// `(cos fov, sin fov, 0, 0)`.
    pub fov: [f32; 4],
    /// `(chip_pixels - 0.5, pixels - 0.5, overlap_px, 0)`.
    pub limits: [f32; 4],
    /// `(number of sun vectors in the dispatch, 0, 0, 0)`.
    pub count: [u32; 4],
}

impl ForwardParams {
    /// Fold the sensor into per-peak `m = scale * slope + offset` constants (computed in f64).
    pub fn new(sensor: &Sensor, count: u32) -> ForwardParams {
        let (sp, cp) = sensor.phi.sin_cos();
        let inv_n = 1.0 / sensor.n_glass;
        let (s, c) = sensor.psi.sin_cos();
        let mut scale = [0.0; 4];
        let mut offset1 = [0.0; 4];
        let mut offset2 = [0.0; 4];
        for k in 0..4 {
            // Mirrors Sensor::strip_lines and Sensor::crossing: line = -h t + sign d.
            let (rho, along, shift, d) = if k < 2 {
                (sensor.rho_x, c, -sensor.gap_trans * s, sensor.d_x)
            } else {
                (sensor.rho_y, s, sensor.gap_trans * c, sensor.d_y)
            };
            let slit = if k % 2 == 0 { -d } else { d };
            let per_px = sensor.pixel_pitch * along;
            scale[k] = (-sensor.h / per_px) as f32;
            offset1[k] = ((slit - rho) / per_px) as f32;
            offset2[k] = (((slit - rho - shift) / along - sensor.gap_long) / sensor.pixel_pitch) as f32;
        }
        // The shader's test sin(zeta - fov) > 0 is exact for fov in (-pi/2, pi/2] since zeta < pi/2.
        let fov = sensor.fov_half_angle().clamp(-1.0, std::f64::consts::FRAC_PI_2);
        let (sf, cf) = fov.sin_cos();
        ForwardParams {
            rot: [cp * inv_n, sp * inv_n, -sp * inv_n, cp * inv_n].map(|v| v as f32),
            scale,
            offset1,
            offset2,
            fov: [cf as f32, sf as f32, 0.0, 0.0],
            limits: [
                (sensor.chip_pixels() as f64 - 0.5) as f32,
                (sensor.pixels as f64 - 0.5) as f32,
                sensor.field.overlap_px as f32,
                0.0,
            ],
            count: [count, 0, 0, 0],
        }
    }
}

/// One sun vector's result. Keep in sync with `struct ForwardOut` in shaders/forward.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct ForwardOut {
    /// Pixel positions `[m_x1, m_x2, m_y1, m_y2]`; zero on error, except the offending
    /// position of an `off_array` peak.
    pub m: [f32; 4],
    /// Bit k set: peak k lies on chip 2 (0 on error).
    pub chip: u32,
    /// One of the `STATUS_*` codes.
    pub status: u32,
    /// Physical peak count (4, or 3 when peaks overlap); 0 on error.
    pub count: u32,
    /// Bits 0..3: overlapping pairs, bit `2 i + (j - 2)` for x peak i and y peak j;
    /// bits 8..10: the failing peak of `off_array` / `in_gap`.
    pub detail: u32,
}

impl ForwardOut {
    /// Encode the f64 model's result in the shader's layout.
    pub fn from_result(r: &Result<PeakSet, GeometryError>) -> ForwardOut {
        let mut o = ForwardOut::zeroed();
        match r {
            Ok(p) => {
                for (k, peak) in p.peaks.iter().enumerate() {
                    o.m[k] = peak.m as f32;
                    if peak.chip == 2 {
                        o.chip |= 1 << k;
                    }
                }
                for &(i, j) in p.overlaps.iter().flatten() {
                    o.detail |= 1 << (2 * i + (j - 2));
                }
                o.count = p.physical_count() as u32;
            }
            Err(e) => {
                o.status = status_code(e);
                match *e {
                    GeometryError::OffArray { peak, m } => {
                        o.m[peak] = m as f32;
                        o.detail = (peak as u32) << 8;
                    }
                    GeometryError::InGap { peak } => o.detail = (peak as u32) << 8,
                    _ => {}
                }
            }
        }
        o
    }

    /// True when the peaks are valid.
    pub fn is_ok(&self) -> bool {
        self.status == STATUS_OK
    }

    /// The CSV status word.
    pub fn status_name(&self) -> &'static str {
        status_name(self.status)
    }

    /// Chip (1 or 2) of peak `k`.
    pub fn chip_of(&self, k: usize) -> u8 {
        1 + ((self.chip >> k) & 1) as u8
    }

    /// Overlapping `(x, y)` peak pairs, as in [`PeakSet::overlaps`].
    pub fn overlaps(&self) -> [Option<(usize, usize)>; 2] {
        let mut out = [None; 2];
        let mut n = 0;
        for i in 0..2 {
            for j in 2..4 {
                if self.detail & (1 << (2 * i + (j - 2))) != 0 && n < 2 {
                    out[n] = Some((i, j));
                    n += 1;
                }
            }
        }
        out
    }

    /// The peak that failed, for `off_array` and `in_gap`.
    pub fn failing_peak(&self) -> Option<usize> {
        matches!(self.status, STATUS_OFF_ARRAY | STATUS_IN_GAP).then_some(((self.detail >> 8) & 7) as usize)
    }
}

/// Pack a sun vector for upload: scaled by its largest component in f64 (so no f32 overflow or
/// underflow changes its direction), `w = 0`. Non-finite input stays non-finite.
pub fn pack_sun(s: [f64; 3]) -> [f32; 4] {
    let big = s.iter().fold(0.0_f64, |a, c| a.max(c.abs()));
    let k = if big.is_finite() && big > 0.0 { big } else { 1.0 };
    [(s[0] / k) as f32, (s[1] / k) as f32, (s[2] / k) as f32, 0.0]
}

/// [`pack_sun`] over a batch.
pub fn pack_suns(suns: &[[f64; 3]]) -> Vec<[f32; 4]> {
    suns.par_iter().map(|&s| pack_sun(s)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_match_the_shader() {
        assert_eq!(size_of::<ForwardParams>(), 112);
        assert_eq!(size_of::<ForwardOut>(), 32);
    }

    #[test]
    fn status_names_match_geometry_errors() {
        let errors = [
            GeometryError::NotFinite,
            GeometryError::ZeroVector,
            GeometryError::BehindSensor,
            GeometryError::OutOfFov { zeta_deg: 80.0, limit_deg: 70.0 },
            GeometryError::OffArray { peak: 2, m: -3.0 },
            GeometryError::InGap { peak: 1 },
            GeometryError::NoRefraction,
        ];
        for e in errors {
            assert_eq!(status_name(status_code(&e)), e.status());
            assert_eq!(ForwardOut::from_result(&Err(e)).status_name(), e.status());
        }
        assert_eq!(status_name(STATUS_OK), "ok");
        let off = ForwardOut::from_result(&Err(GeometryError::OffArray { peak: 2, m: -3.0 }));
        assert_eq!((off.failing_peak(), off.m[2]), (Some(2), -3.0));
    }

    #[test]
    fn params_reproduce_the_crossings() {
        let mut s = Sensor::ss411();
        (s.phi, s.psi, s.gap_long, s.gap_trans) = (0.01, 0.8, 2e-5, 1e-5);
        let p = ForwardParams::new(&s, 0);
        let t = [0.3, -0.2];
        let lines = [-s.h * t[0] - s.d_x, -s.h * t[0] + s.d_x, -s.h * t[1] - s.d_y, -s.h * t[1] + s.d_y];
        for (k, &c) in lines.iter().enumerate() {
            let tk = t[k / 2];
            let m1 = p.scale[k] as f64 * tk + p.offset1[k] as f64;
            let m2 = p.scale[k] as f64 * tk + p.offset2[k] as f64;
            assert!((m1 - s.crossing(k, c, 1)).abs() < 1e-4, "peak {k} chip 1");
            assert!((m2 - s.crossing(k, c, 2)).abs() < 1e-4, "peak {k} chip 2");
        }
    }

    #[test]
    fn pack_sun_keeps_direction() {
        assert_eq!(pack_sun([0.0, 3e300, 4e300]), [0.0, 0.75, 1.0, 0.0]);
        assert_eq!(pack_sun([1e-300, 0.0, 2e-300]), [0.5, 0.0, 1.0, 0.0]);
        assert!(pack_sun([f64::NAN, 0.0, 1.0])[0].is_nan());
        assert_eq!(pack_sun([0.0; 3]), [0.0; 4]);
    }
}
