//! The outer optimisation (argmin), what it did (evaluation counts, stop reason, status) and the
//! statistics at the optimum (standard errors, covariance, identifiability, model misfit).

use super::params::{CalState, ParamSpec};
use super::{error_stats, CalibrateError, ErrorStats, Observation, ObservationLanes, NO_SOLUTION_PENALTY};
use argmin::core::observers::{Observe, ObserverMode};
use argmin::core::{
    CostFunction, Error, Executor, Jacobian, Operator, State, TerminationReason, TerminationStatus, KV,
};
use argmin::solver::gaussnewton::GaussNewton;
use argmin::solver::neldermead::NelderMead;
use nalgebra::{DMatrix, DVector, Matrix2, Vector2};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// An argmin error as [`CalibrateError::Solver`], its whole chain on one line.
pub(crate) fn solver_err(e: Error) -> CalibrateError {
    CalibrateError::Solver(format!("{e:#}"))
}

/// What is minimised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
pub enum Cost {
    /// Sum of angular errors, eq 2.41 (the thesis' choice).
    Sum,
    /// Sum of squared angular errors (least squares; what Gauss–Newton always minimises).
    SumSq,
}

/// Which argmin solver runs the outer optimisation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
pub enum SolverKind {
    /// Nelder–Mead simplex (MATLAB's fminsearch, as in the thesis).
    NelderMead,
    /// Gauss–Newton on the angular-error components, finite-difference Jacobian.
    GaussNewton,
}

/// Where the calibration residuals live.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Domain {
    /// Peak positions through the inverse model against the truth directions (the thesis).
    Vector,
    /// Raw frames against the renderer's ideal frames (beyond the thesis).
    Image,
}

/// `status` when the solver stopped at its iteration cap (scipy's 0: the evaluation budget ran out).
pub const STATUS_MAX_ITERATIONS: i32 = 0;
/// `status` when the solver's own convergence test held (scipy's 2: the `ftol` test): Gauss–Newton's
/// change in cost, or the spread of the Nelder–Mead simplex's costs, fell below its tolerance.
pub const STATUS_CONVERGED: i32 = 2;
/// `status` when the step fell below its tolerance (scipy's 3: the `xtol` test); the image
/// domain's Levenberg–Marquardt measures the step in standard errors.
pub const STATUS_STEP: i32 = 3;
/// `status` for any other stop (interrupted, timed out, a solver exit), or a fit with no finite
/// cost or no frame left with a solution.
pub const STATUS_OTHER: i32 = -1;

/// The meaning of a `status` code (report.json's `status_meaning`).
pub fn status_meaning(status: i32) -> &'static str {
    match status {
        STATUS_MAX_ITERATIONS => "the solver stopped at its iteration cap before its convergence test held",
        STATUS_CONVERGED => {
            "converged: the change in cost (Gauss-Newton) or the spread of the simplex costs \
                             (Nelder-Mead) fell below the solver's tolerance"
        }
        STATUS_STEP => "converged: the step fell below the solver's tolerance (image domain: in standard errors)",
        _ => "stopped for another reason (see stop_reason), or no finite cost",
    }
}

pub(crate) fn status_of(t: &TerminationStatus) -> (i32, String) {
    match t {
        TerminationStatus::Terminated(TerminationReason::MaxItersReached) => {
            (STATUS_MAX_ITERATIONS, TerminationReason::MaxItersReached.text().to_string())
        }
        TerminationStatus::Terminated(TerminationReason::SolverConverged) => {
            (STATUS_CONVERGED, TerminationReason::SolverConverged.text().to_string())
        }
        other => (STATUS_OTHER, other.to_string()),
    }
}

/// Evaluations of the whole-set model, counted at the operators argmin calls (scipy's
/// convention: `nfev` leaves out the evaluations inside a finite-difference Jacobian).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct EvalCounts {
    /// Cost (Nelder–Mead) or residual-vector (Gauss–Newton) evaluations requested by the solver.
    pub nfev: u64,
    /// Jacobian evaluations requested by the solver (each `2 p` residual vectors, central differences).
    pub njev: u64,
    /// Every evaluation of the model over the whole set: `nfev`, the Jacobians' columns, and the
    /// Jacobian and residuals of the statistics at the optimum.
    pub model_evaluations: u64,
}

impl std::ops::AddAssign for EvalCounts {
    fn add_assign(&mut self, o: EvalCounts) {
        self.nfev += o.nfev;
        self.njev += o.njev;
        self.model_evaluations += o.model_evaluations;
    }
}

/// The counters the operators bump (shared by reference, so argmin's copies of a problem count
/// into one place).
#[derive(Debug, Default)]
pub(crate) struct Counter {
    nfev: AtomicU64,
    njev: AtomicU64,
    model: AtomicU64,
}

