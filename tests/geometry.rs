//! The f64 sensor model against closed forms, an independent 3-D ray trace, and round trips.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use suncal::sensor::geometry::{angle_between, sun_from_angles};
use suncal::sensor::{GeometryError, Sensor};

/// A random but physically valid sensor around the SS-411 values, gaps included.
fn random_sensor(rng: &mut ChaCha8Rng) -> Sensor {
    let mut s = Sensor::ss411();
    s.phi = rng.random_range(-0.05..0.05);
    s.psi = rng.random_range(0.70..0.87);
    s.rho_x = -5.7e-3 + rng.random_range(-3e-4..3e-4);
    s.rho_y = -5.7e-3 + rng.random_range(-3e-4..3e-4);
    s.h = rng.random_range(3.6e-3..4.4e-3);
    s.d_x = 7.5e-4 * rng.random_range(0.95..1.05);
    s.d_y = 2.5e-4 * rng.random_range(0.95..1.05);
    s.n_glass = rng.random_range(1.45..1.60);
    s.gap_long = rng.random_range(0.0..6e-5);
    s.gap_trans = rng.random_range(-3e-5..3e-5);
    s
}

/// Uniform over the spherical cap of half angle `zmax`.
fn random_sun(rng: &mut ChaCha8Rng, zmax: f64) -> [f64; 3] {
    let cz = 1.0 - rng.random::<f64>() * (1.0 - zmax.cos());
    sun_from_angles(cz.acos(), rng.random_range(0.0..std::f64::consts::TAU))
}

/// Independent model: vector Snell's law at the mask, a ray from each slit to the array plane,
/// and a 2-D line-line intersection with each chip's line. Shares no code with the crate.
fn ray_trace(s: &Sensor, s0: [f64; 3]) -> [(f64, f64); 4] {
    let n = (s0[0] * s0[0] + s0[1] * s0[1] + s0[2] * s0[2]).sqrt();
    // Incoming light direction d = -s0, expressed in the sensor (mask) frame rotated by +phi.
    let (sp, cp) = s.phi.sin_cos();
    let d = [-(s0[0] * cp + s0[1] * sp) / n, -(-s0[0] * sp + s0[1] * cp) / n, -s0[2] / n];
    let r = 1.0 / s.n_glass;
    let ci = -d[2]; // cosine of incidence against the +z normal
    let ct = (1.0 - r * r * (1.0 - ci * ci)).sqrt();
    let t = [r * d[0], r * d[1], r * d[2] + (r * ci - ct)];
    let lam = s.h / -t[2];
    let (u, v) = ((s.psi.cos(), s.psi.sin()), (-s.psi.sin(), s.psi.cos()));
    let mut out = [(0.0, 0.0); 4];
    for (k, o) in out.iter_mut().enumerate() {
        let sign = if k % 2 == 0 { -1.0 } else { 1.0 };
        // Strip: a point and its direction in the array plane (x strips run along y).
        let (p, dir) = if k < 2 {
            ((sign * s.d_x + lam * t[0], 0.0), (0.0, 1.0))
        } else {
            ((0.0, sign * s.d_y + lam * t[1]), (1.0, 0.0))
        };
        let mut m = [0.0; 2];
        for (chip, mc) in m.iter_mut().enumerate() {
            let g = if chip == 0 { 0.0 } else { s.gap_trans };
            let q = (s.rho_x + g * v.0, s.rho_y + g * v.1);
            // q + tau*u = p + mu*dir  →  tau*u - mu*dir = p - q  (Cramer's rule)
            let (bx, by) = (p.0 - q.0, p.1 - q.1);
            let det = u.0 * -dir.1 - (-dir.0) * u.1;
            let tau = (bx * -dir.1 - (-dir.0) * by) / det;
            *mc = (tau - if chip == 0 { 0.0 } else { s.gap_long }) / s.pixel_pitch;
        }
        *o = (m[0], m[1]);
    }
    out
}

#[test]
fn boresight_closed_form() {
    let s = Sensor::ss411();
    let p = s.forward([0.0, 0.0, 1.0]).unwrap();
    let k = s.pixel_pitch * s.psi.cos();
    let expect = [(-s.d_x - s.rho_x) / k, (s.d_x - s.rho_x) / k, (-s.d_y - s.rho_y) / k, (s.d_y - s.rho_y) / k];
    for i in 0..4 {
        assert!((p.peaks[i].m - expect[i]).abs() < 1e-12, "{i}: {:?} vs {expect:?}", p.positions());
    }
    assert_eq!(p.physical_count(), 4);
}

#[test]
fn forward_matches_independent_ray_trace() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut compared = 0;
    for trial in 0..200 {
        let s = if trial == 0 { Sensor::ss411() } else { random_sensor(&mut rng) };
        for _ in 0..200 {
            let s0 = random_sun(&mut rng, s.fov_half_angle());
            let Ok(p) = s.forward(s0) else { continue };
            let rt = ray_trace(&s, s0);
            for k in 0..4 {
                let want = if p.peaks[k].chip == 1 { rt[k].0 } else { rt[k].1 };
                assert!((p.peaks[k].m - want).abs() < 1e-9, "peak {k}: {} vs {want}", p.peaks[k].m);
                // The chip rule: chip 1 exactly when its own crossing is below the edge.
                assert_eq!(p.peaks[k].chip == 1, rt[k].0 < 127.5);
            }
            compared += 1;
        }
    }
    assert!(compared > 20_000, "only {compared} suns had peaks");
}

