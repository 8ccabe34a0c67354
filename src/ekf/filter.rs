//! The extended Kalman filter of §5.1: continuous propagation of the state and covariance
//! (eq 5.8, 5.9, RK4 on both), discrete Joseph-form updates, and the sun-vector state kept on
//! the unit sphere.
//!
//! The state `[w; s]` has six components but only five degrees of freedom (`|s| = 1`). After
//! every update `s` is renormalised and the covariance mapped through the normalisation's
//! Jacobian `J = blockdiag(I, (I - ŝŝᵀ)/|s|)`, so P never claims knowledge along `ŝ`; process
//! noise on `s` (if any) is tangent too, and the dynamics (`ṡ = -w × s`) keep it so. NEES is
//! therefore computed in the five-dimensional tangent space.

use super::dynamics::{rates, rk4_cov_step, steps_for, sun, Mat3, Mat6, RigidBody, State, Vec3};
use super::observe::{tangent_basis, Obs};
use super::EkfError;
use nalgebra::{SMatrix, SVector};

/// Filter settings (everything the thesis leaves open is here, with units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterConfig {
    /// The body model (the filter knows the true inertia).
    pub body: RigidBody,
    /// Time between measurements \[s\].
    pub dt: f64,
    /// Largest body rotation per RK4 step \[rad\]; sets the substeps of eq 5.8/5.9.
    pub max_turn: f64,
    /// Q_C of eq 5.10 on the rates: spectral density of a white angular acceleration,
    /// per axis [rad² s⁻³] (L maps it onto ẇ).
    pub q_w: f64,
    /// Spectral density of a white tangent disturbance on `s` [rad² s⁻¹]; 0 by default
    /// (the kinematics are exact).
    pub q_s: f64,
    /// The sun-sensor noise the filter assumes: angular standard deviation \[rad\] (eq 5.35).
    pub sigma: f64,
}

/// The filter: state, covariance and settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Ekf {
    /// State estimate `[w; s]`.
    pub x: State,
    /// Error covariance.
    pub p: Mat6,
    /// Settings.
    pub cfg: FilterConfig,
}

impl Ekf {
    /// Start from a rate estimate with per-axis standard deviation `sigma_w0` [rad/s] and a sun
    /// measurement `z0` (§5.2.5): `P0 = blockdiag(sigma_w0² I, sigma²/2 (I - z0 z0ᵀ))`.
    pub fn new(cfg: FilterConfig, w0: &Vec3, z0: &Vec3, sigma_w0: f64) -> Ekf {
        let s = z0.normalize();
        let mut p = Mat6::zeros();
        p.fixed_view_mut::<3, 3>(0, 0).copy_from(&(Mat3::identity() * sigma_w0 * sigma_w0));
        let ps = (Mat3::identity() - s * s.transpose()) * (0.5 * cfg.sigma * cfg.sigma);
        p.fixed_view_mut::<3, 3>(3, 3).copy_from(&ps);
        Ekf { x: super::dynamics::state(w0, &s), p, cfg }
    }

    /// `L Q_C Lᵀ` at the current state.
    pub fn process_noise(&self) -> Mat6 {
        let s = sun(&self.x).normalize();
        let mut q = Mat6::zeros();
        q.fixed_view_mut::<3, 3>(0, 0).copy_from(&(Mat3::identity() * self.cfg.q_w));
        q.fixed_view_mut::<3, 3>(3, 3).copy_from(&((Mat3::identity() - s * s.transpose()) * self.cfg.q_s));
        q
    }

    /// Propagate state and covariance over one measurement interval (eq 5.8, 5.9).
    pub fn predict(&mut self) {
        let steps = steps_for(&rates(&self.x), self.cfg.dt, self.cfg.max_turn);
        let h = self.cfg.dt / steps as f64;
        let q = self.process_noise();
        for _ in 0..steps {
            (self.x, self.p) = rk4_cov_step(&self.cfg.body, &self.x, &self.p, &q, h);
        }
    }

    /// Joseph-form update with one linearised observation; returns its NIS `νᵀ S⁻¹ ν`.
    /// The sun vector is renormalised afterwards ([`Ekf::normalise`]).
    pub fn update<const M: usize>(&mut self, obs: &Obs<M>) -> Result<f64, EkfError> {
        let (h, r) = (&obs.h, &obs.r);
        let s = h * self.p * h.transpose() + r;
        let chol = nalgebra::Cholesky::new(0.5 * (s + s.transpose()))
            .ok_or(EkfError::NotPositiveDefinite("innovation covariance S"))?;
        let k = chol.solve(&(h * self.p)).transpose(); // K = P Hᵀ S⁻¹ (S, P symmetric)
        let nis = obs.nu.dot(&chol.solve(&obs.nu));
        let ikh = Mat6::identity() - k * h;
        self.x += k * obs.nu;
        self.p = ikh * self.p * ikh.transpose() + k * r * k.transpose();
        self.normalise();
        if !self.x.iter().all(|v| v.is_finite()) || !nis.is_finite() {
            return Err(EkfError::Diverged);
        }
        Ok(nis)
    }

