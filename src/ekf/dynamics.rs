//! Rigid-body dynamics in the body frame (thesis §5.2, eq 5.12–5.17, exact solution §5.3).
//!
//! State `x = [w; s]`: the body rates `w` [rad/s] and the unit sun vector `s` seen in the body
//! frame (the sensor frame: boresight +z). Sign convention, fixed once for the whole module:
//! the sun is fixed in inertial space, so in the rotating body frame
//!
//! ```text
//! ds/dt = -w × s          (eq 5.17 with its sign corrected; eq 5.22's sign)
//! ```
//!
//! The thesis writes `+w × s` in eq 5.16/5.17 and `-w × s` in eq 5.22; only the minus sign
//! describes an inertially fixed vector (`s_body = Rᵀ s_inertial` with `Ṙ = R [w]×`).

use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Unit, Vector3};

/// A 3-vector of f64.
pub type Vec3 = Vector3<f64>;
/// A 3×3 matrix of f64.
pub type Mat3 = Matrix3<f64>;
/// The filter state `[w_x, w_y, w_z, s_x, s_y, s_z]` (eq 5.11).
pub type State = SVector<f64, 6>;
/// A 6×6 matrix (covariance, Jacobian F, transition matrix).
pub type Mat6 = SMatrix<f64, 6, 6>;

/// Skew matrix `[a]×` with `[a]× b = a × b`.
pub fn skew(a: &Vec3) -> Mat3 {
    Mat3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// The body rates of a state.
pub fn rates(x: &State) -> Vec3 {
    x.fixed_rows::<3>(0).into_owned()
}

/// The sun vector of a state.
pub fn sun(x: &State) -> Vec3 {
    x.fixed_rows::<3>(3).into_owned()
}

/// Assemble a state from rates and sun vector.
pub fn state(w: &Vec3, s: &Vec3) -> State {
    State::new(w.x, w.y, w.z, s.x, s.y, s.z)
}

/// A rigid body with principal moments of inertia along the body axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidBody {
    /// Principal moments `[I_xx, I_yy, I_zz]` [kg m²].
    pub inertia: Vec3,
}

impl RigidBody {
    /// The axisymmetric body of §5.2.5: I = [10.1, 10.1, 19.8] kg m².
    pub fn thesis() -> RigidBody {
        RigidBody { inertia: Vec3::new(10.1, 10.1, 19.8) }
    }

    /// Euler's equations, eq 5.12–5.14: `ẇ` for rates `w` and body torque `n` [N m].
    pub fn euler(&self, w: &Vec3, n: &Vec3) -> Vec3 {
        let i = &self.inertia;
        Vec3::new(
            (i.y - i.z) / i.x * w.y * w.z + n.x / i.x,
            (i.z - i.x) / i.y * w.x * w.z + n.y / i.y,
            (i.x - i.y) / i.z * w.x * w.y + n.z / i.z,
        )
    }

    /// `∂ẇ/∂w` of eq 5.12–5.14 (the upper-left block of F, eq 5.28).
    pub fn euler_jacobian(&self, w: &Vec3) -> Mat3 {
        let i = &self.inertia;
        let (a, b, c) = ((i.y - i.z) / i.x, (i.z - i.x) / i.y, (i.x - i.y) / i.z);
        Mat3::new(0.0, a * w.z, a * w.y, b * w.z, 0.0, b * w.x, c * w.y, c * w.x, 0.0)
    }

    /// Angular momentum in the body frame, `I w`.
    pub fn momentum(&self, w: &Vec3) -> Vec3 {
        self.inertia.component_mul(w)
    }

    /// Rotational kinetic energy `wᵀ I w / 2`.
    pub fn energy(&self, w: &Vec3) -> f64 {
        0.5 * w.dot(&self.momentum(w))
    }
}

/// Body-frame kinematics of the inertially fixed sun vector: `ds/dt = -w × s`.
pub fn sun_rate(w: &Vec3, s: &Vec3) -> Vec3 {
    -w.cross(s)
}

