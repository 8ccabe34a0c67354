//! Observations (thesis §5.2.1–5.2.2): the sun-vector observation (eq 5.44) and the relative
//! observation `Δs_n × Δs_{n-1}` (eq 5.18–5.25), their expected values h(x), analytic
//! Jacobians H (eq 5.29–5.33) and noise covariances.
//!
//! ## The relative observation, derived again under `ds/dt = -w × s`
//!
//! With `Δs_n = s_n - s_{n-1}` and `Δs_{n-1} = s_{n-1} - s_{n-2}` taken `dt` apart, a Taylor
//! expansion about `t_n` gives `Δs_n = dt ṡ - dt²/2 s̈ + …`, `Δs_{n-1} = dt ṡ - 3/2 dt² s̈ + …`,
//! so the first-order terms are parallel and
//!
//! ```text
//! Δs_n × Δs_{n-1} = -dt³ ṡ × s̈ + O(dt⁴),     ṡ = s × w,   s̈ = ṡ × w + s × ẇ
//!                 = dt³ |w × s|² w  -  dt³ s [s · (w × ẇ)]  + O(dt⁴).
//! ```
//!
//! The first term is eq 5.25 with the sign this convention gives (`+dt³`; the thesis' `-dt³`
//! belongs to its `+w × s` of eq 5.17). The second, dropped by eq 5.25, comes from the change
//! of `w` over a step (Euler's equations); for the §5.2.5 body and a sun 30° off the spin axis
//! it is about 10% of h. The O(dt⁴) remainder is of relative size `|w| dt`.
//!
//! [`RelModel`] offers all of these; the filter's default is [`RelModel::Exact`], which has no
//! truncation at all: it propagates the state back by `dt` and `2 dt` (RK4) and forms the
//! three-point difference itself, with H from the transition matrices.

use super::dynamics::{rates, rk4_stm_step, skew, steps_for, sun, Mat3, Mat6, RigidBody, State, Vec3};
use nalgebra::{SMatrix, SVector};

/// A 3×6 observation Jacobian.
pub type Jac3 = SMatrix<f64, 3, 6>;

/// One linearised observation of dimension M: innovation ν = z - h(x̂), Jacobian H, noise R.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obs<const M: usize> {
    /// Innovation `z - h(x̂⁻)`.
    pub nu: SVector<f64, M>,
    /// `∂h/∂x` at the prior state.
    pub h: SMatrix<f64, M, 6>,
    /// Measurement-noise covariance of `z`.
    pub r: SMatrix<f64, M, M>,
}

/// How the filter predicts the relative observation `Δs_n × Δs_{n-1}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RelModel {
    /// Back-propagate the state by dt and 2 dt and form the difference exactly (default).
    Exact,
    /// Eq 5.25 plus the change-of-w term: `dt³ (|w×s|² w - s [s·(w×ẇ)])`.
    Rate,
    /// Eq 5.25, re-derived under `ds/dt = -w × s`: `dt³ |w×s|² w`.
    Thesis,
    /// Eq 5.25 exactly as printed, `-dt³ |w×s|² w`: the wrong sign under this module's
    /// (physical) convention. A diagnostic of what mixing the two conventions does.
    ThesisPrinted,
}

impl RelModel {
    /// The name used on the command line and in outputs.
    pub fn name(self) -> &'static str {
        match self {
            RelModel::Exact => "exact",
            RelModel::Rate => "rate",
            RelModel::Thesis => "thesis",
            RelModel::ThesisPrinted => "thesis-printed",
        }
    }
}

/// An orthonormal basis `[e1 e2]` of the plane perpendicular to the unit vector `s`.
pub fn tangent_basis(s: &Vec3) -> SMatrix<f64, 3, 2> {
    let s = s.normalize();
    let pick = if s.x.abs() < 0.6 { Vec3::x() } else { Vec3::y() };
    let e1 = (pick - s * s.dot(&pick)).normalize();
    let e2 = s.cross(&e1);
    SMatrix::<f64, 3, 2>::from_columns(&[e1, e2])
}

