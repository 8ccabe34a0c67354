//! The image-domain fit through the batched normal-equations stage (`image_normal`): the
//! renderer's prediction and its finite-difference derivative frames for all frames at once,
//! every frame's `J^T J`, `J^T r`, `r^T r` from the stage (gain and offset eliminated), the sums
//! in f64 on the host, and Levenberg–Marquardt with step and cost tolerances.
//!
//! Derivatives are cheap where they may be: while far from the optimum both the prediction and
//! its derivative frames come from a coarse disc ([`coarse_sensor`], 4 of the 64 samples); once
//! a step falls below [`COARSE_TOL_SIGMA`] standard errors the prediction is rendered at full
//! quality with the coarse derivative frames (the bridge: the coarse optimum lies tens of
//! standard errors from the full one), and once that step is below the same tolerance the
//! full-quality Jacobian is rendered by *central* differences (it also gives the covariance:
//! forward differences' f32 rendering noise adds to `JᵀJ` and shrank the standard errors by up
//! to 10%) and reused for the remaining steps, which re-render only the prediction. The last steps' gradient is then the full-quality
//! one, so the fit stops at the full model's optimum (to a fraction of a standard error).

use super::params::{CalState, ParamSpec};
use super::solve::{Counter, STATUS_CONVERGED, STATUS_MAX_ITERATIONS, STATUS_OTHER, STATUS_STEP};
use super::{CalibrateError, Truth};
use crate::engine::Engine;
use crate::render::run::Renderer;
use crate::render::RenderOptions;
use crate::sensor::Sensor;
use crate::stages::image_normal::{
    rows_per_frame, ImageNormalFrame, ImageNormalParams, FRAME_USED, MAX_PARAMS, OUT_FLAT_PREDICTION,
    ROWS_BEFORE_DERIVATIVES,
};
use crate::stages::render::BatchPart;
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

/// Forward-difference step of the derivative frames, in scaled units (as the dense path's).
pub const FD_STEP: f64 = 1e-3;
/// Central-difference step of the last steps' and the covariance's Jacobian (the dense path's
/// too), in scaled units. **Decision:** 1e-2, not [`FD_STEP`]. The f32 renderer places a pixel
/// at about 2e-9 m (an ulp of the array coordinate), so a 1e-8 m step of `gap_long` (1e-3 of its
/// 1e-5 m scale) was realised with errors of ~20% per pixel. Across five noise seeds the kernel
/// and dense standard errors of `gap_long` then differed by up to 4.6%; at 1e-2 by at most 0.5%
/// (`tests/image_normal.rs`). Central differences of the smooth disc-integrated frames lose
/// O(h^2) there: 1e-7 m against micrometre features.
pub const CENTRAL_FD_STEP: f64 = 1e-2;
/// Stop when the Levenberg–Marquardt step is below this many standard errors
/// (`sqrt(dx^T J^T J dx / s^2)`; scipy's `xtol`, in the metric that matters). A smaller step
/// changes chi2 by less than the f32 renderer resolves ([`COST_TOL`]: on the demo set steps of
/// 0.1-0.25 sigma were rejected or accepted at random), so 0.2 is as close as the model allows.
pub const STEP_TOL_SIGMA: f64 = 0.2;
/// Leave the coarse disc when its step is below this many standard errors: its optimum lies
/// tens of standard errors from the full model's (39 on the demo set), so finer is wasted.
pub const COARSE_TOL_SIGMA: f64 = 5.0;
/// Stop when a step changes the cost by less than this fraction of itself (scipy's `ftol`): the
/// resolution of the f32 renderer's frames, whose rounding moves chi2 by about 1e-7 of itself.
pub const COST_TOL: f64 = 2e-7;
/// Iteration cap (trial steps, accepted or not).
pub const MAX_ITERS: u64 = 25;

/// One raw frame \[ADU\] and its truth.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageObservation {
    pub id: u64,
    pub truth: Truth,
    pub frame: Vec<f32>,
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

