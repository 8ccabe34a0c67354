//! Image-domain calibration (beyond the thesis): fit the sensor parameters directly to the raw
//! frames, comparing each frame with the frame the renderer predicts for its truth direction.
//!
//! The prediction is the renderer's ideal frame (every deterministic effect, no noise); each
//! frame's photometry (gain and offset) is fitted in closed form so the geometry alone is
//! calibrated; residuals are weighted by the detector's noise model (shot + read + quantisation),
//! so the least-squares fit is the maximum-likelihood one. Prediction runs on the chosen engine
//! (GPU batch or CPU twins). By default ([`ImageMethod::Kernel`]) the per-frame normal
//! equations come from the batched stage `image_normal` and Levenberg–Marquardt stops at
//! convergence ([`super::image_lm`]); the dense path ([`ImageMethod::Dense`]) keeps the full
//! residual vector and argmin's Gauss–Newton, the reference the kernel path is tested against.

pub use super::image_lm::{affine_fit, ImageObservation};
use super::image_lm::{levenberg_marquardt, KernelProblem, COARSE_TOL_SIGMA, COST_TOL, STEP_TOL_SIGMA};
use super::params::{CalState, ParamSpec};
use super::solve::{
    misfit_warning, statistics_from, CalibrationResult, Counter, Domain, ResidualSummary, Statistics,
    IMAGE_CHI2_DOF_RANGE, STATUS_OTHER,
};
use super::{error_stats, CalibrateError, Observation};
use crate::engine::Engine;
use crate::render::run::Renderer;
use crate::render::RenderOptions;
use argmin::core::{Error, Executor, Jacobian, Operator, State};
use argmin::solver::gaussnewton::GaussNewton;
use nalgebra::{DMatrix, DVector};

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
        Ok(super::solve::fd_jacobian_step(&|v| self.residuals(v), x, super::image_lm::CENTRAL_FD_STEP))
    }
}

/// Gauss–Newton's iteration cap in the image domain's dense path.
pub const IMAGE_MAX_ITERS: u64 = 25;

/// How the image-domain fit evaluates its normal equations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageMethod {
    /// The batched stage `image_normal` (per-frame `J^T J` blocks), forward-difference derivative
    /// frames (coarse disc first), Levenberg–Marquardt with step and cost tolerances.
    #[default]
    Kernel,
    /// The full residual vector and a central-difference Jacobian through argmin's Gauss–Newton
    /// for [`IMAGE_MAX_ITERS`] iterations (the reference the kernel path is tested against).
    Dense,
}

/// What a fit leaves for the report: the point, how it stopped, chi2 and the statistics.
struct ImageFit {
    x: DVector<f64>,
    iterations: u64,
    status: i32,
    stop_reason: String,
    chi2: f64,
    stats: Statistics,
    noise_only: Statistics,
    solver: String,
}

/// Fit `specs` to raw frames on the noise-weighted pixel residuals (the kernel path,
/// [`ImageMethod::Kernel`]). `vector_check` (peak positions with the same truths) reports the
/// angular errors before/after (the calibration pass re-estimates the peaks with the fitted
/// sensor for `after`).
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
    calibrate_image_with(start, specs, obs, vector_check, engine, ImageMethod::Kernel, progress)
}

/// [`calibrate_image`] with the choice of [`ImageMethod`].
pub fn calibrate_image_with(
    start: &CalState,
    specs: &[ParamSpec],
    obs: &[ImageObservation],
    vector_check: &[Observation],
    engine: &Engine,
    method: ImageMethod,
    progress: bool,
) -> Result<CalibrationResult, CalibrateError> {
    if obs.is_empty() {
        return Err(CalibrateError::Invalid("no frames to calibrate against".into()));
    }
    let weights = noise_weights(start, obs);
    let counter = Counter::default();
    let pixels = obs.len() * start.sensor.pixels as usize;
    let dof = (pixels as f64 - specs.len() as f64 - 2.0 * obs.len() as f64).max(1.0);
    let fit = match method {
        ImageMethod::Dense => dense_fit(start, specs, obs, &weights, engine, &counter, dof, progress)?,
        ImageMethod::Kernel => kernel_fit(start, specs, obs, &weights, engine, &counter, dof)?,
    };
    Ok(image_result(start, specs, vector_check, fit, counter.get(), pixels, dof))
}

/// The dense path: argmin Gauss–Newton on the full residual vector.
#[allow(clippy::too_many_arguments)]
fn dense_fit(
    start: &CalState,
    specs: &[ParamSpec],
    obs: &[ImageObservation],
    weights: &[f64],
    engine: &Engine,
    counter: &Counter,
    dof: f64,
    progress: bool,
) -> Result<ImageFit, CalibrateError> {
    let problem = ImageProblem { base: start, specs, obs, weights, engine, counter };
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
    let r = problem.residuals(&x);
    let j = super::solve::fd_jacobian_step(&|v| problem.residuals(v), &x, super::image_lm::CENTRAL_FD_STEP);
    counter.extra(1 + 2 * x.len() as u64);
    let chi2 = r.norm_squared();
    Ok(ImageFit {
        iterations: st.get_iter(),
        status,
        stop_reason,
        chi2,
        stats: statistics_from(specs, &j, chi2 / dof),
        noise_only: statistics_from(specs, &j, 1.0),
        solver: format!(
            "argmin GaussNewton (image domain, dense: renderer ideal frames, per-frame gain and offset in closed \
             form, central-difference Jacobian, at most {IMAGE_MAX_ITERS} iterations)"
        ),
        x,
    })
}

