//! How the sensor is held relative to its truth: the lab's three-axis rotary platform with a
//! lamp at finite distance (eq 2.42), or a plain boresight rotation for sets whose truth is a
//! sun vector. Frames and senses are fixed in `docs/geometry.md` ("Lab mounting").

use glam::{DMat3, DVec3};
use serde::{Deserialize, Serialize};

/// Lab mounting parameters of eq 2.42 (all zero = ideal mount).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct LabMounting {
    /// Tip: rotation about the sensor x axis between mounting face and sensor \[rad\].
    pub eta1: f64,
    /// Tilt: rotation about the sensor y axis \[rad\].
    pub eta2: f64,
    /// Lamp position r1 (lab frame, from the platform's centre of rotation), y component, in
    /// units of its x component (the thesis fixes r1_x = 1, the scale drops out on normalising).
    pub r1_y: f64,
    /// Lamp position r1, z component, in units of r1_x.
    pub r1_z: f64,
    /// Sensor origin r2 from the centre of rotation, in mounting-frame axes, units of r1_x.
    pub r2: [f64; 3],
}

/// One platform command: outer, middle and inner axis angles \[rad\].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlatformCommand {
    /// Outer axis (azimuth): about the lab's vertical z.
    pub a1: f64,
    /// Middle axis (elevation): about the platform's y after a1.
    pub a2: f64,
    /// Inner axis (roll): about the platform's x after a1 and a2 (at home, the lamp line).
    pub a3: f64,
}

/// The mounting frame expressed in platform axes: boresight (mount z) = platform x (toward the
/// lamp at home), mount x = platform y, mount y = platform z. A proper rotation (cyclic).
fn mount_to_platform() -> DMat3 {
    DMat3::from_cols(DVec3::Y, DVec3::Z, DVec3::X)
}

impl PlatformCommand {
    /// K: platform-to-lab rotation, `Rz(a1) Ry(a2) Rx(a3)` (outer to inner, active, right-handed).
    pub fn kinematics(&self) -> DMat3 {
        DMat3::from_rotation_z(self.a1) * DMat3::from_rotation_y(self.a2) * DMat3::from_rotation_x(self.a3)
    }
}

impl LabMounting {
    /// Tip/tilt rotation `Rx(eta1) Ry(eta2)`: mounting-frame components → sensor-frame components.
    pub fn tip_tilt(&self) -> DMat3 {
        DMat3::from_rotation_x(self.eta1) * DMat3::from_rotation_y(self.eta2)
    }

    /// Eq 2.42: the unit sun vector the sensor sees for a platform command,
    /// `s ∝ Rx(eta1) Ry(eta2) (Cᵀ K⁻¹ r1 − r2)` with C the fixed mount-to-platform relabelling.
    /// The thesis writes `+ r2` for r2 taken from the sensor to the centre of rotation; here r2
    /// points from the centre of rotation to the sensor, so the sensor-to-lamp vector is r1 − r2.
    pub fn sun_vector(&self, cmd: PlatformCommand) -> [f64; 3] {
        let r1 = DVec3::new(1.0, self.r1_y, self.r1_z);
        let lamp_in_mount = mount_to_platform().transpose() * (cmd.kinematics().transpose() * r1);
        let v = self.tip_tilt() * (lamp_in_mount - DVec3::from_array(self.r2));
        v.normalize().to_array()
    }

    /// The platform command (roll `a3` given) that shows the sensor the unit sun vector `s0`:
    /// the ideal mount's closed form, refined by Newton's method on the two tangential components.
    pub fn command_for(&self, s0: [f64; 3], a3: f64) -> Option<PlatformCommand> {
        let mut cmd = ideal_command(s0);
        cmd.a3 = a3;
        for _ in 0..50 {
            let f = residual(self, cmd, s0);
            if f[0].abs().max(f[1].abs()) < 1e-15 {
                return Some(cmd);
            }
            let e = 1e-7;
            let fa = residual(self, PlatformCommand { a1: cmd.a1 + e, ..cmd }, s0);
            let fb = residual(self, PlatformCommand { a2: cmd.a2 + e, ..cmd }, s0);
            let j = [[(fa[0] - f[0]) / e, (fb[0] - f[0]) / e], [(fa[1] - f[1]) / e, (fb[1] - f[1]) / e]];
            let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
            if det.abs() < 1e-300 || !det.is_finite() {
                return None;
            }
            cmd.a1 -= (j[1][1] * f[0] - j[0][1] * f[1]) / det;
            cmd.a2 -= (-j[1][0] * f[0] + j[0][0] * f[1]) / det;
        }
        let f = residual(self, cmd, s0);
        (f[0].abs().max(f[1].abs()) < 1e-12).then_some(cmd)
    }
}

fn residual(m: &LabMounting, cmd: PlatformCommand, s0: [f64; 3]) -> [f64; 2] {
    let s = m.sun_vector(cmd);
    [s[0] - s0[0], s[1] - s0[1]]
}