impl Counter {
    pub(crate) fn fev(&self) {
        self.nfev.fetch_add(1, Ordering::Relaxed);
        self.model.fetch_add(1, Ordering::Relaxed);
    }
    pub(crate) fn jev(&self, columns: usize) {
        self.njev.fetch_add(1, Ordering::Relaxed);
        self.model.fetch_add(2 * columns as u64, Ordering::Relaxed);
    }
    /// A forward-difference Jacobian of `columns` (one model evaluation each beyond its base).
    pub(crate) fn jev_forward(&self, columns: usize) {
        self.njev.fetch_add(1, Ordering::Relaxed);
        self.model.fetch_add(columns as u64, Ordering::Relaxed);
    }
    /// Evaluations outside the solver (the statistics at the optimum).
    pub(crate) fn extra(&self, n: u64) {
        self.model.fetch_add(n, Ordering::Relaxed);
    }
    pub(crate) fn get(&self) -> EvalCounts {
        EvalCounts {
            nfev: self.nfev.load(Ordering::Relaxed),
            njev: self.njev.load(Ordering::Relaxed),
            model_evaluations: self.model.load(Ordering::Relaxed),
        }
    }
}

/// How the residuals compare with what the noise model predicts for them.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ResidualSummary {
    /// Names of the residual components (`rms` and `predicted_rms` follow this order).
    pub components: Vec<&'static str>,
    /// Unit of the components: `rad` (vector domain) or `sigma` (image domain: each pixel's
    /// residual divided by its noise-model standard deviation).
    pub unit: &'static str,
    /// Number of residuals (2 per frame in the vector domain, one per pixel in the image domain).
    pub count: usize,
    /// RMS of each component at the optimum.
    pub rms: Vec<f64>,
    /// RMS of each component that the noise model predicts (None without a noise model).
    pub predicted_rms: Option<Vec<f64>>,
    /// Where the prediction comes from (None: no noise model was given, nothing was compared).
    pub noise_model: Option<String>,
    /// `sum r^T C^-1 r` over the residuals with a prediction (C: predicted covariance).
    pub chi2: Option<f64>,
    /// Degrees of freedom: residuals less fitted parameters (less 2 per frame for the image
    /// domain's closed-form gain and offset).
    pub dof: f64,
    /// `chi2 / dof`: about 1 when the model fits and the noise model is right.
    pub chi2_dof: Option<f64>,
    /// The `chi2_dof` range outside which the fit is flagged as a misfit.
    pub chi2_dof_ok: Option<[f64; 2]>,
    /// Whether `chi2_dof` lies outside `chi2_dof_ok` (the warning says so too).
    pub misfit: bool,
}

impl ResidualSummary {
    pub(crate) fn unassessed(components: Vec<&'static str>, unit: &'static str, r: &DVector<f64>, dof: f64) -> Self {
        let k = components.len();
        let rms = (0..k)
            .map(|c| {
                let v: Vec<f64> = r.iter().skip(c).step_by(k).copied().collect();
                (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
            })
            .collect();
        ResidualSummary {
            components,
            unit,
            count: r.len(),
            rms,
            predicted_rms: None,
            noise_model: None,
            chi2: None,
            dof,
            chi2_dof: None,
            chi2_dof_ok: None,
            misfit: false,
        }
    }
}

/// The vector domain flags a misfit above this `chi2_dof`: residuals twice the rms the noise model
/// predicts. The estimators' noise on rendered frames stays within 1.33x of the Cramér–Rao bound
/// (docs/estimate.md), so noise alone gives `chi2_dof` up to about 1.8 against that bound.
pub const VECTOR_CHI2_DOF_MAX: f64 = 4.0;
/// The image domain flags a misfit when `chi2_dof` leaves `[1/1.5, 1.5]`: its residuals are
/// weighted by the detector noise model itself, so a model that fits gives 1.
pub const IMAGE_CHI2_DOF_RANGE: [f64; 2] = [1.0 / 1.5, 1.5];

/// What the estimator-bias correction ([`super::bias`]) did; defined here, beside the result
/// that carries it, so that `bias` imports `solve` and not the other way round.
#[derive(Debug, Clone, PartialEq)]
pub struct BiasCorrection {
    /// The corrected state θ*.
    pub state: CalState,
    /// θ* − θ̂ of every parameter, in its own unit.
    pub shift: Vec<f64>,
    /// Rounds run, and whether the last moved less than the tolerance.
    pub rounds: usize,
    pub converged: bool,
    /// Standard errors at θ* from the bias-free residuals, in the parameters' units.
    pub std_errors: Vec<f64>,
    pub covariance: Vec<Vec<f64>>,
    pub correlations: Vec<Vec<f64>>,
    /// Rms of the bias-free residual components \[rad\], and of the bias (simulated) ones.
    pub noise_rms: [f64; 2],
    pub bias_rms: [f64; 2],
    /// Observations used (those whose simulated frame also gave peaks).
    pub used: usize,
}

/// The outcome of one calibration: the fitted state and everything scipy's `least_squares`
/// would say about the fit.
#[derive(Debug, Clone)]
pub struct CalibrationResult {
    pub state: CalState,
    pub specs: Vec<ParamSpec>,
    /// Angular error statistics of the start and of the fit \[rad\].
    pub before: ErrorStats,
    pub after: ErrorStats,
    /// Solver iterations, summed over restarts and passes.
    pub iterations: u64,
    /// The final value of the objective, defined by [`CalibrationResult::cost_definition`].
    pub cost: f64,
    /// What `cost` is.
    pub cost_definition: &'static str,
    /// Standard error of each parameter, in its own unit (NaN where not identifiable):
    /// `s^2 (J^T J)^+`, scaled by the residuals' own scatter `s^2 = |r|^2 / dof`.
    pub std_errors: Vec<f64>,
    /// Standard errors from the noise model alone (`(J^T C^-1 J)^+`, no scaling by the residuals),
    /// where a noise model was available.
    pub std_errors_noise: Option<Vec<f64>>,
    /// Covariance of the parameters [their units], the one `std_errors` come from.
    pub covariance: Vec<Vec<f64>>,
    /// Correlation matrix of the parameters.
    pub correlations: Vec<Vec<f64>>,
    /// Parameters the set cannot identify and model misfit, each with the reason.
    pub warnings: Vec<String>,
    pub domain: Domain,
    /// What ran, e.g. `argmin GaussNewton (image domain, central-difference Jacobian)`.
    pub solver: String,
    /// `status > 0` (a convergence test held), a finite cost and at least one frame with a solution.
    pub success: bool,
    /// [`STATUS_CONVERGED`], [`STATUS_MAX_ITERATIONS`] or [`STATUS_OTHER`] ([`status_meaning`]).
    pub status: i32,
    /// argmin's termination text of the last solver run, e.g. `Solver converged`.
    pub stop_reason: String,
    /// One line: how the solver stopped and the mean error before and after.
    pub message: String,
    /// Evaluation counts, summed over restarts and passes.
    pub evaluations: EvalCounts,
    /// Solver runs behind the result (2 when the peaks were re-fitted and the fit repeated).
    pub passes: u32,
    /// Residuals against the noise model's prediction.
    pub residuals: ResidualSummary,
    /// The estimator-bias correction applied to `state` and `std_errors` (vector domain), if any.
    pub bias: Option<BiasCorrection>,
}

impl CalibrationResult {
    /// Solver evaluations of the cost or residual vector (scipy's `nfev`).
    pub fn nfev(&self) -> u64 {
        self.evaluations.nfev
    }