    /// Put `s` back on the unit sphere and map P through the normalisation's Jacobian.
    pub fn normalise(&mut self) {
        let s = sun(&self.x);
        let n = s.norm();
        let u = s / n;
        let mut j = Mat6::identity();
        j.fixed_view_mut::<3, 3>(3, 3).copy_from(&((Mat3::identity() - u * u.transpose()) / n));
        self.x.fixed_rows_mut::<3>(3).copy_from(&u);
        let p = j * self.p * j.transpose();
        self.p = 0.5 * (p + p.transpose());
    }

    /// NEES of the estimate against a true state, in the five tangent dimensions:
    /// `e = T (x - x̂)`, `T = blockdiag(I₃, Eᵀ)`, NEES = `eᵀ (T P Tᵀ)⁻¹ e` (5 degrees of freedom).
    pub fn nees(&self, truth: &State) -> Result<f64, EkfError> {
        let mut t = SMatrix::<f64, 5, 6>::zeros();
        t.fixed_view_mut::<3, 3>(0, 0).copy_from(&Mat3::identity());
        t.fixed_view_mut::<2, 3>(3, 3).copy_from(&tangent_basis(&sun(&self.x)).transpose());
        let e: SVector<f64, 5> = t * (truth - self.x);
        let p5 = t * self.p * t.transpose();
        let chol = nalgebra::Cholesky::new(0.5 * (p5 + p5.transpose()))
            .ok_or(EkfError::NotPositiveDefinite("tangent covariance"))?;
        Ok(e.dot(&chol.solve(&e)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ekf::observe::sun_observation;

    fn cfg() -> FilterConfig {
        FilterConfig { body: RigidBody::thesis(), dt: 0.1, max_turn: 0.01, q_w: 0.0, q_s: 0.0, sigma: 1e-3 }
    }

    #[test]
    fn covariance_stays_tangent_to_the_sphere() {
        let z0 = Vec3::new(0.4, 0.2, 0.8).normalize();
        let mut f = Ekf::new(cfg(), &Vec3::new(0.0471, -0.0337, 0.7105), &z0, 1e-5);
        for _ in 0..20 {
            f.predict();
            let s = sun(&f.x);
            let z = (s + Vec3::new(1e-4, -2e-4, 0.0)).normalize();
            f.update(&sun_observation(&f.x, &z, 1e-3)).unwrap();
        }
        let s = sun(&f.x);
        assert!((s.norm() - 1.0).abs() < 1e-15);
        let radial = f.p.fixed_view::<3, 3>(3, 3) * s;
        assert!(radial.norm() < 1e-12 * f.p.fixed_view::<3, 3>(3, 3).norm(), "{radial}");
    }

    #[test]
    fn joseph_update_equals_the_short_form() {
        // With the optimal gain, (I-KH)P(I-KH)ᵀ + KRKᵀ = (I-KH)P: a second algorithm.
        let z0 = Vec3::new(0.1, 0.2, 0.97).normalize();
        let mut f = Ekf::new(cfg(), &Vec3::new(0.05, -0.03, 0.7), &z0, 1e-3);
        f.predict();
        let z = (sun(&f.x) + Vec3::new(3e-4, 1e-4, -1e-4)).normalize();
        let obs = sun_observation(&f.x, &z, 1e-3);
        let p0 = f.p;
        let s = obs.h * p0 * obs.h.transpose() + obs.r;
        let k = p0 * obs.h.transpose() * s.try_inverse().unwrap();
        let short = (Mat6::identity() - k * obs.h) * p0;
        let x_short = f.x + k * obs.nu;
        let mut g = f.clone();
        g.update(&obs).unwrap();
        // Compare before renormalisation: undo by applying the same normalisation to `short`.
        let mut h = Ekf { x: x_short, p: 0.5 * (short + short.transpose()), cfg: cfg() };
        h.normalise();
        assert!((g.x - h.x).norm() < 1e-15);
        assert!((g.p - h.p).norm() < 1e-9 * h.p.norm(), "{}", (g.p - h.p).norm());
    }
}
