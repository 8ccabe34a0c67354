//! Image-domain calibration (beyond the thesis): fit the sensor parameters directly to the raw
//! frames, comparing each frame with the frame the renderer predicts for its truth direction.
//!
//! The prediction is the renderer's ideal frame (every deterministic effect, no noise); each
//! frame's photometry (gain and offset) is fitted in closed form so the geometry alone is
//! calibrated; residuals are weighted by the detector's noise model (shot + read + quantisation),
//! so the least-squares fit is the maximum-likelihood one. Prediction runs on the chosen engine
//! (GPU batch or CPU twins); per-frame sums are accumulated in f64 on the host.

use super::params::{CalState, ParamSpec};
use super::solve::{
    misfit_warning, statistics_from, CalibrationResult, Counter, Domain, ResidualSummary, IMAGE_CHI2_DOF_RANGE,
    STATUS_OTHER,
};
use super::{error_stats, CalibrateError, Observation, Truth};
use crate::engine::Engine;
use crate::render::run::Renderer;
use crate::render::RenderOptions;
use argmin::core::{Error, Executor, Jacobian, Operator, State};
use argmin::solver::gaussnewton::GaussNewton;
use nalgebra::{DMatrix, DVector};

/// One raw frame [ADU] and its truth.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageObservation {
    pub id: u64,
    pub truth: Truth,
    pub frame: Vec<f32>,
}

#[derive(Clone, Copy)]
struct ImageProblem<'a> {
    base: &'a CalState,
    specs: &'a [ParamSpec],
    obs: &'a [ImageObservation],
    weights: &'a [f64],
    engine: &'a Engine,
    counter: &'a Counter,
}

/// Per-pixel weights `1/sigma` from the observed counts and the detector model.
pub fn noise_weights(state: &CalState, obs: &[ImageObservation]) -> Vec<f64> {
    let d = &state.sensor.detector;
    let g = d.e_per_adu;
    obs.iter()
        .flat_map(|o| {
            o.frame
                .iter()
                .map(move |&c| (c as f64 - d.bias_adu).max(0.0) / g + (d.read_noise_e / g).powi(2) + 1.0 / 12.0)
        })
        .map(|var| 1.0 / var.sqrt())
        .collect()
}

impl ImageProblem<'_> {
    fn residuals(&self, x: &DVector<f64>) -> DVector<f64> {
        let px = self.base.sensor.pixels as usize;
        let n = self.obs.len() * px;
        let state = self.base.with_scaled(self.specs, x.as_slice());
        if !state.is_valid() {
            return DVector::from_element(n, 1e3);
        }
        let suns: Vec<[f64; 3]> = self.obs.iter().map(|o| state.true_sun(&o.truth)).collect();
        let opts = RenderOptions { noise: false, optics_only: false, sample_scale: 1 };
        let renderer = Renderer::new(&state.sensor, opts, 0);
        let Ok(pred) = renderer.render(self.engine, 0, &suns) else { return DVector::from_element(n, 1e3) };
        let mut r = Vec::with_capacity(n);
        for (f, o) in self.obs.iter().enumerate() {
            let p = &pred.ideal[f * px..(f + 1) * px];
            let w = &self.weights[f * px..(f + 1) * px];
            let (a, b) = affine_fit(p, &o.frame, w);
            r.extend((0..px).map(|m| w[m] * (o.frame[m] as f64 - a * p[m] as f64 - b)));
        }
        DVector::from_vec(r)
    }
}

/// Weighted least-squares `obs ≈ a pred + b` for one frame (closed form, f64 sums).
pub fn affine_fit(pred: &[f32], obs: &[f32], w: &[f64]) -> (f64, f64) {
    let (mut sw, mut sp, mut so, mut spp, mut spo) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for ((&p, &o), &wi) in pred.iter().zip(obs).zip(w) {
        let (p, o, w2) = (p as f64, o as f64, wi * wi);
        sw += w2;
        sp += w2 * p;
        so += w2 * o;
        spp += w2 * p * p;
        spo += w2 * p * o;
    }
    let det = sw * spp - sp * sp;
    if det.abs() < 1e-12 * sw * spp.max(1e-300) {
        return (0.0, so / sw.max(1e-300));
    }
    ((sw * spo - sp * so) / det, (spp * so - sp * spo) / det)
}

impl Operator for ImageProblem<'_> {
    type Param = DVector<f64>;
    type Output = DVector<f64>;
    fn apply(&self, x: &Self::Param) -> Result<Self::Output, Error> {
        self.counter.fev();
        Ok(self.residuals(x))
    }
}

impl Jacobian for ImageProblem<'_> {
    type Param = DVector<f64>;
    type Jacobian = DMatrix<f64>;
    fn jacobian(&self, x: &Self::Param) -> Result<Self::Jacobian, Error> {
        self.counter.jev(x.len());
        Ok(super::solve::fd_jacobian(&|v| self.residuals(v), x))
    }
}

/// Gauss–Newton's iteration cap in the image domain.
pub const IMAGE_MAX_ITERS: u64 = 25;