    /// Solver evaluations of the Jacobian (scipy's `njev`).
    pub fn njev(&self) -> u64 {
        self.evaluations.njev
    }

    /// Measure `before` as `start`'s error on `obs` (the frames `after` was measured on), e.g. the
    /// first stage's start for the last of the Table 3.2 stages.
    pub fn set_before(&mut self, start: &CalState, obs: &[Observation]) {
        self.before = error_stats(start, obs);
        self.message = self.compose_message(None);
    }

    /// Fold the pass that seeded this one into it (its counts and iterations add; `before` stays
    /// this one's).
    pub fn absorb_seed(&mut self, seed: &Seed) {
        self.evaluations += seed.evaluations;
        self.iterations += seed.iterations;
        self.passes += 1;
        self.message = self.compose_message(None);
    }

    /// The one-line summary (`frames` overrides the count in `after`).
    pub(crate) fn compose_message(&self, frames: Option<usize>) -> String {
        let how = match self.status {
            STATUS_CONVERGED | STATUS_STEP => "converged",
            STATUS_MAX_ITERATIONS => "stopped at the iteration cap (not converged)",
            _ => "stopped",
        };
        format!(
            "{how} after {} iterations ({} pass{}, {}); mean error {:.4e} -> {:.4e} rad over {} frames",
            self.iterations,
            self.passes,
            if self.passes == 1 { "" } else { "es" },
            self.stop_reason,
            self.before.mean,
            self.after.mean,
            frames.unwrap_or(self.after.count)
        )
    }

    /// Set status, success and message from the last solver run.
    pub(crate) fn finish(&mut self, status: i32, stop_reason: String) {
        let finite = self.cost.is_finite() && self.after.count > 0;
        self.status = if finite { status } else { STATUS_OTHER };
        self.success = self.status > 0;
        self.stop_reason = stop_reason;
        self.message = self.compose_message(None);
    }
}

/// The noise of the measured peak positions, for the vector domain's misfit test.
#[derive(Debug, Clone, PartialEq)]
pub enum PeakNoise {
    /// No noise model: the residuals are summarised, not compared with a prediction.
    Unknown,
    /// Every one of the four peak positions of every frame has independent noise of this standard
    /// deviation \[px\] (a pair's mean position then `sigma / sqrt 2`).
    PerPeak(f64),
    /// The standard deviation of each frame's two pair-mean positions `[x, y]` \[px\], one entry
    /// per observation (None: no prediction for that frame), and where it comes from.
    PairMeans { sigma: Vec<Option<[f64; 2]>>, source: String },
}

/// Options of [`calibrate_with`].
#[derive(Debug, Clone, PartialEq)]
pub struct SolveOptions {
    pub cost: Cost,
    pub solver: SolverKind,
    /// Log iterations through the `log` facade.
    pub progress: bool,
    pub peak_noise: PeakNoise,
}

impl SolveOptions {
    pub fn new(cost: Cost, solver: SolverKind) -> SolveOptions {
        SolveOptions { cost, solver, progress: false, peak_noise: PeakNoise::Unknown }
    }
}

#[derive(Clone, Copy)]
struct Problem<'a> {
    base: &'a CalState,
    specs: &'a [ParamSpec],
    /// The observations, also stored by component for the cost's lanes.
    lanes: &'a ObservationLanes<'a>,
    cost: Cost,
    counter: &'a Counter,
}

impl Problem<'_> {
    fn state(&self, x: &DVector<f64>) -> CalState {
        self.base.with_scaled(self.specs, x.as_slice())
    }

    fn residuals(&self, x: &DVector<f64>) -> DVector<f64> {
        let s = self.state(x);
        let model = s.model();
        let mut r = vec![[0.0; 2]; self.lanes.obs.len()];
        model.residuals_pooled(self.lanes, &mut r);
        DVector::from_iterator(2 * r.len(), r.into_iter().flatten())
    }
}