/// Which renderer a prediction comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quality {
    /// [`coarse_sensor`]'s disc: the early steps.
    Coarse,
    /// Full-quality predictions with the coarse derivative frames: the jump from the coarse
    /// optimum to the full model's, so the full Jacobian is rendered near the answer.
    Bridge,
    /// The sensor's own disc: the last steps, the covariance and the reported residuals.
    Full,
}

/// The sensor with a coarser solar disc: a quarter of the rings and of the sectors (4 of
/// ss411's 64 samples), so a render costs about a sixteenth.
pub fn coarse_sensor(s: &Sensor) -> Sensor {
    let mut c = s.clone();
    c.source.rings = s.source.rings.div_ceil(4).max(1);
    c.source.sectors = s.source.sectors.div_ceil(4).max(4);
    c
}

/// The set's normal equations in scaled units, summed over frames in f64.
#[derive(Debug, Clone)]
pub struct NormalSystem {
    pub jtj: DMatrix<f64>,
    pub jtr: DVector<f64>,
    /// `r^T r` of the noise-weighted residuals from the stage (f32 per frame).
    pub rtr: f64,
    /// The same chi2 in f64 on the host (`KernelProblem::chi2`): the accept test and the report.
    pub chi2: f64,
    /// Frames whose prediction had no contrast (gain not fitted, no Jacobian).
    pub flat: usize,
}

/// What a fit needs to evaluate the stage: the frames, f32 weights and the engine.
pub(crate) struct KernelProblem<'a> {
    pub base: &'a CalState,
    pub specs: &'a [ParamSpec],
    pub obs: &'a [ImageObservation],
    /// Per-pixel weights `1/sigma`, and as the stage reads them.
    pub weights: &'a [f64],
    pub weights32: Vec<f32>,
    pub engine: &'a Engine,
    pub counter: &'a Counter,
}