/// The system function f of eq 5.26 (with the corrected sign of the s rows): `ẋ` for torque `n`.
pub fn derivative(body: &RigidBody, x: &State, n: &Vec3) -> State {
    let (w, s) = (rates(x), sun(x));
    state(&body.euler(&w, n), &sun_rate(&w, &s))
}

/// F = ∂f/∂x of eq 5.28: `[[∂ẇ/∂w, 0], [[s]×, -[w]×]]` (from `ṡ = s × w`).
pub fn jacobian(body: &RigidBody, x: &State) -> Mat6 {
    let (w, s) = (rates(x), sun(x));
    let mut f = Mat6::zeros();
    f.fixed_view_mut::<3, 3>(0, 0).copy_from(&body.euler_jacobian(&w));
    f.fixed_view_mut::<3, 3>(3, 0).copy_from(&skew(&s));
    f.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-skew(&w)));
    f
}

/// One classical fourth-order Runge–Kutta step of length `h` (negative runs backwards) under a
/// torque `n` held constant over the step.
pub fn rk4_step(body: &RigidBody, x: &State, n: &Vec3, h: f64) -> State {
    let k1 = derivative(body, x, n);
    let k2 = derivative(body, &(x + k1 * (0.5 * h)), n);
    let k3 = derivative(body, &(x + k2 * (0.5 * h)), n);
    let k4 = derivative(body, &(x + k3 * h), n);
    x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0)
}

/// Integrate over `t` seconds in `steps` equal RK4 steps (at least one).
pub fn propagate(body: &RigidBody, x: &State, n: &Vec3, t: f64, steps: usize) -> State {
    let steps = steps.max(1);
    let h = t / steps as f64;
    (0..steps).fold(*x, |x, _| rk4_step(body, &x, n, h))
}

/// RK4 steps needed so that each step turns the body by at most `max_turn` radians.
pub fn steps_for(w: &Vec3, t: f64, max_turn: f64) -> usize {
    ((w.norm() * t.abs()) / max_turn).ceil().max(1.0) as usize
}

/// One RK4 step of the state together with its covariance, eq 5.8 and 5.9:
/// `Ṗ = F P + P Fᵀ + L Q_C Lᵀ`, with `L Q_C Lᵀ = q` (6×6) constant over the step and F
/// evaluated on the state at each stage.
pub fn rk4_cov_step(body: &RigidBody, x: &State, p: &Mat6, q: &Mat6, h: f64) -> (State, Mat6) {
    let zero = Vec3::zeros();
    let dp = |x: &State, p: &Mat6| {
        let f = jacobian(body, x);
        f * p + p * f.transpose() + q
    };
    let (k1x, k1p) = (derivative(body, x, &zero), dp(x, p));
    let (x2, p2) = (x + k1x * (0.5 * h), p + k1p * (0.5 * h));
    let (k2x, k2p) = (derivative(body, &x2, &zero), dp(&x2, &p2));
    let (x3, p3) = (x + k2x * (0.5 * h), p + k2p * (0.5 * h));
    let (k3x, k3p) = (derivative(body, &x3, &zero), dp(&x3, &p3));
    let (x4, p4) = (x + k3x * h, p + k3p * h);
    let (k4x, k4p) = (derivative(body, &x4, &zero), dp(&x4, &p4));
    let x = x + (k1x + k2x * 2.0 + k3x * 2.0 + k4x) * (h / 6.0);
    let p = p + (k1p + k2p * 2.0 + k3p * 2.0 + k4p) * (h / 6.0);
    (x, 0.5 * (p + p.transpose()))
}

/// One RK4 step of the state together with its transition matrix `Φ̇ = F Φ` (the variational
/// equation), torque free. Used to differentiate a propagated state analytically.
pub fn rk4_stm_step(body: &RigidBody, x: &State, phi: &Mat6, h: f64) -> (State, Mat6) {
    let zero = Vec3::zeros();
    let k1x = derivative(body, x, &zero);
    let k1p = jacobian(body, x) * phi;
    let x2 = x + k1x * (0.5 * h);
    let (k2x, k2p) = (derivative(body, &x2, &zero), jacobian(body, &x2) * (phi + k1p * (0.5 * h)));
    let x3 = x + k2x * (0.5 * h);
    let (k3x, k3p) = (derivative(body, &x3, &zero), jacobian(body, &x3) * (phi + k2p * (0.5 * h)));
    let x4 = x + k3x * h;
    let (k4x, k4p) = (derivative(body, &x4, &zero), jacobian(body, &x4) * (phi + k3p * h));
    (x + (k1x + k2x * 2.0 + k3x * 2.0 + k4x) * (h / 6.0), phi + (k1p + k2p * 2.0 + k3p * 2.0 + k4p) * (h / 6.0))
}