impl CostFunction for Problem<'_> {
    type Param = DVector<f64>;
    type Output = f64;
    fn cost(&self, x: &Self::Param) -> Result<f64, Error> {
        self.counter.fev();
        let s = self.state(x);
        if !s.is_valid() {
            return Ok(1e3 * self.lanes.obs.len() as f64);
        }
        let miss = NO_SOLUTION_PENALTY * std::f64::consts::SQRT_2;
        let model = s.model();
        let lanes = &self.lanes;
        let mut e = lanes.errors();
        model.angle_errors_pooled(lanes, miss, &mut e);
        Ok(match self.cost {
            Cost::Sum => e.iter().sum(),
            Cost::SumSq => e.iter().map(|v| v * v).sum(),
        })
    }
}

impl Operator for Problem<'_> {
    type Param = DVector<f64>;
    type Output = DVector<f64>;
    fn apply(&self, x: &Self::Param) -> Result<Self::Output, Error> {
        self.counter.fev();
        Ok(self.residuals(x))
    }
}

impl Jacobian for Problem<'_> {
    type Param = DVector<f64>;
    type Jacobian = DMatrix<f64>;
    fn jacobian(&self, x: &Self::Param) -> Result<Self::Jacobian, Error> {
        self.counter.jev(x.len());
        Ok(fd_jacobian(&|v| self.residuals(v), x))
    }
}

/// Residuals as a function of the scaled parameter vector.
pub type ResidualFn<'a> = dyn Fn(&DVector<f64>) -> DVector<f64> + 'a;

/// Central-difference Jacobian of the residuals in scaled units (step 1e-3 of each scale).
pub fn fd_jacobian(f: &ResidualFn, x: &DVector<f64>) -> DMatrix<f64> {
    fd_jacobian_step(f, x, 1e-3)
}

/// [`fd_jacobian`] with step `h` in scaled units.
pub fn fd_jacobian_step(f: &ResidualFn, x: &DVector<f64>, h: f64) -> DMatrix<f64> {
    let n = x.len();
    let cols: Vec<DVector<f64>> = (0..n)
        .map(|k| {
            let (mut a, mut b) = (x.clone(), x.clone());
            a[k] += h;
            b[k] -= h;
            (f(&a) - f(&b)) / (2.0 * h)
        })
        .collect();
    DMatrix::from_columns(&cols)
}

/// Progress through the `log` facade (the command line shows it on stderr): iteration, cost,
/// best cost.
pub(crate) struct Progress;

impl<I: State> Observe<I> for Progress
where
    I::Float: std::fmt::LowerExp,
{
    fn observe_iter(&mut self, state: &I, _kv: &KV) -> Result<(), Error> {
        log::info!(
            "calibrate: iter {:>5}  cost {:.6e}  best {:.6e}",
            state.get_iter(),
            state.get_cost(),
            state.get_best_cost()
        );
        Ok(())
    }
}

/// Fit `specs` of `start` to the observations with `solver`, minimising `cost` (Nelder–Mead) or
/// the sum of squares (Gauss–Newton). `progress` logs every few iterations (`log::info!`).
/// No noise model: [`calibrate_with`] takes one.
pub fn calibrate(
    start: &CalState,
    specs: &[ParamSpec],
    obs: &[Observation],
    cost: Cost,
    solver: SolverKind,
    progress: bool,
) -> Result<CalibrationResult, CalibrateError> {
    let mut opts = SolveOptions::new(cost, solver);
    opts.progress = progress;
    calibrate_with(start, specs, obs, &opts)
}

/// What one argmin run left: the best point, iterations, the cost as argmin saw it, and how it stopped.
struct Run {
    x: DVector<f64>,
    iterations: u64,
    status: i32,
    stop_reason: String,
}

/// [`calibrate`] with options: the peak-position noise model the residuals are compared with.
pub fn calibrate_with(
    start: &CalState,
    specs: &[ParamSpec],
    obs: &[Observation],
    opts: &SolveOptions,
) -> Result<CalibrationResult, CalibrateError> {
    // A given model is checked before the fit, not after it.
    check_peak_noise(&opts.peak_noise, obs.len())?;
    calibrate_beside(start, specs, obs, opts, || opts.peak_noise.clone())
}

/// A pair-means noise model must hold one entry per observation.
fn check_peak_noise(noise: &PeakNoise, observations: usize) -> Result<(), CalibrateError> {
    match noise {
        PeakNoise::PairMeans { sigma, .. } if sigma.len() != observations => Err(CalibrateError::Invalid(format!(
            "peak noise for {} observations but there are {observations}",
            sigma.len()
        ))),
        _ => Ok(()),
    }
}