impl KernelProblem<'_> {
    fn pixels(&self) -> usize {
        self.base.sensor.pixels as usize
    }

    /// Ideal frames of every state in `xs` (scaled parameters) at `quality`, one batched render;
    /// `None` for a state that is not a valid sensor.
    pub fn predict(&self, xs: &[DVector<f64>], quality: Quality) -> Result<Vec<Option<Vec<f32>>>, CalibrateError> {
        let states: Vec<CalState> = xs.iter().map(|x| self.base.with_scaled(self.specs, x.as_slice())).collect();
        let valid: Vec<usize> = (0..states.len()).filter(|&i| states[i].is_valid()).collect();
        let opts = RenderOptions { noise: false, optics_only: false, sample_scale: 1 };
        let (mut setups, mut parts, mut suns) = (Vec::new(), Vec::new(), Vec::new());
        for (j, &i) in valid.iter().enumerate() {
            let s = &states[i];
            let sensor = if quality == Quality::Coarse { coarse_sensor(&s.sensor) } else { s.sensor.clone() };
            setups.push(Renderer::new(&sensor, opts, 0).setup());
            parts.push(BatchPart { setup: j, first_id: 0, frames: self.obs.len() });
            suns.extend(self.obs.iter().map(|o| s.true_sun(&o.truth)));
        }
        let frames = self.engine.render_batch(&setups, &parts, &suns).map_err(render_err)?;
        let n = self.obs.len() * self.pixels();
        let mut out = vec![None; xs.len()];
        for (j, &i) in valid.iter().enumerate() {
            out[i] = Some(frames.ideal[j * n..(j + 1) * n].to_vec());
        }
        Ok(out)
    }

    /// The prediction at `x` and its forward-difference derivative frames (`P` rows of the set
    /// each), or `None` where `x` or a step from it is not a valid sensor.
    pub fn derivatives(&self, x: &DVector<f64>, quality: Quality) -> Result<Option<Derivatives>, CalibrateError> {
        let mut xs = vec![x.clone()];
        for k in 0..x.len() {
            let mut v = x.clone();
            v[k] += FD_STEP;
            xs.push(v);
        }
        self.counter.fev();
        self.counter.jev_forward(x.len());
        let mut frames = self.predict(&xs, quality)?.into_iter();
        let Some(Some(pred)) = frames.next() else { return Ok(None) };
        let mut d = Vec::with_capacity(x.len());
        for f in frames {
            let Some(f) = f else { return Ok(None) };
            d.push(f.par_iter().zip(&pred).map(|(a, b)| ((*a as f64 - *b as f64) / FD_STEP) as f32).collect());
        }
        Ok(Some(Derivatives { pred, d }))
    }

    /// The prediction at `x` and its central-difference derivative frames at full quality, for
    /// the last steps and the covariance: central differences have no O(h) truncation bias and a
    /// quarter of the forward differences' f32 rendering noise, which would otherwise add its own
    /// variance to `JᵀJ` and shrink the standard errors.
    pub fn central_derivatives(&self, x: &DVector<f64>) -> Result<Option<Derivatives>, CalibrateError> {
        let mut xs = vec![x.clone()];
        for sign in [1.0, -1.0] {
            for k in 0..x.len() {
                let mut v = x.clone();
                v[k] += sign * CENTRAL_FD_STEP;
                xs.push(v);
            }
        }
        self.counter.fev();
        self.counter.jev(x.len());
        let frames = self.predict(&xs, Quality::Full)?;
        let Some(pred) = frames[0].clone() else { return Ok(None) };
        let np = x.len();
        let mut d = Vec::with_capacity(np);
        for k in 0..np {
            let (Some(a), Some(b)) = (&frames[1 + k], &frames[1 + np + k]) else { return Ok(None) };
            d.push(
                a.par_iter().zip(b).map(|(a, b)| ((*a as f64 - *b as f64) / (2.0 * CENTRAL_FD_STEP)) as f32).collect(),
            );
        }
        Ok(Some(Derivatives { pred, d }))
    }

    /// The prediction at `x` alone (a trial step that reuses derivative frames).
    pub fn prediction(&self, x: &DVector<f64>, quality: Quality) -> Result<Option<Vec<f32>>, CalibrateError> {
        self.counter.fev();
        Ok(self.predict(std::slice::from_ref(x), quality)?.pop().flatten())
    }

    /// The stage's blocks for prediction `pred` and derivative frames `d`, summed in f64.
    pub fn system(&self, pred: &[f32], d: &[Vec<f32>]) -> Result<NormalSystem, CalibrateError> {
        let (px, np) = (self.pixels(), d.len());
        if np > MAX_PARAMS {
            return Err(CalibrateError::Invalid(format!(
                "the image-domain kernel fits at most {MAX_PARAMS} parameters ({np} asked); use --image-method dense"
            )));
        }
        let params = ImageNormalParams::new(px, np);
        let len = rows_per_frame(np) * px;
        let mut rows = vec![0f32; self.obs.len() * len];
        rows.par_chunks_mut(len).enumerate().for_each(|(f, row)| {
            let at = f * px..(f + 1) * px;
            row[..px].copy_from_slice(&self.obs[f].frame);
            row[px..2 * px].copy_from_slice(&self.weights32[at.clone()]);
            row[2 * px..3 * px].copy_from_slice(&pred[at.clone()]);
            for (k, dk) in d.iter().enumerate() {
                let r = (ROWS_BEFORE_DERIVATIVES + k) * px;
                row[r..r + px].copy_from_slice(&dk[at.clone()]);
            }
        });
        let frames = vec![ImageNormalFrame { flags: [FRAME_USED, 0, 0, 0] }; self.obs.len()];
        let out =
            self.engine.image_normal(&params, &frames, &rows).map_err(|e| CalibrateError::Solver(e.to_string()))?;
        let chi2 = self.chi2(pred);
        let mut sys = NormalSystem { jtj: DMatrix::zeros(np, np), jtr: DVector::zeros(np), rtr: 0.0, chi2, flat: 0 };
        for o in &out {
            for k in 0..np {
                for l in 0..np {
                    sys.jtj[(k, l)] += o.jtj[k][l] as f64;
                }
                sys.jtr[k] += o.jtr[k] as f64;
            }
            sys.rtr += o.misc[0] as f64;
            sys.flat += usize::from(o.misc[3] == OUT_FLAT_PREDICTION);
        }
        Ok(sys)
    }
}