#[test]
fn inverse_undoes_forward_to_1e12_for_random_sensors() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (mut n, mut worst, mut worst_m) = (0usize, 0.0f64, 0.0f64);
    for _ in 0..300 {
        let s = random_sensor(&mut rng);
        for _ in 0..300 {
            let s0 = random_sun(&mut rng, s.fov_half_angle());
            let Ok(p) = s.forward(s0) else { continue };
            let back = s.inverse(p.positions()).unwrap();
            worst = worst.max(angle_between(s0, back));
            // And the other way round: forward(inverse(m)) = m.
            let again = s.forward(back).unwrap().positions();
            for k in 0..4 {
                worst_m = worst_m.max((again[k] - p.peaks[k].m).abs());
            }
            n += 1;
        }
    }
    assert!(n > 50_000, "only {n} suns had peaks");
    assert!(worst < 1e-12, "worst round-trip angle {worst:e} rad");
    assert!(worst_m < 1e-9, "worst m round trip {worst_m:e} px");
}

#[test]
fn whole_70_degree_field_has_peaks_on_the_default_sensor() {
    let s = Sensor::ss411();
    for i in 0..=140 {
        for j in 0..72 {
            let zeta = (i as f64 * 0.5).to_radians();
            let s0 = sun_from_angles(zeta, (j as f64 * 5.0).to_radians());
            let p = s.forward(s0).unwrap_or_else(|e| panic!("zeta {} az {}: {e}", i as f64 * 0.5, j * 5));
            let m = p.positions();
            assert!(m[0] < m[1] && m[2] < m[3], "{m:?}");
        }
    }
}

#[test]
fn three_peak_case_is_flagged() {
    let s = Sensor::ss411();
    let mut seen = 0;
    for i in 0..200 {
        for j in 0..200 {
            let s0 = sun_from_angles((i as f64 * 0.35).to_radians(), (j as f64 * 1.8).to_radians());
            let p = s.forward(s0).unwrap();
            let m = p.positions();
            let close = (0..2).any(|a| (2..4).any(|b| (m[a] - m[b]).abs() < s.field.overlap_px));
            assert_eq!(close, p.physical_count() == 3);
            seen += close as usize;
        }
    }
    assert!(seen > 0, "no 3-peak image anywhere in the field");
}

#[test]
fn invalid_suns_are_typed_errors_never_nan() {
    let s = Sensor::ss411();
    assert_eq!(s.forward([0.0, 0.0, -1.0]), Err(GeometryError::BehindSensor));
    assert_eq!(s.forward([1.0, 0.0, 0.0]), Err(GeometryError::BehindSensor));
    assert_eq!(s.forward([0.0, 0.0, 0.0]), Err(GeometryError::ZeroVector));
    assert_eq!(s.forward([f64::NAN, 0.0, 1.0]), Err(GeometryError::NotFinite));
    let e = s.forward(sun_from_angles(75f64.to_radians(), 0.3)).unwrap_err();
    assert_eq!(e.status(), "out_of_fov");
    // A wide field on a narrow array: the x1 strip slides off pixel 0.
    let mut wide = s.clone();
    wide.field.fov_half_angle_deg = 89.0;
    wide.h = 12e-3;
    let e = wide.forward(sun_from_angles(80f64.to_radians(), std::f64::consts::FRAC_PI_4)).unwrap_err();
    assert_eq!(e.status(), "off_array", "{e}");
    // Non-unit input is normalised.
    let a = s.forward([0.1, 0.2, 1.0]).unwrap();
    let b = s.forward([0.3, 0.6, 3.0]).unwrap();
    assert!((a.peaks[0].m - b.peaks[0].m).abs() < 1e-12);
}

#[test]
fn a_strip_in_the_chip_gap_is_reported() {
    let mut s = Sensor::ss411();
    s.gap_long = 10.0 * s.pixel_pitch;
    // Walk a sun along the array diagonal until the x1 strip crosses chip 1's end.
    let mut in_gap = 0;
    for i in 0..2000 {
        let zeta = (i as f64 * 0.02).to_radians();
        match s.forward(sun_from_angles(zeta, std::f64::consts::PI * 1.25)) {
            Err(GeometryError::InGap { .. }) => in_gap += 1,
            Err(e) => panic!("{e}"),
            Ok(p) => assert!(p.peaks.iter().all(|q| q.m < 127.5 || q.m >= 127.5 && q.chip == 2)),
        }
    }
    assert!(in_gap > 0);
}

#[test]
fn inverse_rejects_impossible_peaks() {
    let s = Sensor::ss411();
    assert_eq!(s.inverse([f64::NAN, 1.0, 2.0, 3.0]), Err(GeometryError::NotFinite));
    assert_eq!(s.inverse([-3.0, 1.0, 2.0, 3.0]).unwrap_err().status(), "off_array");
    // Peaks at the far ends imply a ray beyond the critical angle or out of view.
    let e = s.inverse([255.0, 255.0, 255.0, 255.0]).unwrap_err();
    assert!(matches!(e, GeometryError::NoRefraction | GeometryError::OutOfFov { .. }), "{e}");
}

#[test]
fn rotating_phi_rotates_the_sun() {
    // phi is a rotation about +z: turning the sensor by phi and the sun by phi gives the same peaks.
    let mut s = Sensor::ss411();
    let base = s.forward(sun_from_angles(0.4, 0.3)).unwrap().positions();
    s.phi = 0.2;
    let turned = s.forward(sun_from_angles(0.4, 0.5)).unwrap().positions();
    for k in 0..4 {
        assert!((base[k] - turned[k]).abs() < 1e-9);
    }
}