/// [`calibrate_with`] with the peak-noise model made by `peak_noise` (in place of
/// `opts.peak_noise`) while the solver runs: the model only judges the fit's residuals, and a
/// rendered bound ([`super::pass::peak_noise_bound`]) is several milliseconds of work that the
/// solver's serial steps leave a core for.
pub fn calibrate_beside(
    start: &CalState,
    specs: &[ParamSpec],
    obs: &[Observation],
    opts: &SolveOptions,
    peak_noise: impl FnOnce() -> PeakNoise + Send,
) -> Result<CalibrationResult, CalibrateError> {
    check_determined(obs, specs)?;
    let counter = Counter::default();
    let lanes = ObservationLanes::new(obs);
    let problem = Problem { base: start, specs, lanes: &lanes, cost: opts.cost, counter: &counter };
    let x0 = DVector::from_vec(start.to_scaled(specs));
    // The solver runs on a pool thread: each cost evaluation's parallel chunks are then a
    // work-stealing join, not a wake-up of the pool and a wait for it (~1300 evaluations).
    let (run, peak_noise) = rayon::scope(|_| rayon::join(|| run_solver(problem, x0, opts), peak_noise));
    check_peak_noise(&peak_noise, obs.len())?;
    let run = run?;
    let x = run.x.clone();
    let state = start.with_scaled(specs, x.as_slice());
    let r = problem.residuals(&x);
    let j = fd_jacobian(&|v| problem.residuals(v), &x);
    counter.extra(1 + 2 * x.len() as u64);
    let (cost, cost_definition) = match opts.solver {
        SolverKind::GaussNewton => (
            0.5 * r.norm_squared(),
            "0.5 * sum of squares of the 2N error-rotation components [rad^2] (scipy least_squares' cost)",
        ),
        SolverKind::NelderMead => {
            let miss = NO_SOLUTION_PENALTY * std::f64::consts::SQRT_2;
            let model = state.model();
            let e = obs.iter().map(|o| model.angle_error(o).unwrap_or(miss));
            match opts.cost {
                Cost::Sum => (e.sum(), "sum of angular errors [rad] (eq 2.41)"),
                Cost::SumSq => (e.map(|v| v * v).sum(), "sum of squared angular errors [rad^2]"),
            }
        }
    };
    let n = specs.len();
    let dof = (r.len() as f64 - n as f64).max(1.0);
    let st = statistics_from(specs, &j, r.norm_squared() / dof);
    let mut warnings = st.warnings;
    let mut residuals = ResidualSummary::unassessed(vec!["e1", "e2"], "rad", &r, dof);
    let mut std_errors_noise = None;
    if let Some(v) = vector_misfit(&state, obs, &r, &j, specs, dof, &peak_noise) {
        residuals.predicted_rms = Some(v.predicted_rms);
        residuals.noise_model = Some(v.source);
        residuals.chi2 = Some(v.chi2);
        residuals.chi2_dof = Some(v.chi2_dof);
        residuals.chi2_dof_ok = Some([0.0, VECTOR_CHI2_DOF_MAX]);
        residuals.misfit = v.chi2_dof > VECTOR_CHI2_DOF_MAX;
        std_errors_noise = Some(v.std_errors_noise);
        if residuals.misfit {
            warnings.push(misfit_warning(
                &format!(
                    "the angular residuals are {:.1}x the rms the peak-noise model predicts (chi2/dof {:.2} > {})",
                    v.chi2_dof.sqrt(),
                    v.chi2_dof,
                    VECTOR_CHI2_DOF_MAX
                ),
                "estimator bias against the true peak shape, or a parameter that is not fitted",
            ));
        }
    }
    let solver = match opts.solver {
        SolverKind::NelderMead => "argmin NelderMead (vector domain, restarted from the best vertex up to 3 times)",
        SolverKind::GaussNewton => "argmin GaussNewton (vector domain, central-difference Jacobian)",
    };
    let mut result = CalibrationResult {
        bias: None,
        before: error_stats(start, obs),
        after: error_stats(&state, obs),
        state,
        specs: specs.to_vec(),
        iterations: run.iterations,
        cost,
        cost_definition,
        std_errors: st.std_errors,
        std_errors_noise,
        covariance: st.covariance,
        correlations: st.correlations,
        warnings,
        domain: Domain::Vector,
        solver: solver.to_string(),
        success: false,
        status: STATUS_OTHER,
        stop_reason: String::new(),
        message: String::new(),
        evaluations: counter.get(),
        passes: 1,
        residuals,
    };
    result.finish(run.status, run.stop_reason);
    Ok(result)
}

/// The fit of a pass whose result only seeds the next (the first pass before a re-fit of the
/// peaks): its minimum and counts, without the statistics at it, which the next pass's replace.
#[derive(Debug, Clone)]
pub struct Seed {
    pub state: CalState,
    pub iterations: u64,
    pub evaluations: EvalCounts,
}

/// [`calibrate_with`]'s solver alone: the minimum of `opts.cost` from `start`, as a [`Seed`]
/// (no residuals, Jacobian, standard errors or misfit test).
pub fn minimise(
    start: &CalState,
    specs: &[ParamSpec],
    obs: &[Observation],
    opts: &SolveOptions,
) -> Result<Seed, CalibrateError> {
    check_determined(obs, specs)?;
    let counter = Counter::default();
    let lanes = ObservationLanes::new(obs);
    let problem = Problem { base: start, specs, lanes: &lanes, cost: opts.cost, counter: &counter };
    let x0 = DVector::from_vec(start.to_scaled(specs));
    // On a pool thread, as in [`calibrate_beside`].
    let run = rayon::scope(|_| run_solver(problem, x0, opts))?;
    Ok(Seed {
        state: start.with_scaled(specs, run.x.as_slice()),
        iterations: run.iterations,
        evaluations: counter.get(),
    })
}

