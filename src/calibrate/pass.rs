//! One calibration pass over a dataset, shared by `suncal calibrate` and the Python bindings:
//! peak positions with the starting sensor, the fit, a second fit on peaks re-estimated with the
//! fitted geometry when a fitted parameter shapes the peak fit, and the peak-noise model the
//! residuals are compared with. And the Table 3.2 stages (`--stages`).

use super::params::{CalState, ParamSpec};
use super::solve::{calibrate_beside, minimise, CalibrationResult, Cost, Domain, PeakNoise, SolveOptions, SolverKind};
use super::{detections, error_stats, image, observations, CalibrateError, Observation, Truth};
use crate::dataset::Dataset;
use crate::engine::Engine;
use crate::estimate::width_model::WidthModel;
use crate::estimate::Detections;
use crate::estimate::{Algorithm, NoiseModel};
use crate::render::run::Renderer;
use crate::render::RenderOptions;

/// How a pass runs.
#[derive(Debug, Clone, PartialEq)]
pub struct PassOptions {
    /// Peak estimator that turns frames into peak positions.
    pub algorithm: Algorithm,
    pub cost: Cost,
    pub solver: SolverKind,
    pub domain: Domain,
    /// How the image domain evaluates its normal equations (the batched kernel by default).
    pub image_method: image::ImageMethod,
    /// NLSQ peak widths.
    pub width: WidthModel,
    /// Re-estimate the peaks with the fitted geometry and fit again when a fitted parameter
    /// shapes the peak fit (`psi, d_x, d_y, pixel_pitch`, gaps).
    pub refit: bool,
    /// Compare the vector-domain residuals with the Cramér–Rao bound of the peak positions
    /// ([`peak_noise_bound`]); off: no misfit test (the report says `noise_model: null`).
    pub noise_check: bool,
    /// Vector domain: remove the estimator's bias from the parameters by indirect inference
    /// ([`super::bias`]), rendering the set at the fit; off, the parameters are tuned to this
    /// estimator's peaks (a sensor file for one flight estimator).
    pub bias_correction: bool,
    /// Log solver iterations and steps (`log::info!`).
    pub progress: bool,
}

impl PassOptions {
    /// Nelder–Mead on the sum of angles (the thesis), vector domain, constant width, re-fit on,
    /// noise check on.
    pub fn new(algorithm: Algorithm) -> PassOptions {
        PassOptions {
            algorithm,
            cost: Cost::Sum,
            solver: SolverKind::NelderMead,
            domain: Domain::Vector,
            image_method: image::ImageMethod::Kernel,
            width: WidthModel::default(),
            refit: true,
            noise_check: true,
            bias_correction: true,
            progress: false,
        }
    }
}

/// Frames of the peak-noise model: the bound is computed on at most this many frames, spread
/// evenly over the set (5 renders each).
pub const NOISE_FRAMES: usize = 96;

/// The predicted noise of each observation's pair-mean positions: the Cramér–Rao bound for the
/// renderer's ideal frame of `state`'s sensor at the observation's truth direction and the
/// sensor's detector noise model ([`crate::estimate::crlb::rendered_bound`]), on every k-th
/// observation (at most [`NOISE_FRAMES`]). The estimators' noise on rendered frames is within
/// 1.33x of it (docs/estimate.md); it assumes the sensor file's source and detector describe the
/// frames.
pub fn peak_noise_bound(state: &CalState, obs: &[Observation]) -> PeakNoise {
    // The bound reads the ideal frames only: no noise is drawn for them (the same ideal frames).
    let renderer = Renderer::new(&state.sensor, RenderOptions { noise: false, ..RenderOptions::default() }, 0);
    let noise = NoiseModel::from_sensor(&state.sensor);
    let stride = obs.len().div_ceil(NOISE_FRAMES).max(1);
    let suns: Vec<[f64; 3]> = obs.iter().step_by(stride).map(|o| state.true_sun(&o.truth)).collect();
    let mut bounds = crate::estimate::crlb::rendered_bounds(&renderer, &noise, &suns).into_iter();
    let sigma: Vec<Option<[f64; 2]>> =
        (0..obs.len()).map(|i| if i % stride == 0 { bounds.next().flatten() } else { None }).collect();
    PeakNoise::PairMeans {
        sigma,
        source: "Cramer-Rao bound of the pair-mean positions for the renderer's ideal frame at each truth \
                 direction and the sensor's detector noise (estimate::crlb::rendered_bound)"
            .into(),
    }
}

/// One pass: peaks with `start`'s sensor, the fit, and (vector domain, `refit`, a parameter that
/// shapes the peak fit) a second fit on peaks re-estimated with the fitted sensor; `before` is
/// then the start's error on the final peaks. The image domain fits the frames and reports
/// `after` on peaks re-estimated with the fitted sensor (what `suncal estimate` with the
/// calibrated file gives). Returns the result and the observations `after` was measured on.
pub fn calibration_pass(
    ds: &Dataset,
    truths: &[Truth],
    start: &CalState,
    specs: &[ParamSpec],
    opts: &PassOptions,
    engine: &Engine,
) -> Result<(CalibrationResult, Vec<Observation>), CalibrateError> {
    calibration_pass_detected(ds, truths, start, specs, opts, &detections(ds, opts.algorithm), engine)
}