/// Closed-form command for the ideal mount with zero roll: the sensor sees
/// `s = (-sin a1, sin a2 cos a1, cos a2 cos a1)`, so `a1 = asin(-s_x)`, `a2 = atan2(s_y, s_z)`.
pub fn ideal_command(s0: [f64; 3]) -> PlatformCommand {
    let a1 = (-s0[0]).atan2(s0[1].hypot(s0[2]));
    let a2 = s0[1].atan2(s0[2]);
    PlatformCommand { a1, a2, a3: 0.0 }
}

/// Plain boresight mounting for sets whose truth is a sun vector in a reference frame:
/// `s_sensor = Rx(rx) Ry(ry) Rz(rz) s_truth` (small alignment angles, radians).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BoresightMounting {
    pub rx: f64,
    pub ry: f64,
    pub rz: f64,
}

impl BoresightMounting {
    /// The truth-to-sensor rotation.
    pub fn rotation(&self) -> DMat3 {
        DMat3::from_rotation_x(self.rx) * DMat3::from_rotation_y(self.ry) * DMat3::from_rotation_z(self.rz)
    }
    /// The sun vector the sensor sees.
    pub fn apply(&self, s_truth: [f64; 3]) -> [f64; 3] {
        (self.rotation() * DVec3::from_array(s_truth)).to_array()
    }
}

/// Physical range of the mounting parameters, as (key, reason).
pub fn validate(m: &LabMounting) -> Result<(), (String, String)> {
    let named =
        [("mounting.eta1", m.eta1), ("mounting.eta2", m.eta2), ("mounting.r1_y", m.r1_y), ("mounting.r1_z", m.r1_z)];
    for (k, v) in named.into_iter().chain(m.r2.iter().map(|&v| ("mounting.r2", v))) {
        if !v.is_finite() {
            return Err((k.into(), format!("{v} is not finite")));
        }
    }
    if m.eta1.abs() > 0.5 || m.eta2.abs() > 0.5 {
        return Err(("mounting.eta1".into(), "tip/tilt beyond 0.5 rad is not a mounting offset".into()));
    }
    if DVec3::from_array(m.r2).length() >= 0.5 {
        return Err(("mounting.r2".into(), "sensor offset must be under half the lamp distance".into()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::geometry::{angle_between, sun_from_angles};

    #[test]
    fn home_position_looks_at_the_lamp() {
        let s = LabMounting::default().sun_vector(PlatformCommand::default());
        assert!(angle_between(s, [0.0, 0.0, 1.0]) < 1e-15);
    }

    #[test]
    fn single_axis_moves_have_the_documented_sense() {
        let m = LabMounting::default();
        let a = 0.3_f64;
        // Azimuth +a turns the platform toward lab +y, so the lamp drifts to sensor -x.
        let s = m.sun_vector(PlatformCommand { a1: a, ..Default::default() });
        assert!(angle_between(s, [-a.sin(), 0.0, a.cos()]) < 1e-15, "{s:?}");
        // Elevation +a: the lamp appears toward sensor +y.
        let s = m.sun_vector(PlatformCommand { a2: a, ..Default::default() });
        assert!(angle_between(s, [0.0, a.sin(), a.cos()]) < 1e-15, "{s:?}");
        // Roll about the lamp line leaves the boresight sun where it is.
        let s = m.sun_vector(PlatformCommand { a3: a, ..Default::default() });
        assert!(angle_between(s, [0.0, 0.0, 1.0]) < 1e-15);
    }

    #[test]
    fn ideal_closed_form_round_trips() {
        let m = LabMounting::default();
        for i in 0..50 {
            let s = sun_from_angles((i as f64 * 1.37) % 1.2, i as f64 * 0.71);
            let back = m.sun_vector(ideal_command(s));
            assert!(angle_between(s, back) < 1e-14);
        }
    }

    #[test]
    fn newton_command_round_trips_a_real_mount() {
        let m = LabMounting { eta1: 0.01, eta2: -0.02, r1_y: 0.003, r1_z: -0.004, r2: [0.01, -0.02, 0.03] };
        for i in 0..50 {
            let s = sun_from_angles((i as f64 * 1.37) % 1.2, i as f64 * 0.71);
            let cmd = m.command_for(s, 0.1).expect("converges");
            assert!(angle_between(s, m.sun_vector(cmd)) < 1e-12);
        }
    }

    #[test]
    fn finite_lamp_distance_parallax() {
        // Sensor displaced 0.01 (lamp distances) along its own +x: the lamp appears at -x by atan(0.01).
        let m = LabMounting { r2: [0.01, 0.0, 0.0], ..Default::default() };
        let s = m.sun_vector(PlatformCommand::default());
        let expect = (-0.01f64).atan2(1.0);
        assert!((s[0].atan2(s[2]) - expect).abs() < 1e-15);
    }

    #[test]
    fn tip_tilt_matches_rodrigues() {
        let m = LabMounting { eta1: 0.2, ..Default::default() };
        let s = m.sun_vector(PlatformCommand::default());
        // Rx(0.2) applied to +z: (0, -sin, cos).
        assert!(angle_between(s, [0.0, -(0.2f64).sin(), (0.2f64).cos()]) < 1e-15);
    }
}