/// Fit `specs` to raw frames by Gauss–Newton on the noise-weighted pixel residuals.
/// `vector_check` (peak positions with the same truths) reports the angular errors before/after
/// (the calibration pass re-estimates the peaks with the fitted sensor for `after`).
///
/// `chi2 = |r|^2` of the weighted residuals, `dof = pixels - p - 2 frames` (each frame's gain and
/// offset are fitted in closed form); `chi2_dof` outside [`IMAGE_CHI2_DOF_RANGE`] is a misfit
/// warning. `std_errors` are `chi2_dof (J^T J)^+` (scaled by the residuals), `std_errors_noise`
/// `(J^T J)^+` (the noise model alone).
pub fn calibrate_image(
    start: &CalState,
    specs: &[ParamSpec],
    obs: &[ImageObservation],
    vector_check: &[Observation],
    engine: &Engine,
    progress: bool,
) -> Result<CalibrationResult, CalibrateError> {
    if obs.is_empty() {
        return Err(CalibrateError::Invalid("no frames to calibrate against".into()));
    }
    let weights = noise_weights(start, obs);
    let counter = Counter::default();
    let problem = ImageProblem { base: start, specs, obs, weights: &weights, engine, counter: &counter };
    let x0 = DVector::from_vec(start.to_scaled(specs));
    let solver: GaussNewton<f64> = GaussNewton::new().with_tolerance(1e-10).map_err(super::solve::solver_err)?;
    let mut exec = Executor::new(problem, solver).configure(|s| s.param(x0).max_iters(IMAGE_MAX_ITERS));
    if progress {
        exec = exec.add_observer(super::solve::Progress, argmin::core::observers::ObserverMode::Always);
    }
    let res = exec.run().map_err(|e| CalibrateError::Solver(format!("image-domain Gauss–Newton failed: {e}")))?;
    let st = res.state();
    let x = st.get_best_param().cloned().unwrap_or_default();
    let (status, stop_reason) = super::solve::status_of(st.get_termination_status());
    let state = start.with_scaled(specs, x.as_slice());
    let r = problem.residuals(&x);
    let j = super::solve::fd_jacobian(&|v| problem.residuals(v), &x);
    counter.extra(1 + 2 * x.len() as u64);
    let n = specs.len();
    let dof = (r.len() as f64 - n as f64 - 2.0 * obs.len() as f64).max(1.0);
    let chi2 = r.norm_squared();
    let chi2_dof = chi2 / dof;
    let stats = statistics_from(specs, &j, chi2_dof);
    let noise_only = statistics_from(specs, &j, 1.0);
    let mut warnings = stats.warnings;
    let mut residuals = ResidualSummary::unassessed(vec!["pixel"], "sigma", &r, dof);
    residuals.predicted_rms = Some(vec![(dof / r.len() as f64).sqrt()]);
    residuals.noise_model = Some(
        "the detector noise model (shot + read + quantisation) at each pixel's observed count: weighted residuals \
         are N(0, 1) when the model fits"
            .into(),
    );
    residuals.chi2 = Some(chi2);
    residuals.chi2_dof = Some(chi2_dof);
    residuals.chi2_dof_ok = Some(IMAGE_CHI2_DOF_RANGE);
    residuals.misfit = !(IMAGE_CHI2_DOF_RANGE[0]..=IMAGE_CHI2_DOF_RANGE[1]).contains(&chi2_dof);
    if residuals.misfit {
        let seen = format!(
            "chi2/dof of the noise-weighted pixel residuals is {chi2_dof:.3}, outside [{:.2}, {:.2}]",
            IMAGE_CHI2_DOF_RANGE[0], IMAGE_CHI2_DOF_RANGE[1]
        );
        let causes = if chi2_dof > 1.0 {
            "the renderer is not the instrument (peak shape, stray light, a parameter that is not fitted)"
        } else {
            "the noise model overstates the frames' noise (gain, read noise)"
        };
        warnings.push(misfit_warning(&seen, causes));
    }
    let mut result = CalibrationResult {
        bias: None,
        before: error_stats(start, vector_check),
        after: error_stats(&state, vector_check),
        state,
        specs: specs.to_vec(),
        iterations: st.get_iter(),
        cost: 0.5 * chi2,
        cost_definition: "0.5 * sum of squares of the noise-weighted pixel residuals (scipy least_squares' cost)",
        std_errors: stats.std_errors,
        std_errors_noise: Some(noise_only.std_errors),
        covariance: stats.covariance,
        correlations: stats.correlations,
        warnings,
        domain: Domain::Image,
        solver: format!(
            "argmin GaussNewton (image domain: renderer ideal frames, per-frame gain and offset in closed form, \
             central-difference Jacobian, at most {IMAGE_MAX_ITERS} iterations)"
        ),
        success: false,
        status: STATUS_OTHER,
        stop_reason: String::new(),
        message: String::new(),
        evaluations: counter.get(),
        passes: 1,
        residuals,
    };
    result.finish(status, stop_reason);
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn affine_fit_is_exact_on_an_affine_frame() {
        let pred: Vec<f32> = (0..50).map(|i| (i as f32 * 0.37).sin() * 100.0 + 120.0).collect();
        let obs: Vec<f32> = pred.iter().map(|p| 1.7 * p + 40.0).collect();
        let (a, b) = affine_fit(&pred, &obs, &vec![1.0; 50]);
        assert!((a - 1.7).abs() < 1e-5 && (b - 40.0).abs() < 1e-3, "{a} {b}");
    }
}