/// More observations' residuals (two each) than parameters, or why not.
fn check_determined(obs: &[Observation], specs: &[ParamSpec]) -> Result<(), CalibrateError> {
    if obs.len() * 2 <= specs.len() {
        return Err(CalibrateError::Invalid(format!(
            "{} observations cannot determine {} parameters",
            obs.len(),
            specs.len()
        )));
    }
    Ok(())
}

/// The chosen argmin solver from `x0`.
fn run_solver(problem: Problem, x0: DVector<f64>, opts: &SolveOptions) -> Result<Run, CalibrateError> {
    match opts.solver {
        SolverKind::NelderMead => nelder_mead(problem, x0, opts.progress),
        SolverKind::GaussNewton => gauss_newton(problem, x0, opts.progress),
    }
}

/// The misfit warning: what was seen, the likely causes, and how to read the standard errors.
pub(crate) fn misfit_warning(seen: &str, causes: &str) -> String {
    format!(
        "model misfit: {seen}; something other than noise shapes them ({causes}); std_error is scaled by \
         the residuals' own scatter (= std_error_noise_model x sqrt(chi2/dof)) but still treats that misfit \
         as white noise, so the parameters can lie several std_error from the truth"
    )
}

struct VectorMisfit {
    chi2: f64,
    chi2_dof: f64,
    predicted_rms: Vec<f64>,
    std_errors_noise: Vec<f64>,
    source: String,
}

/// The predicted covariance of each observation's two residual components from the noise of its
/// pair means (the inverse model uses only each pair's mean), the `chi2` of the residuals against
/// it, and the noise-model standard errors from the whitened Jacobian.
fn vector_misfit(
    state: &CalState,
    obs: &[Observation],
    r: &DVector<f64>,
    j: &DMatrix<f64>,
    specs: &[ParamSpec],
    dof: f64,
    noise: &PeakNoise,
) -> Option<VectorMisfit> {
    let (sigma, source): (Vec<Option<[f64; 2]>>, String) = match noise {
        PeakNoise::Unknown => return None,
        PeakNoise::PerPeak(s) => (
            vec![Some([s / std::f64::consts::SQRT_2; 2]); obs.len()],
            format!("independent noise of {s:e} px on every peak position (given)"),
        ),
        PeakNoise::PairMeans { sigma, source } => (sigma.clone(), source.clone()),
    };
    let model = state.model();
    let per: Vec<Option<Matrix2<f64>>> = obs
        .par_iter()
        .zip(&sigma)
        .map(|(o, s)| {
            let s = (*s)?;
            let d = 1e-3;
            let mut jm = Matrix2::zeros();
            for f in 0..2 {
                let (mut a, mut b) = (*o, *o);
                for k in [2 * f, 2 * f + 1] {
                    a.m[k] += d;
                    b.m[k] -= d;
                }
                model.inverse().apply(a.m).ok()?;
                model.inverse().apply(b.m).ok()?;
                let (ra, rb) = (model.residual(&a), model.residual(&b));
                for c in 0..2 {
                    jm[(c, f)] = (ra[c] - rb[c]) / (2.0 * d);
                }
            }
            let cov = jm * Matrix2::from_diagonal(&Vector2::new(s[0] * s[0], s[1] * s[1])) * jm.transpose();
            (cov.determinant() > 0.0).then_some(cov)
        })
        .collect();
    let used: Vec<usize> = (0..obs.len()).filter(|&i| per[i].is_some()).collect();
    if used.is_empty() {
        return None;
    }
    let n = specs.len();
    let (mut chi2, mut var) = (0.0, [0.0; 2]);
    let mut fisher = DMatrix::<f64>::zeros(n, n);
    for &i in &used {
        let c = per[i].unwrap_or_else(Matrix2::identity);
        let inv = c.try_inverse().unwrap_or_else(Matrix2::zeros);
        let ri = Vector2::new(r[2 * i], r[2 * i + 1]);
        chi2 += (ri.transpose() * inv * ri)[(0, 0)];
        var[0] += c[(0, 0)];
        var[1] += c[(1, 1)];
        let ji = j.rows(2 * i, 2).into_owned();
        let inv = DMatrix::from_column_slice(2, 2, inv.as_slice());
        fisher += ji.transpose() * inv * ji;
    }
    let frac = used.len() as f64 / obs.len() as f64;
    // Residuals with a prediction stand for the whole set: dof in proportion.
    let chi2_dof = chi2 / (dof * frac);
    let fisher = fisher / frac;
    let cov = fisher.clone().pseudo_inverse(1e-12 * fisher.norm()).ok()?;
    Some(VectorMisfit {
        chi2,
        chi2_dof,
        predicted_rms: var.iter().map(|v| (v / used.len() as f64).sqrt()).collect(),
        std_errors_noise: (0..n).map(|k| cov[(k, k)].max(0.0).sqrt() * specs[k].scale).collect(),
        source: if used.len() == obs.len() {
            source
        } else {
            format!("{source}; {} of {} frames", used.len(), obs.len())
        },
    })
}

