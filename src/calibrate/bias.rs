//! Physical parameters from the vector-domain fit: indirect inference removes the peak
//! estimator's bias from the fitted geometry.
//!
//! The fit θ̂ of the measured peaks absorbs the estimator's bias (a Gaussian model of flat-topped
//! peaks shifts every peak by a deterministic, position-dependent amount) into the parameters. The
//! same bias is reproduced by rendering the calibration directions noise-free at a trial θ,
//! estimating them with the same estimator and fitting them from θ: the fit lands at θ + b(θ). The
//! corrected parameters solve θ + b(θ) = θ̂, by the fixed-point iteration θ ← θ̂ − b(θ) (b changes
//! slowly with θ, so two or three rounds converge). The standard errors then come from the
//! residuals with the simulated (bias) residuals at θ* subtracted: what is left is the noise, so
//! `s² (JᵀJ)⁻¹` treats as white only what is white.

use super::params::{CalState, ParamSpec};
use super::solve::{minimise, statistics_from, Cost, SolveOptions, SolverKind};
use super::{CalibrateError, Observation, ObservationLanes, Truth};
use crate::engine::Engine;
use crate::estimate::width_model::WidthModel;
use crate::estimate::{estimate_frames_detected, Algorithm, Detections, EstimateOptions, Status};
use crate::render::run::Renderer;
use crate::render::RenderOptions;
use nalgebra::DVector;

/// How the correction runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BiasOptions {
    /// The estimator that made the measured peaks.
    pub algorithm: Algorithm,
    pub width: WidthModel,
    /// Most fixed-point rounds.
    pub rounds: usize,
    /// Stop when no parameter moves by more than this many standard errors in a round.
    pub tolerance_sigma: f64,
}

impl BiasOptions {
    /// Six rounds at most (each shrinks the remaining bias about tenfold), stop below 0.05 σ.
    pub fn new(algorithm: Algorithm) -> BiasOptions {
        BiasOptions { algorithm, width: WidthModel::default(), rounds: 6, tolerance_sigma: 0.05 }
    }
}

pub use super::solve::BiasCorrection;

/// The measured set: frames (row-major, the sensor's pixels a row), their truths, and whether
/// they are integer counts (the estimator's quantisation term).
#[derive(Debug, Clone, Copy)]
pub struct Measured<'a> {
    pub frames: &'a [f32],
    pub truths: &'a [Truth],
    pub quantised: bool,
    /// The frames' detections when they are made already (detection does not depend on the
    /// sensor, so every round matches the same physical peaks); `None`: detected each round.
    pub detections: Option<&'a Detections>,
}

/// Peaks of `frames` estimated with `state`'s sensor, as observations of `truths` (ids are
/// frame rows; frames without an answer are left out), matched from `detections` where given.
fn peaks(
    state: &CalState,
    frames: &[f32],
    truths: &[Truth],
    detections: Option<&Detections>,
    quantised: bool,
    opts: &BiasOptions,
    engine: &Engine,
) -> Result<Vec<Observation>, CalibrateError> {
    let sensor = state.to_sensor();
    let mut eo = EstimateOptions::new(&sensor, opts.algorithm);
    eo.width = opts.width;
    eo.noise.quantised = quantised;
    let est = estimate_frames_detected(&sensor, frames, detections, &eo, engine)?;
    Ok(est
        .iter()
        .zip(truths)
        .enumerate()
        .filter_map(|(i, (e, t))| match (e.status, e.m) {
            (Status::Ok, Some(m)) => Some(Observation { id: i as u64, m, truth: *t }),
            _ => None,
        })
        .collect())
}

/// The noise-free frames `state`'s sensor sees for `truths` (the renderer without noise).
fn simulated_frames(state: &CalState, truths: &[Truth], engine: &Engine) -> Result<Vec<f32>, CalibrateError> {
    let renderer =
        Renderer::new(&state.to_sensor(), RenderOptions { noise: false, optics_only: false, sample_scale: 1 }, 0);
    let suns: Vec<[f64; 3]> = truths.iter().map(|t| state.true_sun(t)).collect();
    renderer.render_ideal(engine, 0, &suns).map_err(|e| CalibrateError::Invalid(e.to_string()))
}

