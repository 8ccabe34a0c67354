//! The outer optimisation (argmin) and the statistics at the optimum.

use super::params::{CalState, ParamSpec};
use super::{error_stats, CalibrateError, ErrorStats, Observation, NO_SOLUTION_PENALTY};
use argmin::core::observers::{Observe, ObserverMode};
use argmin::core::{CostFunction, Error, Executor, Jacobian, Operator, State, KV};
use argmin::solver::gaussnewton::GaussNewton;
use argmin::solver::neldermead::NelderMead;
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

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

/// The outcome of one calibration.
#[derive(Debug, Clone)]
pub struct CalibrationResult {
    pub state: CalState,
    pub specs: Vec<ParamSpec>,
    pub before: ErrorStats,
    pub after: ErrorStats,
    pub iterations: u64,
    pub cost: f64,
    /// Standard error of each parameter, in its own units (NaN where not identifiable).
    pub std_errors: Vec<f64>,
    /// Correlation matrix of the parameters.
    pub correlations: Vec<Vec<f64>>,
    /// Parameters the set cannot identify, with the reason.
    pub warnings: Vec<String>,
}

#[derive(Clone, Copy)]
struct Problem<'a> {
    base: &'a CalState,
    specs: &'a [ParamSpec],
    obs: &'a [Observation],
    cost: Cost,
}

impl Problem<'_> {
    fn state(&self, x: &DVector<f64>) -> CalState {
        self.base.with_scaled(self.specs, x.as_slice())
    }

    fn residuals(&self, x: &DVector<f64>) -> DVector<f64> {
        let s = self.state(x);
        let r: Vec<[f64; 2]> = self.obs.par_iter().map(|o| s.residual(o)).collect();
        DVector::from_iterator(2 * r.len(), r.into_iter().flatten())
    }
}

impl CostFunction for Problem<'_> {
    type Param = DVector<f64>;
    type Output = f64;
    fn cost(&self, x: &Self::Param) -> Result<f64, Error> {
        let s = self.state(x);
        if !s.is_valid() {
            return Ok(1e3 * self.obs.len() as f64);
        }
        let miss = NO_SOLUTION_PENALTY * std::f64::consts::SQRT_2;
        let e: Vec<f64> = self.obs.par_iter().map(|o| s.angle_error(o).unwrap_or(miss)).collect();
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
        Ok(self.residuals(x))
    }
}

impl Jacobian for Problem<'_> {
    type Param = DVector<f64>;
    type Jacobian = DMatrix<f64>;
    fn jacobian(&self, x: &Self::Param) -> Result<Self::Jacobian, Error> {
        Ok(fd_jacobian(&|v| self.residuals(v), x))
    }
}

/// Residuals as a function of the scaled parameter vector.
pub type ResidualFn<'a> = dyn Fn(&DVector<f64>) -> DVector<f64> + 'a;