fn nelder_mead(problem: Problem, x0: DVector<f64>, progress: bool) -> Result<Run, CalibrateError> {
    // Restart from the best vertex with a fresh simplex: the simplex collapses on long valleys.
    let mut x = x0;
    let mut total = 0;
    let mut best = f64::INFINITY;
    let mut last = TerminationStatus::NotTerminated;
    for _ in 0..3 {
        let mut simplex = vec![x.clone()];
        for k in 0..x.len() {
            let mut v = x.clone();
            v[k] += 1.0;
            simplex.push(v);
        }
        let solver = NelderMead::new(simplex).with_sd_tolerance(1e-12).map_err(solver_err)?;
        let max = 500 * (x.len() as u64 + 1);
        let mut exec = Executor::new(problem, solver).configure(|s| s.max_iters(max));
        if progress {
            exec = exec.add_observer(Progress, ObserverMode::Every(200));
        }
        let res = exec.run().map_err(solver_err)?;
        let st = res.state();
        total += st.get_iter();
        last = st.get_termination_status().clone();
        let c = st.get_best_cost();
        let improved = c < best * (1.0 - 1e-9);
        if let Some(p) = st.get_best_param() {
            x = p.clone();
        }
        best = best.min(c);
        if !improved {
            break;
        }
    }
    let (status, stop_reason) = status_of(&last);
    Ok(Run { x, iterations: total, status, stop_reason })
}

fn gauss_newton(problem: Problem, x0: DVector<f64>, progress: bool) -> Result<Run, CalibrateError> {
    let solver: GaussNewton<f64> = GaussNewton::new().with_tolerance(1e-14).map_err(solver_err)?;
    let mut exec = Executor::new(problem, solver).configure(|s| s.param(x0).max_iters(60));
    if progress {
        exec = exec.add_observer(Progress, ObserverMode::Always);
    }
    let res = exec
        .run()
        .map_err(|e| CalibrateError::Solver(format!("Gauss–Newton failed ({e}); try --solver nelder-mead")))?;
    let st = res.state();
    let x = st.get_best_param().cloned().unwrap_or_else(|| st.get_param().cloned().unwrap_or_default());
    let (status, stop_reason) = status_of(st.get_termination_status());
    Ok(Run { x, iterations: st.get_iter(), status, stop_reason })
}

/// Standard errors, covariance, correlations and identifiability warnings at the optimum.
#[derive(Debug, Clone, PartialEq)]
pub struct Statistics {
    /// Standard errors in the parameters' units.
    pub std_errors: Vec<f64>,
    /// Covariance in the parameters' units.
    pub covariance: Vec<Vec<f64>>,
    pub correlations: Vec<Vec<f64>>,
    pub warnings: Vec<String>,
}

/// Standard errors and correlations from the Jacobian (`cov = s² (JᵀJ)⁻¹`), and warnings for
/// parameters the set cannot identify (a near-null direction of the column-normalised J).
pub fn statistics(specs: &[ParamSpec], f: &ResidualFn, x: &DVector<f64>) -> (Vec<f64>, Vec<Vec<f64>>, Vec<String>) {
    let j = fd_jacobian(f, x);
    let r = f(x);
    let dof = (r.len() as f64 - x.len() as f64).max(1.0);
    let st = statistics_from(specs, &j, r.norm_squared() / dof);
    (st.std_errors, st.correlations, st.warnings)
}