/// Correct a vector-domain fit for the estimator's bias (see the module). `fitted` is the
/// ordinary fit of `specs` to the measured set. Each round estimates the measured frames and the
/// noise-free frames rendered at the current θ with the same sensor (θ's), fits both from θ, and
/// moves θ by the difference of the two fits: the fixed point is where the measured peaks and
/// the peaks of θ's own frames give the same parameters.
pub fn indirect_inference(
    fitted: &CalState,
    specs: &[ParamSpec],
    measured: Measured<'_>,
    opts: &BiasOptions,
    engine: &Engine,
) -> Result<BiasCorrection, CalibrateError> {
    let theta_hat = DVector::from_vec(fitted.to_scaled(specs));
    let mut theta = theta_hat.clone();
    let (mut rounds, mut converged) = (0, false);
    // Only the minimum of each fit is used: no statistics at it (`solve::minimise`).
    let fit = |state: &CalState, obs: &[Observation]| -> Result<DVector<f64>, CalibrateError> {
        let seed = minimise(state, specs, obs, &SolveOptions::new(Cost::SumSq, SolverKind::GaussNewton))?;
        Ok(DVector::from_vec(seed.state.to_scaled(specs)))
    };
    let mut sigma = None;
    for _ in 0..opts.rounds.max(1) {
        rounds += 1;
        let state = fitted.with_scaled(specs, theta.as_slice());
        // The measured side (peaks, fit) beside the simulated one (render, peaks, fit): the two
        // share no data, and the fits' serial steps leave the render a core.
        let (measured_side, simulated_side) = rayon::join(
            || -> Result<_, CalibrateError> {
                let meas = peaks(
                    &state,
                    measured.frames,
                    measured.truths,
                    measured.detections,
                    measured.quantised,
                    opts,
                    engine,
                )?;
                let at = fit(&state, &meas)?;
                Ok((meas, at))
            },
            || -> Result<_, CalibrateError> {
                let sim_frames = simulated_frames(&state, measured.truths, engine)?;
                fit(&state, &peaks(&state, &sim_frames, measured.truths, None, false, opts, engine)?)
            },
        );
        let (meas, at_meas) = measured_side?;
        let sig: &Vec<f64> = sigma.get_or_insert_with(|| scaled_sigma(&state, specs, &meas));
        let step = at_meas - simulated_side?;
        let moved = (0..theta.len()).map(|k| step[k].abs() / sig[k].max(1e-300)).fold(0.0, f64::max);
        theta += step;
        if moved < opts.tolerance_sigma {
            converged = true;
            break;
        }
    }
    let state = fitted.with_scaled(specs, theta.as_slice());
    statistics_at(&state, specs, measured, opts, engine, (rounds, converged), &theta_hat)
}
/// White-noise standard errors of `state`'s fit, scaled units (the correction's yardstick).
fn scaled_sigma(state: &CalState, specs: &[ParamSpec], obs: &[Observation]) -> Vec<f64> {
    let lanes = ObservationLanes::new(obs);
    let f = |x: &DVector<f64>| residuals(&state.with_scaled(specs, x.as_slice()), &lanes);
    let x = DVector::from_vec(state.to_scaled(specs));
    let j = super::solve::fd_jacobian(&f, &x);
    let r = f(&x);
    let s2 = r.norm_squared() / (r.len() as f64 - x.len() as f64).max(1.0);
    statistics_from(specs, &j, s2).std_errors.iter().zip(specs).map(|(s, p)| s / p.scale).collect()
}

/// Every observation's residual under `state`, in lanes over the pool, two components each.
fn residuals(state: &CalState, lanes: &ObservationLanes) -> DVector<f64> {
    let mut r = vec![[0.0; 2]; lanes.len()];
    state.model().residuals_pooled(lanes, &mut r);
    DVector::from_iterator(r.len() * 2, r.into_iter().flatten())
}

fn rms2(r: &DVector<f64>) -> [f64; 2] {
    let n = (r.len() / 2).max(1) as f64;
    let mut s = [0.0; 2];
    for (i, v) in r.iter().enumerate() {
        s[i % 2] += v * v;
    }
    s.map(|x| (x / n).sqrt())
}

/// Standard errors at θ* from the measured residuals less the simulated ones (the bias field).
fn statistics_at(
    state: &CalState,
    specs: &[ParamSpec],
    measured: Measured<'_>,
    opts: &BiasOptions,
    engine: &Engine,
    (rounds, converged): (usize, bool),
    theta_hat: &DVector<f64>,
) -> Result<BiasCorrection, CalibrateError> {
    let meas = peaks(state, measured.frames, measured.truths, measured.detections, measured.quantised, opts, engine)?;
    let sim_frames = simulated_frames(state, measured.truths, engine)?;
    let sim = peaks(state, &sim_frames, measured.truths, None, false, opts, engine)?;
    // Pairs of the frames both sets answered, by frame row.
    let by_id: std::collections::HashMap<u64, Observation> = sim.iter().map(|o| (o.id, *o)).collect();
    let (meas, sim): (Vec<Observation>, Vec<Observation>) =
        meas.iter().filter_map(|o| by_id.get(&o.id).map(|s| (*o, *s))).unzip();
    let bias = residuals(state, &ObservationLanes::new(&sim));
    let lanes = ObservationLanes::new(&meas);
    let f = |x: &DVector<f64>| residuals(&state.with_scaled(specs, x.as_slice()), &lanes) - &bias;
    let x = DVector::from_vec(state.to_scaled(specs));
    let j = super::solve::fd_jacobian(&f, &x);
    let r = f(&x);
    let s2 = r.norm_squared() / (r.len() as f64 - x.len() as f64).max(1.0);
    let st = statistics_from(specs, &j, s2);
    let shift = specs.iter().enumerate().map(|(k, p)| (x[k] - theta_hat[k]) * p.scale).collect();
    Ok(BiasCorrection {
        state: state.clone(),
        shift,
        rounds,
        converged,
        std_errors: st.std_errors,
        covariance: st.covariance,
        correlations: st.correlations,
        noise_rms: rms2(&r),
        bias_rms: rms2(&bias),
        used: meas.len(),
    })
}