/// Central-difference Jacobian of the residuals in scaled units (step 1e-3 of each scale).
pub fn fd_jacobian(f: &ResidualFn, x: &DVector<f64>) -> DMatrix<f64> {
    let n = x.len();
    let cols: Vec<DVector<f64>> = (0..n)
        .map(|k| {
            let h = 1e-3;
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
pub fn calibrate(
    start: &CalState,
    specs: &[ParamSpec],
    obs: &[Observation],
    cost: Cost,
    solver: SolverKind,
    progress: bool,
) -> Result<CalibrationResult, CalibrateError> {
    if obs.len() * 2 <= specs.len() {
        return Err(CalibrateError::Invalid(format!(
            "{} observations cannot determine {} parameters",
            obs.len(),
            specs.len()
        )));
    }
    let problem = Problem { base: start, specs, obs, cost };
    let x0 = DVector::from_vec(start.to_scaled(specs));
    let (x, iterations, best) = match solver {
        SolverKind::NelderMead => nelder_mead(problem, x0, progress)?,
        SolverKind::GaussNewton => gauss_newton(problem, x0, progress)?,
    };
    let state = start.with_scaled(specs, x.as_slice());
    let problem = Problem { base: start, specs, obs, cost };
    let (std_errors, correlations, warnings) = statistics(specs, &|v| problem.residuals(v), &x);
    Ok(CalibrationResult {
        before: error_stats(start, obs),
        after: error_stats(&state, obs),
        state,
        specs: specs.to_vec(),
        iterations,
        cost: best,
        std_errors,
        correlations,
        warnings,
    })
}

fn nelder_mead(problem: Problem, x0: DVector<f64>, progress: bool) -> Result<(DVector<f64>, u64, f64), CalibrateError> {
    // Restart from the best vertex with a fresh simplex: the simplex collapses on long valleys.
    let mut x = x0;
    let mut total = 0;
    let mut best = f64::INFINITY;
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
    Ok((x, total, best))
}

fn gauss_newton(
    problem: Problem,
    x0: DVector<f64>,
    progress: bool,
) -> Result<(DVector<f64>, u64, f64), CalibrateError> {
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
    Ok((x, st.get_iter(), st.get_best_cost()))
}

/// Standard errors and correlations from the Jacobian (`cov = s² (JᵀJ)⁻¹`), and warnings for
/// parameters the set cannot identify (a near-null direction of the column-normalised J).
pub fn statistics(specs: &[ParamSpec], f: &ResidualFn, x: &DVector<f64>) -> (Vec<f64>, Vec<Vec<f64>>, Vec<String>) {
    let n = x.len();
    let j = fd_jacobian(f, x);
    let r = f(x);
    let dof = (r.len() as f64 - n as f64).max(1.0);
    let s2 = r.norm_squared() / dof;
    let mut warnings = Vec::new();
    let norms: Vec<f64> = (0..n).map(|k| j.column(k).norm()).collect();
    let scale = norms.iter().cloned().fold(0.0, f64::max).max(1e-300);
    for (k, &c) in norms.iter().enumerate() {
        if c <= 1e-9 * scale {
            warnings.push(format!("`{}` does not change the error at all: this set cannot identify it", specs[k].name));
        }
    }
    let mut jn = j.clone();
    for k in 0..n {
        if norms[k] > 0.0 {
            jn.column_mut(k).scale_mut(1.0 / norms[k]);
        }
    }
    let svd = jn.clone().svd(false, true);
    if let Some(vt) = &svd.v_t {
        let smax = svd.singular_values.max();
        for (i, &sv) in svd.singular_values.iter().enumerate() {
            if sv < 1e-4 * smax && norms.iter().all(|&c| c > 1e-9 * scale) {
                let row = vt.row(i);
                let mut parts: Vec<(usize, f64)> = row.iter().map(|v| v.abs()).enumerate().collect();
                parts.sort_by(|a, b| b.1.total_cmp(&a.1));
                let names: Vec<&str> =
                    parts.iter().take_while(|(_, w)| *w > 0.2).map(|(k, _)| specs[*k].name).collect();
                warnings.push(format!(
                    "{} are not separately identifiable by this set (condition {:.1e})",
                    names.join(" and "),
                    smax / sv.max(1e-300)
                ));
            }
        }
    }
    let jtj = j.transpose() * &j;
    let cov =
        jtj.clone().pseudo_inverse(1e-12 * jtj.norm()).unwrap_or_else(|_| DMatrix::from_element(n, n, f64::NAN)) * s2;
    let std_errors: Vec<f64> = (0..n).map(|k| cov[(k, k)].max(0.0).sqrt() * specs[k].scale).collect();
    let corr = (0..n)
        .map(|a| {
            (0..n)
                .map(|b| cov[(a, b)] / (cov[(a, a)] * cov[(b, b)]).sqrt())
                .map(|v| if v.is_finite() { v } else { 0.0 })
                .collect()
        })
        .collect();
    (std_errors, corr, warnings)
}
