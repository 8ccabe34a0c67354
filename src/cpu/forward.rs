//! CPU twin of `shaders/forward.wgsl`: same bindings in the same order (params, suns, out) and
//! the same [`ForwardOut`] layout, computed with the f64 [`Sensor::forward`] over rayon.
//!
//! Binding 0 is the [`Sensor`] itself: the shader's [`ForwardParams`](crate::stages::forward::ForwardParams)
//! are its f32 digest, and the twin uses the full-precision original.

use crate::sensor::Sensor;
use crate::stages::forward::ForwardOut;
use rayon::prelude::*;

/// Forward model of each packed sun vector `[x, y, z, _]` into `out` (the shorter of the two
/// slices sets the count, as the shader's `count` does).
pub fn forward(params: &Sensor, suns: &[[f32; 4]], out: &mut [ForwardOut]) {
    out.par_iter_mut().zip(suns.par_iter()).for_each(|(o, s)| {
        let s0 = [s[0] as f64, s[1] as f64, s[2] as f64];
        *o = ForwardOut::from_result(&params.forward(s0));
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::geometry::sun_from_angles;
    use crate::stages::forward::{pack_sun, STATUS_OK};

    fn sensors() -> Vec<Sensor> {
        let mut perturbed = Sensor::ss411();
        perturbed.phi = 0.01;
        perturbed.psi = 0.8;
        perturbed.n_glass = 1.47;
        perturbed.gap_long = 2e-5;
        perturbed.gap_trans = 1e-5;
        vec![Sensor::ss411(), perturbed]
    }

    fn suns() -> Vec<[f64; 3]> {
        let mut v = Vec::new();
        for i in 0..40 {
            for j in 0..36 {
                let zeta = (i as f64 * 2.2).to_radians();
                v.push(sun_from_angles(zeta, (j as f64 * 10.0 + 3.0).to_radians()));
            }
        }
        v.extend([[0.0, 0.0, 0.0], [f64::NAN, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 5.0]]);
        v
    }

    #[test]
    fn twin_matches_sensor_forward() {
        for sensor in sensors() {
            let packed: Vec<[f32; 4]> = suns().into_iter().map(pack_sun).collect();
            let mut out = vec![ForwardOut::from_result(&Err(crate::sensor::GeometryError::ZeroVector)); packed.len()];
            forward(&sensor, &packed, &mut out);
            for (p, o) in packed.iter().zip(&out) {
                let r = sensor.forward([p[0] as f64, p[1] as f64, p[2] as f64]);
                match r {
                    Ok(set) => {
                        assert_eq!(o.status, STATUS_OK);
                        assert_eq!(o.count as usize, set.physical_count());
                        assert_eq!(o.overlaps(), set.overlaps);
                        for (k, peak) in set.peaks.iter().enumerate() {
                            assert_eq!(o.m[k], peak.m as f32);
                            assert_eq!(o.chip_of(k), peak.chip);
                        }
                    }
                    Err(e) => assert_eq!(o.status_name(), e.status(), "{p:?}"),
                }
            }
        }
    }

    #[test]
    fn twin_covers_every_status() {
        let sensor = &sensors()[1];
        let packed: Vec<[f32; 4]> = suns().into_iter().map(pack_sun).collect();
        let mut out = vec![ForwardOut::from_result(&Err(crate::sensor::GeometryError::ZeroVector)); packed.len()];
        forward(sensor, &packed, &mut out);
        for want in ["ok", "invalid_input", "behind_sensor", "out_of_fov"] {
            assert!(out.iter().any(|o| o.status_name() == want), "no {want}");
        }
    }

    #[test]
    fn shorter_slice_sets_the_count() {
        let sensor = Sensor::ss411();
        let mut out = vec![ForwardOut::from_result(&Err(crate::sensor::GeometryError::ZeroVector)); 3];
        forward(&sensor, &[pack_sun([0.0, 0.0, 1.0])], &mut out);
        assert!(out[0].is_ok());
        assert_eq!(out[1].status_name(), "invalid_input");
    }
}