/// [`calibration_pass`] on the set's detections (made once; every estimate of the pass matches
/// them with its own sensor).
#[allow(clippy::too_many_arguments)]
fn calibration_pass_detected(
    ds: &Dataset,
    truths: &[Truth],
    start: &CalState,
    specs: &[ParamSpec],
    opts: &PassOptions,
    dets: &Detections,
    engine: &Engine,
) -> Result<(CalibrationResult, Vec<Observation>), CalibrateError> {
    let observe = |sensor: &crate::sensor::Sensor| -> Result<Vec<Observation>, CalibrateError> {
        Ok(observations(ds, truths, sensor, opts.algorithm, &opts.width, Some(dets), engine)?.0)
    };
    let obs = observe(&start.sensor)?;
    if opts.domain == Domain::Image {
        let px = ds.sensor.pixels as usize;
        let frames: Vec<image::ImageObservation> = truths
            .iter()
            .enumerate()
            .map(|(i, t)| image::ImageObservation {
                id: i as u64,
                truth: *t,
                frame: ds.frames[i * px..(i + 1) * px].to_vec(),
            })
            .collect();
        let mut r = image::calibrate_image_with(start, specs, &frames, &obs, engine, opts.image_method, opts.progress)?;
        let after = observe(&r.state.sensor)?;
        r.after = error_stats(&r.state, &after);
        r.finish(r.status, r.stop_reason.clone());
        return Ok((r, after));
    }
    if obs.len() < 10 {
        return Err(CalibrateError::Invalid(format!(
            "only {} frames gave peak positions: cannot calibrate",
            obs.len()
        )));
    }
    let refits = opts.refit && specs.iter().any(|p| p.refits_peaks);
    let mut so = SolveOptions::new(opts.cost, opts.solver);
    so.progress = opts.progress;
    // The noise model judges the reported fit, its bound rendered beside the solver.
    let judged = |state: &CalState, obs: &[Observation]| {
        let noise = || if opts.noise_check { peak_noise_bound(state, obs) } else { PeakNoise::Unknown };
        calibrate_beside(state, specs, obs, &so, noise)
    };
    if !refits {
        let r = judged(start, &obs)?;
        return correct_bias(ds, truths, dets, start, specs, opts, &observe, engine, r, obs);
    }
    // A first pass that the re-fit replaces seeds it and passes on its counts: no statistics.
    let seed = minimise(start, specs, &obs, &so)?;
    log::info!("calibrate: re-fitting peaks with the updated geometry");
    let again = observe(&seed.state.sensor)?;
    let mut r2 = judged(&seed.state, &again)?;
    // Before/after on the same frames: the start's errors on the final set.
    r2.set_before(start, &again);
    r2.absorb_seed(&seed);
    correct_bias(ds, truths, dets, start, specs, opts, &observe, engine, r2, again)
}

/// Apply the estimator-bias correction to a vector-domain fit (when asked): the corrected state,
/// its bias-free standard errors, and `after` on peaks re-estimated with the corrected sensor.
#[allow(clippy::too_many_arguments)]
fn correct_bias(
    ds: &Dataset,
    truths: &[Truth],
    dets: &Detections,
    start: &CalState,
    specs: &[ParamSpec],
    opts: &PassOptions,
    observe: &dyn Fn(&crate::sensor::Sensor) -> Result<Vec<Observation>, CalibrateError>,
    engine: &Engine,
    mut r: CalibrationResult,
    obs: Vec<Observation>,
) -> Result<(CalibrationResult, Vec<Observation>), CalibrateError> {
    if !opts.bias_correction {
        return Ok((r, obs));
    }
    log::info!("calibrate: removing the estimator's bias (indirect inference: the set rendered at the fit)");
    let measured = super::bias::Measured {
        frames: &ds.frames,
        truths,
        quantised: ds.dtype == crate::dataset::npy::Dtype::U16,
        detections: Some(dets),
    };
    let mut bo = super::bias::BiasOptions::new(opts.algorithm);
    bo.width = opts.width;
    let c = super::bias::indirect_inference(&r.state, specs, measured, &bo, engine)?;
    if !c.converged {
        r.warnings.push(format!(
            "bias correction: not converged in {} rounds (the last round still moved a parameter by more than {} sigma)",
            c.rounds, bo.tolerance_sigma
        ));
    }
    // The misfit test of the plain fit saw the estimator's bias field in its residuals; what
    // is left after the correction is the noise, to be judged against the same prediction.
    if let Some(pred) = &r.residuals.predicted_rms {
        let worst = (0..2).map(|k| (c.noise_rms[k] / pred[k].max(1e-300)).powi(2)).fold(0.0, f64::max);
        if worst <= r.residuals.chi2_dof_ok.map_or(4.0, |ok| ok[1]) && r.residuals.misfit {
            r.warnings.retain(|w| !w.starts_with("model misfit"));
            r.residuals.misfit = false;
            r.warnings.push(format!(
                "bias correction: the plain fit's misfit was the estimator's bias; the bias-free residuals are \
                 {:.2}x / {:.2}x the predicted noise",
                c.noise_rms[0] / pred[0],
                c.noise_rms[1] / pred[1]
            ));
        }
    }
    r.state = c.state.clone();
    r.std_errors = c.std_errors.clone();
    // std_errors_noise stays the plain fit's: the noise model alone does not see the bias, and
    // the Jacobian barely moves with the correction.
    r.covariance = c.covariance.clone();
    r.correlations = c.correlations.clone();
    let after = observe(&r.state.sensor)?;
    r.before = error_stats(start, &after);
    r.after = error_stats(&r.state, &after);
    r.bias = Some(c);
    Ok((r, after))
}