impl KernelProblem<'_> {
    /// chi2 of prediction `pred` in f64, each frame's gain and offset by [`affine_fit`] (the
    /// dense path's residuals): the stage's f32 sums resolve chi2 to about 1e-6 of itself,
    /// more than the cost change of a 0.1-sigma step (measured on the demo set: steps of
    /// 0.1-0.4 sigma rejected on rounding), so the accept test uses this one.
    pub fn chi2(&self, pred: &[f32]) -> f64 {
        let px = self.pixels();
        self.obs
            .par_iter()
            .enumerate()
            .map(|(f, o)| {
                let (p, w) = (&pred[f * px..(f + 1) * px], &self.weights[f * px..(f + 1) * px]);
                let (a, b) = affine_fit(p, &o.frame, w);
                (0..px).map(|m| (w[m] * (o.frame[m] as f64 - a * p[m] as f64 - b)).powi(2)).sum::<f64>()
            })
            .sum()
    }
}

fn render_err(e: crate::gpu::GpuError) -> CalibrateError {
    CalibrateError::Solver(format!("image-domain render failed: {e}"))
}

/// A prediction and its derivative frames, each `frames × pixels`.
#[derive(Debug, Clone)]
pub struct Derivatives {
    pub pred: Vec<f32>,
    pub d: Vec<Vec<f32>>,
}

/// The damped step `(J^T J + lambda diag(J^T J)) dx = -J^T r` (Marquardt's scaling).
pub fn damped_step(sys: &NormalSystem, lambda: f64) -> DVector<f64> {
    let mut a = sys.jtj.clone();
    for k in 0..a.nrows() {
        a[(k, k)] += lambda * sys.jtj[(k, k)].max(1e-300);
    }
    let rhs = -&sys.jtr;
    match a.clone().cholesky() {
        Some(c) => c.solve(&rhs),
        None => a.pseudo_inverse(1e-12).map(|p| p * rhs).unwrap_or_else(|_| DVector::zeros(sys.jtr.len())),
    }
}

/// The size of step `dx` in standard errors: `sqrt(dx^T J^T J dx / s^2)`, `s^2 = chi2 / dof`.
pub fn step_sigma(sys: &NormalSystem, dx: &DVector<f64>, dof: f64) -> f64 {
    let s2 = (sys.chi2 / dof).max(1e-300);
    (dx.dot(&(&sys.jtj * dx)) / s2).max(0.0).sqrt()
}

/// Where the fit ended.
#[derive(Debug, Clone)]
pub struct LmRun {
    pub x: DVector<f64>,
    /// The full-quality system at `x` (Jacobian from the last full-quality derivative frames).
    pub sys: NormalSystem,
    pub iterations: u64,
    pub status: i32,
    pub stop_reason: String,
}

/// The Levenberg–Marquardt state between steps.
struct Lm {
    x: DVector<f64>,
    quality: Quality,
    der: Derivatives,
    sys: NormalSystem,
    lambda: f64,
    /// Whether `der.d` was rendered at `x` (false after a step that reused it).
    fresh: bool,
}