/// [`statistics`] from a Jacobian in scaled units and the residual variance `s2`.
///
/// Identifiability: a parameter whose column is zero is named on its own, and the degeneracy
/// search (SVD of the column-normalised Jacobian) runs on the other columns, so an unidentifiable
/// parameter never hides a degenerate group (e.g. `phi` with `boresight.rz`).
pub fn statistics_from(specs: &[ParamSpec], j: &DMatrix<f64>, s2: f64) -> Statistics {
    let n = j.ncols();
    let mut warnings = Vec::new();
    let norms: Vec<f64> = (0..n).map(|k| j.column(k).norm()).collect();
    let scale = norms.iter().cloned().fold(0.0, f64::max).max(1e-300);
    let live: Vec<usize> = (0..n).filter(|&k| norms[k] > 1e-9 * scale).collect();
    for k in (0..n).filter(|k| !live.contains(k)) {
        warnings.push(format!("`{}` does not change the error at all: this set cannot identify it", specs[k].name));
    }
    if live.len() > 1 {
        let cols: Vec<DVector<f64>> = live.iter().map(|&k| j.column(k) / norms[k]).collect();
        let jn = DMatrix::from_columns(&cols);
        let svd = jn.svd(false, true);
        if let Some(vt) = &svd.v_t {
            let smax = svd.singular_values.max();
            for (i, &sv) in svd.singular_values.iter().enumerate() {
                if sv < 1e-4 * smax {
                    let row = vt.row(i);
                    let mut parts: Vec<(usize, f64)> = row.iter().map(|v| v.abs()).enumerate().collect();
                    parts.sort_by(|a, b| b.1.total_cmp(&a.1));
                    let names: Vec<&str> =
                        parts.iter().take_while(|(_, w)| *w > 0.2).map(|(c, _)| specs[live[*c]].name).collect();
                    warnings.push(format!(
                        "{} are not separately identifiable by this set (condition {:.1e})",
                        names.join(" and "),
                        smax / sv.max(1e-300)
                    ));
                }
            }
        }
    }
    let jtj = j.transpose() * j;
    let cov =
        jtj.clone().pseudo_inverse(1e-12 * jtj.norm()).unwrap_or_else(|_| DMatrix::from_element(n, n, f64::NAN)) * s2;
    let std_errors: Vec<f64> = (0..n).map(|k| cov[(k, k)].max(0.0).sqrt() * specs[k].scale).collect();
    let covariance = (0..n).map(|a| (0..n).map(|b| cov[(a, b)] * specs[a].scale * specs[b].scale).collect()).collect();
    let correlations = (0..n)
        .map(|a| {
            (0..n)
                .map(|b| cov[(a, b)] / (cov[(a, a)] * cov[(b, b)]).sqrt())
                .map(|v| if v.is_finite() { v } else { 0.0 })
                .collect()
        })
        .collect();
    Statistics { std_errors, covariance, correlations, warnings }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::params::parse_params;
    use crate::calibrate::Truth;
    use crate::sensor::geometry::sun_from_angles;
    use crate::Sensor;

    fn obs_of(truth: &Sensor) -> Vec<Observation> {
        (0..60)
            .filter_map(|i| {
                let s0 = sun_from_angles(0.018 * i as f64, 0.9 * i as f64);
                let m = truth.forward(s0).ok()?.positions();
                Some(Observation { id: i, m, truth: Truth::Sun(s0) })
            })
            .collect()
    }

    #[test]
    fn counts_match_argmins_own_counters() {
        // The same problem through argmin with its counting on: every cost, operator and
        // Jacobian call argmin makes is one our counter saw.
        let mut truth = Sensor::ss411();
        truth.h = 4.03e-3;
        truth.rho_x += 3e-5;
        let obs = obs_of(&truth);
        let specs = parse_params("rho_x,h").unwrap();
        let start = CalState::new(Sensor::ss411());
        let x0 = DVector::from_vec(start.to_scaled(&specs));
        for kind in [SolverKind::GaussNewton, SolverKind::NelderMead] {
            let counter = Counter::default();
            let lanes = ObservationLanes::new(&obs);
            let p = Problem { base: &start, specs: &specs, lanes: &lanes, cost: Cost::SumSq, counter: &counter };
            let counts = match kind {
                SolverKind::GaussNewton => {
                    let solver: GaussNewton<f64> = GaussNewton::new().with_tolerance(1e-14).unwrap();
                    let res = Executor::new(p, solver)
                        .configure(|s| s.param(x0.clone()).max_iters(60).counting(true))
                        .run()
                        .unwrap();
                    res.state().get_func_counts().clone()
                }
                SolverKind::NelderMead => {
                    let mut simplex = vec![x0.clone()];
                    for k in 0..2 {
                        let mut v = x0.clone();
                        v[k] += 1.0;
                        simplex.push(v);
                    }
                    let res = Executor::new(p, NelderMead::new(simplex).with_sd_tolerance(1e-12).unwrap())
                        .configure(|s| s.max_iters(300).counting(true))
                        .run()
                        .unwrap();
                    res.state().get_func_counts().clone()
                }
            };
            let got = counter.get();
            let argmin_fev =
                counts.get("cost_count").copied().unwrap_or(0) + counts.get("operator_count").copied().unwrap_or(0);
            assert!(got.nfev > 0, "{kind:?}: nothing counted");
            assert_eq!(got.nfev, argmin_fev, "{kind:?}: {counts:?}");
            assert_eq!(got.njev, counts.get("jacobian_count").copied().unwrap_or(0), "{kind:?}: {counts:?}");
            assert_eq!(got.model_evaluations, got.nfev + 4 * got.njev, "{kind:?}");
        }
    }

    #[test]
    fn an_iteration_cap_is_status_zero_and_not_success() {
        let capped = TerminationStatus::Terminated(TerminationReason::MaxItersReached);
        assert_eq!(status_of(&capped), (STATUS_MAX_ITERATIONS, "Maximum number of iterations reached".into()));
        let done = TerminationStatus::Terminated(TerminationReason::SolverConverged);
        assert_eq!(status_of(&done).0, STATUS_CONVERGED);
        assert_eq!(status_of(&TerminationStatus::NotTerminated).0, STATUS_OTHER);
        let obs = obs_of(&Sensor::ss411());
        let specs = parse_params("h").unwrap();
        let mut r =
            calibrate(&CalState::new(Sensor::ss411()), &specs, &obs, Cost::SumSq, SolverKind::GaussNewton, false)
                .unwrap();
        let (s, why) = status_of(&capped);
        r.finish(s, why);
        assert!(!r.success && r.message.contains("iteration cap"), "{}", r.message);
        assert!(status_meaning(r.status).contains("cap"));
    }

    #[test]
    fn a_zero_column_does_not_hide_a_degenerate_pair() {
        // Columns: a, b = 2a (degenerate), c = 0 (unidentifiable), d independent.
        let specs = parse_params("rho_x,phi,d_x,h").unwrap();
        let a: Vec<f64> = (0..20).map(|i| (i as f64 * 0.7).sin()).collect();
        let d: Vec<f64> = (0..20).map(|i| (i as f64 * 1.3).cos()).collect();
        let j = DMatrix::from_fn(20, 4, |r, c| match c {
            0 => a[r],
            1 => 2.0 * a[r],
            2 => 0.0,
            _ => d[r],
        });
        let w = statistics_from(&specs, &j, 1.0).warnings;
        assert!(w.iter().any(|w| w.contains("`d_x`")), "{w:?}");
        assert!(w.iter().any(|w| w.contains("rho_x") && w.contains("phi") && !w.contains("h ")), "{w:?}");
    }
}
