//! Vector-domain calibration (thesis §2.4.4, §3.3, Table 3.2): the sensor's geometric parameters
//! and its mounting, fitted so that the inverse model maps measured peak positions onto the truth
//! directions. The outer optimisation runs on the CPU through argmin (Nelder–Mead, as the thesis'
//! fminsearch, or Gauss–Newton on the angular-error components); standard errors and correlations
//! come from the Jacobian at the optimum, and the residuals are compared with what the noise model
//! predicts (a misfit is a warning). [`pass`] is the whole pass over a dataset (and the Table 3.2
//! stages), [`report`] report.json's fit fields. See docs/calibrate.md.

pub mod bias;
pub mod image;
pub mod image_lm;
pub mod params;
pub mod pass;
pub mod report;
pub mod solve;

pub use params::{CalState, ParamSpec, PARAMS};
pub use pass::{calibration_pass, run_stages, PassOptions, StageResult};
pub use solve::{
    calibrate, calibrate_with, CalibrationResult, Cost, Domain, EvalCounts, PeakNoise, ResidualSummary, SolveOptions,
    SolverKind,
};

pub use crate::dataset::Truth;
use crate::engine::Engine;
use crate::sensor::geometry::{angle_between, tangent_basis};
use thiserror::Error;

/// Why a calibration could not be set up or run (shared by [`params`], [`solve`] and [`image`]).
#[derive(Debug, Error)]
pub enum CalibrateError {
    /// Bad input: an unknown or empty `--params` list, too few observations, no frames.
    #[error("{0}")]
    Invalid(String),
    /// The argmin solver failed (its error chain as text, with a hint where one helps).
    #[error("{0}")]
    Solver(String),
    /// Estimating the peaks (NLSQ on the GPU) failed.
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
}

/// One calibration observation: measured peak positions and the truth they belong to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub id: u64,
    /// `[m_x1, m_x2, m_y1, m_y2]` in pixels.
    pub m: [f64; 4],
    pub truth: Truth,
}

/// Residual used when the inverse model has no solution for a trial parameter set [rad per
/// component]: large against any real error, finite so every solver keeps going.
pub const NO_SOLUTION_PENALTY: f64 = 0.1;

impl CalState {
    /// The sun vector the sensor should see for `truth` under this state's mounting.
    pub fn true_sun(&self, truth: &Truth) -> [f64; 3] {
        truth.seen_through(&self.boresight, &self.sensor.mounting)
    }

    /// Angular error of one observation (eq 2.40 as `atan2(|a×b|, a·b)`), `None` without solution.
    pub fn angle_error(&self, o: &Observation) -> Option<f64> {
        self.model().angle_error(o)
    }

    /// The two components of the error rotation `s_true × s_est` (see [`StateModel::residual`]).
    pub fn residual(&self, o: &Observation) -> [f64; 2] {
        self.model().residual(o)
    }

    /// This state made ready for many observations (a cost evaluation over the whole set).
    pub fn model(&self) -> StateModel<'_> {
        StateModel { state: self, inverse: self.sensor.inverse_model(), boresight: self.boresight.rotation() }
    }
}

/// A [`CalState`] with what is the same for every observation evaluated once: the inverse
/// model's trigonometry and the boresight rotation. The same bits as the state's own methods.
pub struct StateModel<'a> {
    state: &'a CalState,
    inverse: crate::sensor::geometry::InverseModel<'a>,
    boresight: glam::DMat3,
}

