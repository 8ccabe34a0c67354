//! One sweep point, start to end: the point's sensor, its frames (noise keyed by the spec's
//! seed and the point's global frame ids), every estimator, and — when the spec calibrates —
//! the calibration of the nominal sensor against the rendered set and the error on a held-out set.

use super::spec::Spec;
use super::{keys, SweepError};
use crate::calibrate::{CalState, Cost, Observation, SolverKind};
use crate::dataset::Truth;
use crate::engine::Engine;
use crate::estimate::{estimate_frames, Algorithm, EstimateOptions, Status};
use crate::io::num;
use crate::render::run::Renderer;
use crate::render::RenderOptions;
use crate::sensor::geometry::angle_between;
use crate::sensor::Sensor;

/// What happened to a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointStatus {
    /// Evaluated (its metrics may still be empty where no frame had an answer).
    Ok,
    /// The drawn values make a sensor outside the physical ranges: rejected, not run.
    NonPhysical,
    /// The evaluation stopped with an error (kept with its message; `--resume` runs it again).
    Failed,
}

impl PointStatus {
    /// The word in `results.csv`.
    pub fn as_str(&self) -> &'static str {
        match self {
            PointStatus::Ok => "ok",
            PointStatus::NonPhysical => "non_physical",
            PointStatus::Failed => "failed",
        }
    }
}

/// The result columns of a spec after `point`, the keys and before `status`.
pub fn metric_columns(spec: &Spec) -> Vec<String> {
    let mut cols = Vec::new();
    for a in spec.algorithms() {
        for m in ["mean_rad", "rms_rad", "p95_rad", "max_rad", "ok_fraction"] {
            cols.push(format!("{}_{m}", a.name()));
        }
    }
    if spec.run.calibrate {
        cols.extend(
            ["cal_before_mean_rad", "cal_before_rms_rad", "cal_fit_rms_rad", "cal_iterations", "cal_converged"]
                .map(String::from),
        );
        for p in &spec.run.params {
            cols.push(format!("cal_err_{p}"));
        }
    }
    cols
}

/// The evaluated point: its status, the metric cells (as written, so that every shard writes
/// the same bytes) and a message for failures and rejections.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluated {
    pub status: PointStatus,
    pub cells: Vec<String>,
    pub message: String,
}

/// The sensor of a point: the base with the varied keys set, validated as a whole.
pub fn point_sensor(spec: &Spec, values: &[f64]) -> Result<Sensor, (String, String)> {
    let set: Vec<(&str, f64)> = spec.vary.iter().zip(values).map(|(v, &x)| (v.key.as_str(), x)).collect();
    keys::with_values(&spec.sensor, &set)
}

/// Evaluate point `index` with `values` on `engine`.
pub fn evaluate(spec: &Spec, index: usize, values: &[f64], engine: &Engine) -> Evaluated {
    let empty = || vec![String::new(); metric_columns(spec).len()];
    let drawn = match point_sensor(spec, values) {
        Ok(s) => s,
        Err((key, why)) => {
            return Evaluated { status: PointStatus::NonPhysical, cells: empty(), message: format!("{key}: {why}") }
        }
    };
    match run_point(spec, index, &drawn, engine) {
        Ok(cells) => Evaluated { status: PointStatus::Ok, cells, message: String::new() },
        Err(e) => Evaluated { status: PointStatus::Failed, cells: empty(), message: e.to_string() },
    }
}

/// Frames of one set: truth directions, and the frames row-major.
struct Set {
    truths: Vec<Truth>,
    frames: Vec<f32>,
}

/// The point's frames to render: the calibration (or only) set's truths, the held-out set's,
/// and every frame's sun vector as the drawn sensor sees it (calibration set first).
fn point_suns(spec: &Spec, drawn: &Sensor) -> (Vec<Truth>, Vec<Truth>, Vec<[f64; 3]>) {
    let r = spec.run.repeats;
    let truths = |suns: &[[f64; 3]]| -> Vec<Truth> {
        suns.iter().flat_map(|&s| std::iter::repeat_n(Truth::Sun(s), r)).collect()
    };
    let (cal, hold) = (truths(&spec.suns), truths(&spec.holdout));
    let seen = cal.iter().chain(&hold).map(|t| t.sensor_sun(drawn)).collect();
    (cal, hold, seen)
}

/// The renderer of a point's sensor.
pub fn renderer(spec: &Spec, drawn: &Sensor) -> Renderer {
    Renderer::new(drawn, RenderOptions { noise: spec.run.noise, optics_only: false, sample_scale: 1 }, spec.seed)
}

