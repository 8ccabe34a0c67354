//! report.json's fit fields, shaped like scipy's `least_squares` result (docs/calibrate.md lists
//! them): what ran, how it stopped, what it cost, the parameters with their uncertainties, and
//! the residuals against the noise model.

use super::params::{unit, CalState};
use super::pass::StageResult;
use super::solve::{status_meaning, CalibrationResult};
use serde_json::{json, Map, Value};

fn finite(v: f64) -> Value {
    if v.is_finite() {
        json!(v)
    } else {
        Value::Null
    }
}

/// `parameters.<name>.{value, start, std_error, std_error_noise_model, unit}`.
pub fn parameters_json(r: &CalibrationResult, start: &CalState) -> Value {
    let m: Map<String, Value> = r
        .specs
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let noise = r.std_errors_noise.as_ref().map(|s| finite(s[k])).unwrap_or(Value::Null);
            (
                p.name.to_string(),
                json!({
                    "value": r.state.get(p.name),
                    "start": start.get(p.name),
                    "std_error": finite(r.std_errors[k]),
                    "std_error_noise_model": noise,
                    "unit": unit(p.name),
                }),
            )
        })
        .collect();
    Value::Object(m)
}

/// The fit fields of report.json (the command line adds the dataset's).
pub fn fit_json(r: &CalibrationResult, start: &CalState) -> Value {
    let names: Vec<&str> = r.specs.iter().map(|p| p.name).collect();
    json!({
        "domain": r.domain,
        "solver": r.solver,
        "success": r.success,
        "status": r.status,
        "status_meaning": status_meaning(r.status),
        "stop_reason": r.stop_reason,
        "message": r.message,
        "nfev": r.evaluations.nfev,
        "njev": r.evaluations.njev,
        "model_evaluations": r.evaluations.model_evaluations,
        "iterations": r.iterations,
        "passes": r.passes,
        "cost": finite(r.cost),
        "cost_definition": r.cost_definition,
        "parameters": parameters_json(r, start),
        "std_error_basis": "std_error: s^2 (J^T J)^+ scaled by the residuals' own scatter (s^2 = |r|^2 / dof; \
                            the image domain's r are noise-weighted, so s^2 = chi2_dof); std_error_noise_model: \
                            the noise model alone, no scaling (null without one)",
        "covariance": { "names": names, "matrix": r.covariance },
        "correlations": { "names": names, "matrix": r.correlations },
        "residuals": r.residuals,
        "bias_correction": bias_json(r),
        "before": r.before,
        "after": r.after,
        "warnings": r.warnings,
    })
}

/// What the estimator-bias correction did (null when off or in the image domain).
pub fn bias_json(r: &CalibrationResult) -> Value {
    let Some(c) = &r.bias else { return Value::Null };
    let shift: Map<String, Value> =
        r.specs.iter().zip(&c.shift).map(|(p, v)| (p.name.to_string(), finite(*v))).collect();
    json!({
        "method": "indirect inference: the noise-free set rendered at the parameters, estimated with the same \
                   estimator and sensor as the measured set, both fitted; parameters moved by the difference \
                   until the two fits agree (calibrate::bias)",
        "rounds": c.rounds,
        "converged": c.converged,
        "shift": shift,
        "frames_used": c.used,
        "bias_rms_rad": c.bias_rms,
        "noise_rms_rad": c.noise_rms,
        "std_error_basis": "measured residuals less the simulated (bias) residuals at the corrected parameters: \
                            s^2 (J^T J)^+ of the noise alone",
    })
}

/// One stage of `--stages`: its parameters, width, errors, and fit summary.
pub fn stage_json(s: &StageResult, start: &CalState) -> Value {
    let r = &s.result;
    json!({
        "stage": s.name,
        "params": s.specs.iter().map(|p| p.name).collect::<Vec<_>>().join(","),
        "width": s.width,
        "frames": s.obs.len(),
        "mean_error_rad": r.after.mean,
        "rms_error_rad": r.after.rms,
        "max_error_rad": r.after.max,
        "before": r.before,
        "after": r.after,
        "parameters": parameters_json(r, start),
        "success": r.success,
        "status": r.status,
        "nfev": r.evaluations.nfev,
        "njev": r.evaluations.njev,
        "iterations": r.iterations,
        "chi2_dof": r.residuals.chi2_dof.map(finite),
        "warnings": r.warnings,
    })
}