/// One column of the Table 3.2 stages.
#[derive(Debug, Clone)]
pub struct StageResult {
    /// `base`, `refraction`, `long_gap`, `trans_gap`, `width_fit`.
    pub name: &'static str,
    pub specs: Vec<ParamSpec>,
    /// The NLSQ width: `constant 1.15 px`, `width model (given)` or `quartic fit (eq 3.4)`.
    pub width: String,
    pub result: CalibrationResult,
    pub obs: Vec<Observation>,
}

/// The parameters the Table 3.2 stages add to the base, in order.
pub const STAGE_ADDITIONS: [(&str, &str); 3] =
    [("refraction", "n_glass"), ("long_gap", "gap_long"), ("trans_gap", "gap_trans")];

/// The parameter lists of the stages: `base` less `n_glass, gap_long, gap_trans` is the base
/// stage; the next three add `n_glass`, `gap_long`, `gap_trans` in turn; `width_fit` refits the
/// last list with a fitted width model.
pub fn stage_lists(base: &[ParamSpec]) -> Vec<(&'static str, Vec<ParamSpec>)> {
    let added: Vec<&str> = STAGE_ADDITIONS.iter().map(|a| a.1).collect();
    let mut list: Vec<ParamSpec> = base.iter().filter(|p| !added.contains(&p.name)).copied().collect();
    let mut out = vec![("base", list.clone())];
    for (stage, name) in STAGE_ADDITIONS {
        if let Some(p) = super::PARAMS.iter().find(|p| p.name == name) {
            list.push(*p);
        }
        out.push((stage, list.clone()));
    }
    out.push(("width_fit", list));
    out
}

/// Run the Table 3.2 stages (vector domain only), each from the previous stage's result.
/// `width_fit` supplies the width model of the last stage from the state reached so far (the
/// command line fits it with `widthfit`, which this layer does not import).
#[allow(clippy::too_many_arguments)]
pub fn run_stages(
    ds: &Dataset,
    truths: &[Truth],
    start: &CalState,
    base: &[ParamSpec],
    opts: &PassOptions,
    given_width: bool,
    engine: &Engine,
    width_fit: &dyn Fn(&CalState) -> Result<WidthModel, CalibrateError>,
) -> Result<Vec<StageResult>, CalibrateError> {
    if opts.domain == Domain::Image {
        return Err(CalibrateError::Invalid(
            "--stages: the Table 3.2 stages run in the vector domain only; drop --domain image or --stages".into(),
        ));
    }
    let mut state = start.clone();
    let mut out = Vec::new();
    // One detection of the set for every stage (each stage matches it with its own sensor).
    let dets = detections(ds, opts.algorithm);
    for (name, specs) in stage_lists(base) {
        let mut o = opts.clone();
        let width = if name == "width_fit" {
            o.width = width_fit(&state)?;
            "quartic fit (eq 3.4)".to_string()
        } else if given_width {
            "width model (given)".to_string()
        } else {
            "constant 1.15 px".to_string()
        };
        log::info!("calibrate: stage {name}: {}", specs.iter().map(|p| p.name).collect::<Vec<_>>().join(","));
        let (r, obs) = calibration_pass_detected(ds, truths, &state, &specs, &o, &dets, engine)?;
        state = r.state.clone();
        out.push(StageResult { name, specs, width, result: r, obs });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::params::parse_params;

    #[test]
    fn stages_take_the_base_from_the_list_and_add_the_table_parameters() {
        let base = parse_params("rho_x,h,gap_long,rx").unwrap();
        let lists = stage_lists(&base);
        let names: Vec<(&str, Vec<&str>)> =
            lists.iter().map(|(s, l)| (*s, l.iter().map(|p| p.name).collect())).collect();
        assert_eq!(names[0], ("base", vec!["rho_x", "h", "boresight.rx"]));
        assert_eq!(names[1].1, ["rho_x", "h", "boresight.rx", "n_glass"]);
        assert_eq!(names[3].1, ["rho_x", "h", "boresight.rx", "n_glass", "gap_long", "gap_trans"]);
        assert_eq!(names[4].0, "width_fit");
        assert_eq!(names[4].1, names[3].1);
    }
}