/// The first global frame id of point `index` (the spec caps the total below 2^32).
pub fn first_id(spec: &Spec, index: usize) -> u32 {
    (index * spec.frames_per_point()) as u32
}

/// Split a point's rendered frames into its two sets.
fn split_sets(spec: &Spec, drawn: &Sensor, out: crate::render::run::Frames) -> (Set, Set) {
    let (cal, hold, _) = point_suns(spec, drawn);
    let frames: Vec<f32> = if spec.run.noise { out.counts.iter().map(|&c| c as f32).collect() } else { out.ideal };
    let (a, b) = frames.split_at(cal.len() * drawn.pixels as usize);
    (Set { truths: cal, frames: a.to_vec() }, Set { truths: hold, frames: b.to_vec() })
}

/// Render one point's frames on `engine` (global frame ids `index × frames_per_point ..`).
fn render_sets(spec: &Spec, index: usize, drawn: &Sensor, engine: &Engine) -> Result<(Set, Set), SweepError> {
    let (_, _, seen) = point_suns(spec, drawn);
    let out = renderer(spec, drawn).render(engine, first_id(spec, index), &seen)?;
    Ok(split_sets(spec, drawn, out))
}

/// Evaluate several points with their frames rendered in one batched dispatch (each frame with
/// its own sensor block): what the GPU path does with a sweep; the rows equal [`evaluate`]'s.
pub fn evaluate_batch(spec: &Spec, points: &[(usize, &[f64])], engine: &Engine) -> Vec<(usize, Evaluated)> {
    let mut out = Vec::with_capacity(points.len());
    let mut live: Vec<(usize, Sensor)> = Vec::new();
    for &(i, values) in points {
        match point_sensor(spec, values) {
            Ok(s) => live.push((i, s)),
            Err((key, why)) => out.push((
                i,
                Evaluated {
                    status: PointStatus::NonPhysical,
                    cells: vec![String::new(); metric_columns(spec).len()],
                    message: format!("{key}: {why}"),
                },
            )),
        }
    }
    let setups: Vec<_> = live.iter().map(|(_, s)| renderer(spec, s).setup()).collect();
    let parts: Vec<crate::stages::render::BatchPart> = live
        .iter()
        .enumerate()
        .map(|(j, &(i, _))| crate::stages::render::BatchPart {
            setup: j,
            first_id: first_id(spec, i),
            frames: spec.frames_per_point(),
        })
        .collect();
    let suns: Vec<[f64; 3]> = live.iter().flat_map(|(_, s)| point_suns(spec, s).2).collect();
    let fail = |e: String| Evaluated {
        status: PointStatus::Failed,
        cells: vec![String::new(); metric_columns(spec).len()],
        message: e,
    };
    if live.is_empty() {
        return out;
    }
    let frames = match engine.render_batch(&setups, &parts, &suns) {
        Ok(f) => f,
        Err(e) => {
            out.extend(live.iter().map(|(i, _)| (*i, fail(e.to_string()))));
            return out;
        }
    };
    let per = spec.frames_per_point() * spec.sensor.pixels as usize;
    for (j, (i, drawn)) in live.iter().enumerate() {
        let part = crate::render::run::Frames {
            counts: frames.counts[j * per..(j + 1) * per].to_vec(),
            ideal: frames.ideal[j * per..(j + 1) * per].to_vec(),
        };
        let (cal, hold) = split_sets(spec, drawn, part);
        let e = match finish_point(spec, drawn, cal, hold, engine) {
            Ok(cells) => Evaluated { status: PointStatus::Ok, cells, message: String::new() },
            Err(e) => fail(e.to_string()),
        };
        out.push((*i, e));
    }
    out.sort_by_key(|(i, _)| *i);
    out
}

fn options(spec: &Spec, sensor: &Sensor, alg: Algorithm) -> EstimateOptions {
    let mut o = EstimateOptions::new(sensor, alg);
    o.noise.quantised = spec.run.noise;
    o
}

/// Estimate `set` with `sensor`: every frame's angular error against the truth as `sensor`
/// sees it (`None` without an answer), and the observations for a calibration.
fn errors(
    spec: &Spec,
    sensor: &Sensor,
    alg: Algorithm,
    set: &Set,
    engine: &Engine,
) -> Result<(Vec<Option<f64>>, Vec<Observation>), SweepError> {
    let est = estimate_frames(sensor, &set.frames, &options(spec, sensor, alg), engine)?;
    let mut obs = Vec::new();
    let errs = est
        .iter()
        .zip(&set.truths)
        .enumerate()
        .map(|(i, (e, t))| match (e.status, e.s0, e.m) {
            (Status::Ok, Some(s), Some(m)) => {
                obs.push(Observation { id: i as u64, m, truth: *t });
                Some(angle_between(s, t.sensor_sun(sensor)))
            }
            _ => None,
        })
        .collect();
    Ok((errs, obs))
}