/// Fit from `x0` (scaled units); `dof` = pixels − parameters − 2 frames.
pub(crate) fn levenberg_marquardt(
    p: &KernelProblem,
    x0: DVector<f64>,
    dof: f64,
    coarse_first: bool,
) -> Result<LmRun, CalibrateError> {
    let quality = if coarse_first { Quality::Coarse } else { Quality::Full };
    let mut lm = start(p, x0, quality)?;
    let mut iterations = 0;
    let (status, stop_reason) = loop {
        let dx = damped_step(&lm.sys, lm.lambda);
        let size = step_sigma(&lm.sys, &dx, dof);
        let tol = if lm.quality == Quality::Full { STEP_TOL_SIGMA } else { COARSE_TOL_SIGMA };
        if size < tol {
            match lm.quality {
                Quality::Coarse => {
                    lm = bridge(p, lm)?;
                    continue;
                }
                Quality::Bridge => {
                    lm = start(p, lm.x, Quality::Full)?;
                    continue;
                }
                Quality::Full => {}
            }
            break (STATUS_STEP, format!("step below {STEP_TOL_SIGMA} standard errors ({size:.2e}; xtol)"));
        }
        if iterations >= MAX_ITERS {
            break (STATUS_MAX_ITERATIONS, "Maximum number of iterations reached".to_string());
        }
        iterations += 1;
        log::info!(
            "calibrate: iter {iterations:>5}  cost {:.6e}  step {size:.3e} sigma  lambda {:.1e}  ({:?})",
            0.5 * lm.sys.chi2,
            lm.lambda,
            lm.quality
        );
        let tried = trial(p, &lm, &(&lm.x + &dx))?;
        let change = tried.as_ref().map_or(f64::NEG_INFINITY, |t| (lm.sys.chi2 - t.1.chi2) / lm.sys.chi2);
        let resolved = lm.quality == Quality::Full && change.abs() < COST_TOL;
        match tried {
            Some((der, sys, fresh)) if change > 0.0 => {
                lm = Lm { x: &lm.x + &dx, der, sys, lambda: (lm.lambda / 10.0).max(1e-9), fresh, ..lm };
            }
            _ if resolved => {}
            // A reused Jacobian that no longer points downhill: render a fresh one here.
            _ if !lm.fresh => lm = start(p, lm.x, Quality::Full)?,
            _ if lm.lambda < 1e6 => lm.lambda *= 10.0,
            _ => break (STATUS_OTHER, "no damped step lowers the cost (lambda 1e6)".to_string()),
        }
        if resolved {
            let why =
                format!("a {size:.2} sigma step changed the cost by {change:.1e} of itself, below {COST_TOL:e} (ftol)");
            break (STATUS_CONVERGED, why);
        }
    };
    // The covariance uses the full phase's central Jacobian, rendered up to 5 standard errors
    // from the optimum; one rendered at the optimum itself was measured on the demo set: its
    // standard errors move by 0.97-1.05x (the f32 renderer's resolution of a derivative), for
    // 60% more time.
    if lm.quality != Quality::Full {
        lm = start(p, lm.x, Quality::Full)?;
    }
    Ok(LmRun { x: lm.x, sys: lm.sys, iterations, status, stop_reason })
}

/// A fresh Jacobian at `x`: forward differences on the coarse disc, central ones at full
/// quality (the last steps and the covariance use it; see [`KernelProblem::central_derivatives`]).
fn start(p: &KernelProblem, x: DVector<f64>, quality: Quality) -> Result<Lm, CalibrateError> {
    let der = if quality == Quality::Full { p.central_derivatives(&x)? } else { p.derivatives(&x, quality)? };
    let der = der.ok_or_else(|| CalibrateError::Solver("the image-domain fit left the valid sensors".into()))?;
    let sys = p.system(&der.pred, &der.d)?;
    Ok(Lm { x, quality, der, sys, lambda: 1e-4, fresh: true })
}

/// From the coarse phase to the bridge: the full-quality prediction at `lm.x` with the coarse
/// derivative frames.
fn bridge(p: &KernelProblem, lm: Lm) -> Result<Lm, CalibrateError> {
    let Some(pred) = p.prediction(&lm.x, Quality::Full)? else { return start(p, lm.x, Quality::Full) };
    let sys = p.system(&pred, &lm.der.d)?;
    let der = Derivatives { pred, d: lm.der.d };
    Ok(Lm { x: lm.x, quality: Quality::Bridge, der, sys, lambda: 1e-4, fresh: false })
}

/// The trial point's derivatives (fresh on the coarse disc; the full-quality ones reused) and
/// system; `None` when it is not a valid sensor.
fn trial(
    p: &KernelProblem,
    lm: &Lm,
    x: &DVector<f64>,
) -> Result<Option<(Derivatives, NormalSystem, bool)>, CalibrateError> {
    if lm.quality == Quality::Coarse {
        let Some(der) = p.derivatives(x, Quality::Coarse)? else { return Ok(None) };
        let sys = p.system(&der.pred, &der.d)?;
        return Ok(Some((der, sys, true)));
    }
    let Some(pred) = p.prediction(x, Quality::Full)? else { return Ok(None) };
    let sys = p.system(&pred, &lm.der.d)?;
    Ok(Some((Derivatives { pred, d: lm.der.d.clone() }, sys, false)))
}