impl<'a> StateModel<'a> {
    /// The state's inverse model.
    pub fn inverse(&self) -> &crate::sensor::geometry::InverseModel<'a> {
        &self.inverse
    }

    /// [`CalState::true_sun`].
    pub fn true_sun(&self, truth: &Truth) -> [f64; 3] {
        match truth {
            Truth::Sun(s) => (self.boresight * glam::DVec3::from_array(*s)).to_array(),
            Truth::Platform(_) => self.state.true_sun(truth),
        }
    }

    /// [`CalState::angle_error`].
    pub fn angle_error(&self, o: &Observation) -> Option<f64> {
        let est = self.inverse.apply(o.m).ok()?;
        Some(angle_between(self.true_sun(&o.truth), est))
    }

    /// [`StateModel::angle_error`] of every observation of `obs` into `out`, `miss` where there is
    /// no solution: the inverse model four observations at a time
    /// ([`crate::sensor::geometry::InverseModel::apply_lanes`], the same bits), the others and
    /// every uncommon case one at a time.
    pub fn angle_errors_into(&self, obs: &[Observation], miss: f64, out: &mut [f64]) {
        let quads = obs.chunks_exact(4);
        let rest = quads.remainder();
        let mut done = 0;
        for q in quads {
            let est = self.inverse.apply_lanes(&[q[0].m, q[1].m, q[2].m, q[3].m]);
            for (l, o) in q.iter().enumerate() {
                out[done + l] = match est[l] {
                    Some(e) => angle_between(self.true_sun(&o.truth), e),
                    None => self.angle_error(o).unwrap_or(miss),
                };
            }
            done += 4;
        }
        for (o, e) in rest.iter().zip(&mut out[done..]) {
            *e = self.angle_error(o).unwrap_or(miss);
        }
    }

    /// The two components of the error rotation `s_true × s_est`, scaled to radians: a smooth
    /// residual whose norm is the angular error (the least-squares form of eq 2.41).
    ///
    /// For sun-vector truth the error rotation is taken back into the truth frame and projected
    /// on a basis fixed to the truth vector, so that rotations of the sensor (phi, boresight)
    /// move the residual components the same way they move the angles.
    pub fn residual(&self, o: &Observation) -> [f64; 2] {
        let t = self.true_sun(&o.truth);
        let Ok(e) = self.inverse.apply(o.m) else { return [NO_SOLUTION_PENALTY; 2] };
        let c = cross(t, e);
        let s = norm(c);
        let theta = s.atan2(dot(t, e));
        let k = if s > 0.0 { theta / s } else { 1.0 };
        let (c, anchor) = match o.truth {
            Truth::Sun(st) => ((self.boresight.transpose() * glam::DVec3::from_array(c)).to_array(), st),
            Truth::Platform(_) => (c, t),
        };
        let (e1, e2) = tangent_basis(anchor);
        [k * dot(c, e1), k * dot(c, e2)]
    }
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// Error statistics of a set of angular errors [rad].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ErrorStats {
    pub count: usize,
    pub failed: usize,
    pub mean: f64,
    pub rms: f64,
    pub p95: f64,
    pub max: f64,
}

/// Mean, RMS, 95th percentile and max of the observations' errors under `state`.
pub fn error_stats(state: &CalState, obs: &[Observation]) -> ErrorStats {
    let model = state.model();
    let mut e: Vec<f64> = obs.iter().filter_map(|o| model.angle_error(o)).collect();
    let failed = obs.len() - e.len();
    e.sort_by(f64::total_cmp);
    let n = e.len().max(1) as f64;
    let mean = e.iter().sum::<f64>() / n;
    let rms = (e.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    let p95 = e.get(((e.len() as f64 * 0.95).ceil() as usize).saturating_sub(1)).copied().unwrap_or(0.0);
    ErrorStats { count: e.len(), failed, mean, rms, p95, max: e.last().copied().unwrap_or(0.0) }
}

/// Peak positions of every frame under `sensor` (frames whose estimate failed are left out).
pub fn observations(
    ds: &crate::dataset::Dataset,
    truths: &[Truth],
    sensor: &crate::sensor::Sensor,
    algorithm: crate::estimate::Algorithm,
    width: &crate::estimate::width_model::WidthModel,
    engine: &Engine,
) -> Result<(Vec<Observation>, Vec<crate::estimate::FrameEstimate>), crate::gpu::GpuError> {
    let mut opts = crate::estimate::EstimateOptions::new(sensor, algorithm);
    opts.width = *width;
    let est = crate::estimate::estimate_frames(sensor, &ds.frames, &opts, engine)?;
    let obs = est
        .iter()
        .zip(truths)
        .enumerate()
        .filter_map(|(i, (e, t))| match (e.status, e.m) {
            (crate::estimate::Status::Ok, Some(m)) => Some(Observation { id: i as u64, m, truth: *t }),
            _ => None,
        })
        .collect();
    Ok((obs, est))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::geometry::sun_from_angles;
    use crate::Sensor;

    #[test]
    fn residual_norm_is_the_angle() {
        let state = CalState::new(Sensor::ss411());
        let truth_sensor = {
            let mut s = Sensor::ss411();
            s.h = 4.05e-3;
            s
        };
        for i in 0..20 {
            let s0 = sun_from_angles(0.05 * i as f64, 0.4 * i as f64);
            let m = truth_sensor.forward(s0).unwrap().positions();
            let o = Observation { id: i, m, truth: Truth::Sun(s0) };
            let r = state.residual(&o);
            let a = state.angle_error(&o).unwrap();
            assert!((r[0].hypot(r[1]) - a).abs() < 1e-15 + 1e-12 * a, "{r:?} {a}");
        }
    }
}