/// The kernel path: [`super::image_lm`].
fn kernel_fit(
    start: &CalState,
    specs: &[ParamSpec],
    obs: &[ImageObservation],
    weights: &[f64],
    engine: &Engine,
    counter: &Counter,
    dof: f64,
) -> Result<ImageFit, CalibrateError> {
    let weights32 = weights.iter().map(|&w| w as f32).collect();
    let problem = KernelProblem { base: start, specs, obs, weights, weights32, engine, counter };
    let x0 = DVector::from_vec(start.to_scaled(specs));
    let run = levenberg_marquardt(&problem, x0, dof, true)?;
    let root = normal_root(&run.sys.jtj);
    let chi2 = run.sys.chi2;
    Ok(ImageFit {
        x: run.x,
        iterations: run.iterations,
        status: run.status,
        stop_reason: run.stop_reason,
        chi2,
        stats: statistics_from(specs, &root, chi2 / dof),
        noise_only: statistics_from(specs, &root, 1.0),
        solver: format!(
            "Levenberg-Marquardt on the host (image domain, kernel: stage image_normal for every frame's J^T J, J^T r, \
             r^T r with the gain and offset eliminated; forward-difference derivative frames on a {}-sample disc until \
             the step is below {COARSE_TOL_SIGMA} sigma, then full-quality predictions with them until it is again, \
             then the full renderer's Jacobian, reused by the last steps and the covariance; stops at a step below \
             {STEP_TOL_SIGMA} sigma or a cost change below {COST_TOL:e} of itself, at most {} iterations)",
            {
                let c = super::image_lm::coarse_sensor(&start.sensor).source;
                c.rings * c.sectors
            },
            super::image_lm::MAX_ITERS
        ),
    })
}

/// A square root `R` of the normal matrix (`R^T R = J^T J`, from its eigen-decomposition): it has
/// `J`'s column norms and right singular vectors, so [`statistics_from`] gives from it what it
/// gives from `J`.
pub fn normal_root(jtj: &DMatrix<f64>) -> DMatrix<f64> {
    let e = nalgebra::SymmetricEigen::new(jtj.clone());
    let s = DMatrix::from_diagonal(&e.eigenvalues.map(|v| v.max(0.0).sqrt()));
    s * e.eigenvectors.transpose()
}

/// The report of an image-domain fit.
fn image_result(
    start: &CalState,
    specs: &[ParamSpec],
    vector_check: &[Observation],
    fit: ImageFit,
    evaluations: super::solve::EvalCounts,
    count: usize,
    dof: f64,
) -> CalibrationResult {
    let state = start.with_scaled(specs, fit.x.as_slice());
    let chi2_dof = fit.chi2 / dof;
    let mut warnings = fit.stats.warnings;
    let misfit = !(IMAGE_CHI2_DOF_RANGE[0]..=IMAGE_CHI2_DOF_RANGE[1]).contains(&chi2_dof);
    let residuals = ResidualSummary {
        components: vec!["pixel"],
        unit: "sigma",
        count,
        rms: vec![(fit.chi2 / count.max(1) as f64).sqrt()],
        predicted_rms: Some(vec![(dof / count as f64).sqrt()]),
        noise_model: Some(
            "the detector noise model (shot + read + quantisation) at each pixel's observed count: weighted \
             residuals are N(0, 1) when the model fits"
                .into(),
        ),
        chi2: Some(fit.chi2),
        dof,
        chi2_dof: Some(chi2_dof),
        chi2_dof_ok: Some(IMAGE_CHI2_DOF_RANGE),
        misfit,
    };
    if misfit {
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
        iterations: fit.iterations,
        cost: 0.5 * fit.chi2,
        cost_definition: "0.5 * sum of squares of the noise-weighted pixel residuals (scipy least_squares' cost)",
        std_errors: fit.stats.std_errors,
        std_errors_noise: Some(fit.noise_only.std_errors),
        covariance: fit.stats.covariance,
        correlations: fit.stats.correlations,
        warnings,
        domain: Domain::Image,
        solver: fit.solver,
        success: false,
        status: STATUS_OTHER,
        stop_reason: String::new(),
        message: String::new(),
        evaluations,
        passes: 1,
        residuals,
    };
    result.finish(fit.status, fit.stop_reason);
    result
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

    #[test]
    fn the_normal_root_gives_the_jacobians_statistics() {
        // Columns: a, b = 2a + tiny (nearly degenerate), c independent.
        let specs = super::super::params::parse_params("rho_x,phi,h").unwrap();
        let j = DMatrix::from_fn(30, 3, |r, c| {
            let (a, d) = ((r as f64 * 0.7).sin(), (r as f64 * 1.3).cos());
            [a, 2.0 * a + 1e-5 * d, d + 0.3 * a][c]
        });
        let (direct, root) =
            (statistics_from(&specs, &j, 1.3), statistics_from(&specs, &normal_root(&(j.transpose() * &j)), 1.3));
        assert_eq!(direct.warnings.len(), 1, "{:?}", direct.warnings);
        assert_eq!(direct.warnings, root.warnings);
        for k in 0..3 {
            let (a, b) = (direct.std_errors[k], root.std_errors[k]);
            assert!((a - b).abs() < 1e-4 * a, "{k}: {a} vs {b}");
        }
    }
}