/// mean, rms, p95 (nearest rank), max [rad] and the ok fraction of a set's errors.
fn stats_cells(errs: &[Option<f64>]) -> Vec<String> {
    let ok: Vec<f64> = errs.iter().flatten().copied().collect();
    let frac = num(ok.len() as f64 / errs.len().max(1) as f64);
    match crate::estimate::report::error_stats(&ok) {
        Some(s) => {
            vec![num(s.mean_mrad * 1e-3), num(s.rms_mrad * 1e-3), num(s.p95_mrad * 1e-3), num(s.max_mrad * 1e-3), frac]
        }
        None => vec![String::new(), String::new(), String::new(), String::new(), frac],
    }
}

fn rms(errs: &[Option<f64>]) -> Option<(f64, f64)> {
    let ok: Vec<f64> = errs.iter().flatten().copied().collect();
    let n = ok.len() as f64;
    (n > 0.0).then(|| (ok.iter().sum::<f64>() / n, (ok.iter().map(|e| e * e).sum::<f64>() / n).sqrt()))
}

fn run_point(spec: &Spec, index: usize, drawn: &Sensor, engine: &Engine) -> Result<Vec<String>, SweepError> {
    let (cal, hold) = render_sets(spec, index, drawn, engine)?;
    finish_point(spec, drawn, cal, hold, engine)
}

/// Estimate (and calibrate) a point whose frames are rendered.
fn finish_point(spec: &Spec, drawn: &Sensor, cal: Set, hold: Set, engine: &Engine) -> Result<Vec<String>, SweepError> {
    let mut cells = Vec::new();
    if !spec.run.calibrate {
        let sensor = if spec.run.estimate_with == "nominal" { &spec.sensor } else { drawn };
        for alg in spec.algorithms() {
            cells.extend(stats_cells(&errors(spec, sensor, alg, &cal, engine)?.0));
        }
        return Ok(cells);
    }
    let (state, iterations, fit_rms, converged) = calibrate_point(spec, &cal, engine)?;
    let calibrated = state.to_sensor();
    for alg in spec.algorithms() {
        cells.extend(stats_cells(&errors(spec, &calibrated, alg, &hold, engine)?.0));
    }
    let cal_alg = super::spec::algorithm(&spec.run.calibrate_algorithm).unwrap_or(Algorithm::Nlsq);
    let before = rms(&errors(spec, &spec.sensor, cal_alg, &hold, engine)?.0);
    let opt = |v: Option<f64>| v.map(num).unwrap_or_default();
    cells.extend([
        opt(before.map(|b| b.0)),
        opt(before.map(|b| b.1)),
        num(fit_rms),
        iterations.to_string(),
        (converged as u8).to_string(),
    ]);
    let truth = CalState::new(drawn.clone());
    for p in &spec.run.params {
        cells.push(num(state.get(p) - truth.get(p)));
    }
    Ok(cells)
}

/// Calibrate the nominal sensor against the calibration set (Gauss–Newton on the angular-error
/// components, `passes` times, each pass re-estimating the peaks with the sensor of the last);
/// the state, total iterations, calibration-set rms and whether the last pass converged.
fn calibrate_point(spec: &Spec, cal: &Set, engine: &Engine) -> Result<(CalState, u64, f64, bool), SweepError> {
    let specs = crate::calibrate::params::parse_params(&spec.run.params.join(","))?;
    let alg = super::spec::algorithm(&spec.run.calibrate_algorithm).unwrap_or(Algorithm::Nlsq);
    let mut state = CalState::new(spec.sensor.clone());
    let (mut iterations, mut fit, mut converged) = (0u64, f64::NAN, false);
    for _ in 0..spec.run.passes {
        let sensor = state.to_sensor();
        let (_, obs) = errors(spec, &sensor, alg, cal, engine)?;
        let r = crate::calibrate::calibrate(&state, &specs, &obs, Cost::SumSq, SolverKind::GaussNewton, false)?;
        iterations += r.iterations;
        fit = r.after.rms;
        converged = r.success;
        state = r.state;
    }
    Ok((state, iterations, fit, converged))
}