/// The exact torque-free motion of an axisymmetric body (`I_xx = I_yy = I_t`, `I_zz = I_a`):
/// rates by eq 5.40–5.43, and the sun vector by the attitude's closed form.
///
/// With `Φ = (I_t - I_a) ν / I_t` (eq 5.41) the rates are `w = Ω ĥ + Φ ẑ`, `Ω = |h| / I_t`:
/// a rotation about the inertially fixed angular momentum at rate Ω composed with a rotation
/// about the body z axis at rate Φ. Taking body = inertial at t = 0, the body-frame sun vector
/// is `s(t) = R_z(-Φ t) R_ĥ0(-Ω t) s0`. Returns `(w(t), s(t))`; `None` if the body is not
/// axisymmetric about z.
pub fn exact_axisymmetric(body: &RigidBody, w0: &Vec3, s0: &Vec3, t: f64) -> Option<(Vec3, Vec3)> {
    let i = &body.inertia;
    if (i.x - i.y).abs() > 1e-12 * i.x.abs() {
        return None;
    }
    let (it, ia, nu) = (i.x, i.z, w0.z); // eq 5.39, 5.40
    let phi = (it - ia) / it * nu; // eq 5.41
    let (sp, cp) = (phi * t).sin_cos();
    let w = Vec3::new(w0.x * cp + w0.y * sp, w0.y * cp - w0.x * sp, nu); // eq 5.42, 5.43
    let h0 = body.momentum(w0);
    let omega = h0.norm() / it;
    let about_h = Rotation3::from_axis_angle(&Unit::new_normalize(h0), -omega * t);
    let about_z = Rotation3::from_axis_angle(&Vec3::z_axis(), -phi * t);
    Some((w, about_z * (about_h * s0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn w0() -> Vec3 {
        Vec3::new(0.0471, -0.0337, 0.7105)
    }

    #[test]
    fn skew_is_the_cross_product() {
        let (a, b) = (Vec3::new(0.3, -1.2, 2.0), Vec3::new(-0.7, 0.4, 0.9));
        assert!((skew(&a) * b - a.cross(&b)).norm() < 1e-15);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let body = RigidBody { inertia: Vec3::new(10.1, 12.3, 19.8) };
        let x = state(&Vec3::new(0.2, -0.3, 0.7), &Vec3::new(0.3, 0.4, 0.866).normalize());
        let f = jacobian(&body, &x);
        let eps = 1e-6;
        for j in 0..6 {
            let mut xp = x;
            let mut xm = x;
            xp[j] += eps;
            xm[j] -= eps;
            let col = (derivative(&body, &xp, &Vec3::zeros()) - derivative(&body, &xm, &Vec3::zeros())) / (2.0 * eps);
            assert!((col - f.column(j)).norm() < 1e-9, "column {j}");
        }
    }

    #[test]
    fn rk4_has_fourth_order_convergence() {
        let body = RigidBody::thesis();
        let s0 = Vec3::new(0.5, 0.0, 0.75f64.sqrt());
        let x0 = state(&w0(), &s0);
        let (we, se) = exact_axisymmetric(&body, &w0(), &s0, 20.0).unwrap();
        let exact = state(&we, &se);
        let err = |n| (propagate(&body, &x0, &Vec3::zeros(), 20.0, n) - exact).norm();
        let (e1, e2) = (err(200), err(400));
        let order = (e1 / e2).log2();
        assert!((order - 4.0).abs() < 0.15, "order {order}, errors {e1:e} {e2:e}");
    }
}