/// Noise covariance of one unit sun-vector measurement `z` whose angular error has standard
/// deviation `sigma` \[rad\] in a random direction (eq 5.35): `sigma²/2 (I - z zᵀ)`, i.e.
/// `sigma²/2` on each tangent axis and nothing along `z` (to first order).
pub fn sun_noise_cov(z: &Vec3, sigma: f64) -> Mat3 {
    let z = z.normalize();
    (Mat3::identity() - z * z.transpose()) * (0.5 * sigma * sigma)
}

/// The sun-vector observation (eq 5.44) in the tangent plane of the predicted sun vector.
///
/// Both `z` and the state's `s` are unit vectors, so the residual along `ŝ` is second order
/// and carries no information; the observation is `Eᵀ z` with `E` = [`tangent_basis`]`(ŝ)`,
/// `h(x) = Eᵀ s`, `H = [0 Eᵀ]`, `R = Eᵀ R_z E`. NIS therefore has 2 degrees of freedom.
pub fn sun_observation(x: &State, z: &Vec3, sigma: f64) -> Obs<2> {
    let s = sun(x);
    let e = tangent_basis(&s);
    let mut h = SMatrix::<f64, 2, 6>::zeros();
    h.fixed_view_mut::<2, 3>(0, 3).copy_from(&e.transpose());
    let r = e.transpose() * sun_noise_cov(z, sigma) * e;
    Obs { nu: e.transpose() * (z - s), h, r }
}

/// A predicted relative observation and its Jacobian.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelPrediction {
    /// Expected `Δs_n × Δs_{n-1}`.
    pub h: Vec3,
    /// `∂h/∂x` (eq 5.29).
    pub jac: Jac3,
}

/// Predict `Δs_n × Δs_{n-1}` from the state at `t_n` for samples `dt` apart.
pub fn predict_relative(model: RelModel, body: &RigidBody, x: &State, dt: f64, max_turn: f64) -> RelPrediction {
    match model {
        RelModel::Exact => exact_relative(body, x, dt, max_turn),
        RelModel::Rate => {
            let (a, b) = (leading_relative(x, dt), rate_term(body, x, dt));
            RelPrediction { h: a.h + b.h, jac: a.jac + b.jac }
        }
        RelModel::Thesis => leading_relative(x, dt),
        RelModel::ThesisPrinted => {
            let a = leading_relative(x, dt);
            RelPrediction { h: -a.h, jac: -a.jac }
        }
    }
}

/// Eq 5.25 under `ds/dt = -w × s`: `h = dt³ |C|² w` with `C = s × w` (eq 5.31 up to its sign),
/// and H by eq 5.30–5.33 with `|C|` corrected to `|C|²` in the second term:
/// `∂h/∂x_i = dt³ (∂|C|²/∂x_i w + |C|² ∂w/∂x_i)`, `∂|C|²/∂w = 2 Cᵀ[s]×`, `∂|C|²/∂s = -2 Cᵀ[w]×`.
pub fn leading_relative(x: &State, dt: f64) -> RelPrediction {
    let (w, s) = (rates(x), sun(x));
    let c = s.cross(&w);
    let c2 = c.norm_squared();
    let k = dt * dt * dt;
    let dc2_dw = (skew(&s).transpose() * c * 2.0).transpose(); // 1×3: 2 Cᵀ [s]×
    let dc2_ds = (skew(&w).transpose() * c * -2.0).transpose(); // 1×3: -2 Cᵀ [w]×
    let mut jac = Jac3::zeros();
    jac.fixed_view_mut::<3, 3>(0, 0).copy_from(&((w * dc2_dw + Mat3::identity() * c2) * k));
    jac.fixed_view_mut::<3, 3>(0, 3).copy_from(&(w * dc2_ds * k));
    RelPrediction { h: w * (c2 * k), jac }
}

/// The change-of-w term that eq 5.25 drops: `-dt³ s τ`, `τ = s · (w × ẇ)`, `ẇ` from Euler's
/// equations (torque free). `∂τ/∂w = (ẇ × s)ᵀ + (s × w)ᵀ ∂ẇ/∂w`, `∂τ/∂s = (w × ẇ)ᵀ`.
pub fn rate_term(body: &RigidBody, x: &State, dt: f64) -> RelPrediction {
    let (w, s) = (rates(x), sun(x));
    let g = body.euler(&w, &Vec3::zeros());
    let tau = s.dot(&w.cross(&g));
    let k = -dt * dt * dt;
    let dtau_dw = (g.cross(&s).transpose()) + s.cross(&w).transpose() * body.euler_jacobian(&w);
    let dtau_ds = w.cross(&g).transpose();
    let mut jac = Jac3::zeros();
    jac.fixed_view_mut::<3, 3>(0, 0).copy_from(&(s * dtau_dw * k));
    jac.fixed_view_mut::<3, 3>(0, 3).copy_from(&((Mat3::identity() * tau + s * dtau_ds) * k));
    RelPrediction { h: s * (tau * k), jac }
}

/// The exact three-point prediction: `x_{n-1} = φ(x, -dt)`, `x_{n-2} = φ(x, -2 dt)` by RK4 with
/// steps turning the body by at most `max_turn` rad, `h = (s_n - s_{n-1}) × (s_{n-1} - s_{n-2})`
/// and `∂h = -[B]× ∂A + [A]× ∂B` with `∂s_{n-k}/∂x` the sun rows of the transition matrices.
pub fn exact_relative(body: &RigidBody, x: &State, dt: f64, max_turn: f64) -> RelPrediction {
    let steps = steps_for(&rates(x), dt, max_turn);
    let hstep = -dt / steps as f64;
    let back = |x0: State, phi0: Mat6| (0..steps).fold((x0, phi0), |(x, p), _| rk4_stm_step(body, &x, &p, hstep));
    let (x1, phi1) = back(*x, Mat6::identity());
    let (x2, phi2) = back(x1, phi1);
    let (s0, s1, s2) = (sun(x), sun(&x1), sun(&x2));
    let (a, b) = (s0 - s1, s1 - s2);
    let d0 = Mat6::identity().fixed_rows::<3>(3).into_owned();
    let (d1, d2) = (phi1.fixed_rows::<3>(3).into_owned(), phi2.fixed_rows::<3>(3).into_owned());
    let jac = -skew(&b) * (d0 - d1) + skew(&a) * (d1 - d2);
    RelPrediction { h: a.cross(&b), jac }
}

/// The measured relative observation from three successive sun measurements
/// `z = [z_{n-2}, z_{n-1}, z_n]` (eq 5.18).
pub fn measured_relative(z: &[Vec3; 3]) -> Vec3 {
    (z[2] - z[1]).cross(&(z[1] - z[0]))
}

/// Linearised noise of the measured relative observation and its covariance with the current
/// measurement's noise. With `A = z_n - z_{n-1}`, `B = z_{n-1} - z_{n-2}` and independent
/// measurement noises `v_k` (covariance [`sun_noise_cov`]):
/// `δ(A×B) = -[B]× v_n + [A+B]× v_{n-1} - [A]× v_{n-2}`. Returns
/// `(Cov(δ(A×B)), Cov(δ(A×B), v_n))`.
pub fn relative_noise(z: &[Vec3; 3], sigma: f64) -> (Mat3, Mat3) {
    let (a, b) = (z[2] - z[1], z[1] - z[0]);
    let r: [Mat3; 3] = [0, 1, 2].map(|k| sun_noise_cov(&z[k], sigma));
    let (sa, sb, sab) = (skew(&a), skew(&b), skew(&(a + b)));
    let cov = sb * r[2] * sb.transpose() + sab * r[1] * sab.transpose() + sa * r[0] * sa.transpose();
    (0.5 * (cov + cov.transpose()), -sb * r[2])
}

/// How the relative observation is formed and predicted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelSetup {
    /// The prediction model.
    pub model: RelModel,
    /// The body model used by [`RelModel::Exact`] and [`RelModel::Rate`].
    pub body: RigidBody,
    /// Time between the three measurements \[s\].
    pub dt: f64,
    /// Largest rotation per RK4 step of the back-propagation \[rad\].
    pub max_turn: f64,
    /// Model the noise correlation between the relative and the sun-vector parts.
    pub cross_cov: bool,
}

/// The relative observation stacked on the sun-vector observation (eq 5.45):
/// `[Δs_n × Δs_{n-1}; Eᵀ z_n]`, 5 components. With `cross_cov` the noise covariance keeps the
/// correlation between the two parts (both use `z_n`); without it they are treated as
/// independent. The correlation with earlier updates (they used `z_{n-1}`, `z_{n-2}`) is
/// never modelled: the filter treats each step's noise as white.
pub fn stacked_observation(rs: &RelSetup, x: &State, z: &[Vec3; 3], sigma: f64) -> (Obs<5>, RelPrediction) {
    let sun_obs = sun_observation(x, &z[2], sigma);
    let pred = predict_relative(rs.model, &rs.body, x, rs.dt, rs.max_turn);
    let (r_rel, c) = relative_noise(z, sigma);
    let e = tangent_basis(&sun(x));
    let mut o =
        Obs { nu: SVector::<f64, 5>::zeros(), h: SMatrix::<f64, 5, 6>::zeros(), r: SMatrix::<f64, 5, 5>::zeros() };
    o.nu.fixed_rows_mut::<3>(0).copy_from(&(measured_relative(z) - pred.h));
    o.nu.fixed_rows_mut::<2>(3).copy_from(&sun_obs.nu);
    o.h.fixed_view_mut::<3, 6>(0, 0).copy_from(&pred.jac);
    o.h.fixed_view_mut::<2, 6>(3, 0).copy_from(&sun_obs.h);
    o.r.fixed_view_mut::<3, 3>(0, 0).copy_from(&r_rel);
    o.r.fixed_view_mut::<2, 2>(3, 3).copy_from(&sun_obs.r);
    if rs.cross_cov {
        let ce = c * e;
        o.r.fixed_view_mut::<3, 2>(0, 3).copy_from(&ce);
        o.r.fixed_view_mut::<2, 3>(3, 0).copy_from(&ce.transpose());
    }
    (o, pred)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ekf::dynamics::state;

    #[test]
    fn tangent_basis_is_orthonormal_and_right_handed() {
        for s in [Vec3::z(), Vec3::x(), Vec3::new(0.3, -0.5, 0.8).normalize(), -Vec3::y()] {
            let e = tangent_basis(&s);
            let (e1, e2) = (e.column(0).into_owned(), e.column(1).into_owned());
            assert!((e.transpose() * e - nalgebra::Matrix2::identity()).norm() < 1e-15);
            assert!(e1.dot(&s).abs() < 1e-15 && e2.dot(&s).abs() < 1e-15);
            assert!((e1.cross(&e2) - s).norm() < 1e-15);
        }
    }

    #[test]
    fn printed_sign_is_the_negation() {
        let body = RigidBody::thesis();
        let x = state(&Vec3::new(0.05, -0.03, 0.71), &Vec3::new(0.5, 0.0, 0.75f64.sqrt()));
        let a = predict_relative(RelModel::Thesis, &body, &x, 0.1, 0.01);
        let b = predict_relative(RelModel::ThesisPrinted, &body, &x, 0.1, 0.01);
        assert_eq!(a.h, -b.h);
        assert_eq!(a.jac, -b.jac);
    }
}
