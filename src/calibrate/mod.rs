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

use crate::cpu::simd::{array, Isa};
pub use crate::dataset::Truth;
use crate::engine::Engine;
use crate::lanes::F64s;
use crate::sensor::geometry::{angle_between, angle_between_lanes, tangent_basis};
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

    /// [`StateModel::angle_error`] of the observations `first ..` of `lanes` into `out` (as many
    /// as it holds; `first` a multiple of [`GROUP`]), `miss` where there is no solution:
    /// [`GROUP`] observations at a time in lanes on this CPU's best instruction set
    /// ([`angle_errors_on`]), the last `out.len() % GROUP` and every uncommon case one at a time.
    /// The lanes give the scalar path's angle to within 2 ulp (their `atan2` is a polynomial, not
    /// libm's) and the same bits on every instruction set.
    pub fn angle_errors_into(&self, lanes: &ObservationLanes, first: usize, miss: f64, out: &mut [f64]) {
        angle_errors_on(Isa::current(), self, lanes, first, miss, out)
    }

    /// [`StateModel::angle_errors_into`] of every observation of `lanes` over the pool (as a
    /// cost evaluation runs them; from a pool thread, so that the tasks are a join rather than a
    /// wake-up of the pool). The calling thread starts on its part at once, but a task it hands
    /// over starts only once an idle worker has taken it, so the caller's part is its even share
    /// plus [`HEAD_START`] observations ([`caller_share`]); the rest goes out in tasks of
    /// [`COST_CHUNK`]. Every error is computed alone, so the split changes no bit.
    pub fn angle_errors_pooled(&self, lanes: &ObservationLanes, miss: f64, out: &mut [f64]) {
        use rayon::prelude::*;
        let split = caller_share(out.len(), rayon::current_num_threads());
        let (mine, rest) = out.split_at_mut(split);
        rayon::join(
            || self.angle_errors_into(lanes, 0, miss, mine),
            || {
                rest.par_chunks_mut(COST_CHUNK)
                    .enumerate()
                    .for_each(|(c, out)| self.angle_errors_into(lanes, split + c * COST_CHUNK, miss, out))
            },
        );
    }

    /// [`StateModel::angle_errors_into`]'s loop: the inverse model
    /// ([`crate::sensor::geometry::InverseModel::apply_soa`], `apply`'s bits), the boresight
    /// rotation (glam's order, its bits) and the angle
    /// ([`crate::sensor::geometry::angle_between_lanes`]) [`GROUP`] lanes at a time.
    #[inline(always)]
    fn angle_errors_lanes(&self, lanes: &ObservationLanes, first: usize, miss: f64, out: &mut [f64]) {
        assert!(
            first % GROUP == 0 && first + out.len() <= lanes.obs.len(),
            "observations {first}.. of {}",
            lanes.obs.len()
        );
        let obs = &lanes.obs[first..first + out.len()];
        let b = self.boresight;
        let cols = [b.x_axis.to_array(), b.y_axis.to_array(), b.z_axis.to_array()];
        let full = out.len() / GROUP;
        let groups = &lanes.groups[first / GROUP..first / GROUP + full];
        // A block's inverse model first, then its angles: two short loops whose iterations
        // overlap, where one loop of both was bound by its chain of divisions and roots.
        let per_block = GROUP * BLOCK;
        for ((e, o), g) in out.chunks_mut(per_block).zip(obs.chunks(per_block)).zip(groups.chunks(BLOCK)) {
            let mut est = [([[0.0; GROUP]; 3], [false; GROUP]); BLOCK];
            for (est, g) in est.iter_mut().zip(g) {
                *est = self.inverse.apply_soa(&g.m);
            }
            for (((e, o), g), (est, plain)) in e.chunks_exact_mut(GROUP).zip(o.chunks_exact(GROUP)).zip(g).zip(&est) {
                let truth: [[f64; GROUP]; 3] = match &g.sun {
                    // As `glam::DMat3 * DVec3`: columns times components, summed left to right.
                    Some(s) => {
                        let s = s.map(F64s);
                        let axis = |a: usize| (cols[0][a] * s[0] + cols[1][a] * s[1] + cols[2][a] * s[2]).0;
                        [axis(0), axis(1), axis(2)]
                    }
                    None => self.platform_suns(o),
                };
                e.copy_from_slice(&angle_between_lanes(&truth, est));
                if *plain != [true; GROUP] {
                    self.uncommon_lanes(o, *plain, miss, e);
                }
            }
        }
        for (o, e) in obs[GROUP * full..].iter().zip(&mut out[GROUP * full..]) {
            *e = self.angle_error(o).unwrap_or(miss);
        }
    }

    /// [`StateModel::residual`] of the observations `first ..` of `lanes` into `out` (as many as
    /// it holds; `first` a multiple of [`GROUP`]), [`GROUP`] at a time in lanes on this CPU's
    /// best instruction set: `residual`'s bits (the same operations in its order, the angle by
    /// libm's `atan2` lane by lane).
    pub fn residuals_into(&self, lanes: &ObservationLanes, first: usize, out: &mut [[f64; 2]]) {
        residuals_on(Isa::current(), self, lanes, first, out)
    }

    /// [`StateModel::residuals_into`] of every observation of `lanes` over the pool, in tasks of
    /// [`COST_CHUNK`] (from a pool thread they are a join, as in [`Self::angle_errors_pooled`]).
    pub fn residuals_pooled(&self, lanes: &ObservationLanes, out: &mut [[f64; 2]]) {
        use rayon::prelude::*;
        out.par_chunks_mut(COST_CHUNK).enumerate().for_each(|(c, out)| self.residuals_into(lanes, c * COST_CHUNK, out));
    }

    /// [`StateModel::residuals_into`]'s loop: the inverse model
    /// ([`crate::sensor::geometry::InverseModel::apply_soa`]), the boresight rotation and its
    /// transpose (glam's order), the cross and dot products and the projection on the stored
    /// basis in lanes; groups with a lab-platform truth and the lanes `apply_soa` leaves out go
    /// through `residual` itself.
    #[inline(always)]
    fn residuals_lanes(&self, lanes: &ObservationLanes, first: usize, out: &mut [[f64; 2]]) {
        assert!(
            first % GROUP == 0 && first + out.len() <= lanes.obs.len(),
            "observations {first}.. of {}",
            lanes.obs.len()
        );
        let obs = &lanes.obs[first..first + out.len()];
        let b = self.boresight;
        let cols = [b.x_axis.to_array(), b.y_axis.to_array(), b.z_axis.to_array()];
        let full = out.len() / GROUP;
        let groups = &lanes.groups[first / GROUP..first / GROUP + full];
        for ((r, o), g) in out.chunks_exact_mut(GROUP).zip(obs.chunks_exact(GROUP)).zip(groups) {
            let (Some(sun), Some([e1, e2])) = (&g.sun, &g.basis) else {
                self.scalar_residuals(o, r);
                continue;
            };
            let (est, plain) = self.inverse.apply_soa(&g.m);
            let (s, e) = (sun.map(F64s), est.map(F64s));
            // t = B s, columns times components summed left to right (glam's `DMat3 * DVec3`).
            let t: [F64s<GROUP>; 3] = array(|a| cols[0][a] * s[0] + cols[1][a] * s[1] + cols[2][a] * s[2]);
            let c = [t[1] * e[2] - t[2] * e[1], t[2] * e[0] - t[0] * e[2], t[0] * e[1] - t[1] * e[0]];
            let sine = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt().0;
            let cosine = (t[0] * e[0] + t[1] * e[1] + t[2] * e[2]).0;
            let k: [f64; GROUP] = array(|l| if sine[l] > 0.0 { sine[l].atan2(cosine[l]) / sine[l] } else { 1.0 });
            // Bᵀ c: the columns of Bᵀ are the rows of B.
            let back: [F64s<GROUP>; 3] = array(|a| cols[a][0] * c[0] + cols[a][1] * c[1] + cols[a][2] * c[2]);
            let along = |e: &[[f64; GROUP]; 3]| {
                let e = e.map(F64s);
                (back[0] * e[0] + back[1] * e[1] + back[2] * e[2]).0
            };
            let (p1, p2) = (along(e1), along(e2));
            for l in 0..GROUP {
                r[l] = if plain[l] { [k[l] * p1[l], k[l] * p2[l]] } else { self.residual(&o[l]) };
            }
        }
        self.scalar_residuals(&obs[GROUP * full..], &mut out[GROUP * full..]);
    }

    /// [`StateModel::residual`] one observation at a time (a group with lab-platform truths, and
    /// the tail past the last whole group).
    #[cold]
    #[inline(never)]
    fn scalar_residuals(&self, obs: &[Observation], out: &mut [[f64; 2]]) {
        for (r, o) in out.iter_mut().zip(obs) {
            *r = self.residual(o);
        }
    }

    /// Lab-platform truths of a group of observations by component (out of the lanes' hot loop).
    #[cold]
    #[inline(never)]
    fn platform_suns(&self, o: &[Observation]) -> [[f64; GROUP]; 3] {
        let suns: [[f64; 3]; GROUP] = array(|l| self.true_sun(&o[l].truth));
        array(|a| array(|l| suns[l][a]))
    }

    /// The lanes the inverse model's common path left out, one at a time (out of the hot loop).
    #[cold]
    #[inline(never)]
    fn uncommon_lanes(&self, o: &[Observation], plain: [bool; GROUP], miss: f64, e: &mut [f64]) {
        for l in (0..GROUP).filter(|&l| !plain[l]) {
            e[l] = self.angle_error(&o[l]).unwrap_or(miss);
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

crate::cpu::simd::dispatch! {
    /// [`StateModel::angle_errors_into`] on a chosen instruction set (the parity test runs each).
    pub fn angle_errors_on(model: &StateModel<'_>, lanes: &ObservationLanes<'_>, first: usize, miss: f64, out: &mut [f64]) {
        model.angle_errors_lanes(lanes, first, miss, out)
    }
}

crate::cpu::simd::dispatch! {
    /// [`StateModel::residuals_into`] on a chosen instruction set (the parity test runs each).
    pub fn residuals_on(model: &StateModel<'_>, lanes: &ObservationLanes<'_>, first: usize, out: &mut [[f64; 2]]) {
        model.residuals_lanes(lanes, first, out)
    }
}

/// Observations a lane group of [`StateModel::angle_errors_into`] takes: four AVX2 registers of
/// f64, so that each step of the inverse model and the angle has four independent chains of
/// divisions and roots in flight (a group of four, one register, was bound by their latency:
/// 772 observations took 19.8 us a cost evaluation on one Zen 3 thread, 15.6 us in groups of 16;
/// groups of 8 took 17.4-18.9 us).
pub const GROUP: usize = 16;

/// Observations per parallel task of [`StateModel::angle_errors_pooled`] (a few tasks per thread
/// for a typical set; a multiple of the lanes' group).
pub const COST_CHUNK: usize = 12 * GROUP;

/// Observations of a cost evaluation the calling thread takes beyond its even share
/// ([`StateModel::angle_errors_pooled`]): about the time an idle worker takes to start on a task
/// handed over, worth some 100-200 observations on a 2-vCPU VM (BENCHMARKS.md, twenty-fourth round).
pub const HEAD_START: usize = 10 * GROUP;

/// The observations `0..` [`caller_share`]`(n, threads)` of `n` the calling thread evaluates
/// itself: its share of `n` and of [`HEAD_START`] for each other thread, in whole groups, or all
/// `n` where that share reaches them (on one thread, always).
pub fn caller_share(n: usize, threads: usize) -> usize {
    let threads = threads.max(1);
    let share = (n + HEAD_START * (threads - 1)) / threads;
    if share >= n {
        n
    } else {
        share / GROUP * GROUP
    }
}

/// Groups per block of [`StateModel::angle_errors_into`]'s loop.
const BLOCK: usize = 4;

/// A fit's observations [`GROUP`] at a time, stored by component for the lanes of
/// [`StateModel::angle_errors_into`]: built once per fit, since the peaks and truths stay the
/// same through every cost evaluation; with the buffer every evaluation writes its errors into.
pub struct ObservationLanes<'a> {
    obs: &'a [Observation],
    groups: Vec<Group>,
    errors: std::sync::Mutex<Vec<f64>>,
}

/// [`GROUP`] consecutive observations by component.
struct Group {
    /// Peak positions, `m[peak][lane]`.
    m: [[f64; GROUP]; 4],
    /// Sun-vector truths before the boresight rotation, `s[axis][lane]`, when all are.
    sun: Option<[[f64; GROUP]; 3]>,
    /// With `sun`: the residual's basis of each truth's tangent plane ([`tangent_basis`]),
    /// `basis[k][axis][lane]` for `e1`, `e2`.
    basis: Option<[[[f64; GROUP]; 3]; 2]>,
}

impl<'a> ObservationLanes<'a> {
    pub fn new(obs: &'a [Observation]) -> ObservationLanes<'a> {
        let group = |q: &[Observation]| {
            let suns: Option<[[f64; 3]; GROUP]> = q
                .iter()
                .all(|o| matches!(o.truth, Truth::Sun(_)))
                .then(|| array(|l| if let Truth::Sun(s) = q[l].truth { s } else { [0.0; 3] }));
            let by_axis = |v: [[f64; 3]; GROUP]| array(|a| array(|l| v[l][a]));
            Group {
                m: array(|k| array(|l| q[l].m[k])),
                sun: suns.map(by_axis),
                basis: suns.map(|s| {
                    let b = s.map(tangent_basis);
                    [by_axis(b.map(|b| b.0)), by_axis(b.map(|b| b.1))]
                }),
            }
        };
        let errors = std::sync::Mutex::new(vec![0.0; obs.len()]);
        ObservationLanes { obs, groups: obs.chunks_exact(GROUP).map(group).collect(), errors }
    }

    /// The number of observations.
    pub fn len(&self) -> usize {
        self.obs.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    /// The per-observation error buffer of a cost evaluation (one per fit, not per evaluation).
    pub(crate) fn errors(&self) -> std::sync::MutexGuard<'_, Vec<f64>> {
        self.errors.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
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

/// Error statistics of a set of angular errors \[rad\].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ErrorStats {
    pub count: usize,
    pub failed: usize,
    pub mean: f64,
    pub rms: f64,
    pub p95: f64,
    pub max: f64,
}

/// Mean, RMS, nearest-rank 95th percentile and max of the observations' errors under `state`
/// ([`crate::estimate::report::spread`]; zeros when no observation has a solution).
pub fn error_stats(state: &CalState, obs: &[Observation]) -> ErrorStats {
    let model = state.model();
    let mut e: Vec<f64> = obs.iter().filter_map(|o| model.angle_error(o)).collect();
    let failed = obs.len() - e.len();
    let s = crate::estimate::report::spread(&mut e).unwrap_or_default();
    ErrorStats { count: e.len(), failed, mean: s.mean, rms: s.rms, p95: s.p95, max: s.max }
}

/// Peak positions of every frame under `sensor` (frames whose estimate failed are left out),
/// matched from `dets` (the set's [`detections`]) where given: detection does not depend on
/// the sensor, so a re-fit with a fitted sensor matches the same physical peaks again.
#[allow(clippy::too_many_arguments)]
pub fn observations(
    ds: &crate::dataset::Dataset,
    truths: &[Truth],
    sensor: &crate::sensor::Sensor,
    algorithm: crate::estimate::Algorithm,
    width: &crate::estimate::width_model::WidthModel,
    dets: Option<&crate::estimate::Detections>,
    engine: &Engine,
) -> Result<(Vec<Observation>, Vec<crate::estimate::FrameEstimate>), crate::gpu::GpuError> {
    let mut opts = crate::estimate::EstimateOptions::new(sensor, algorithm);
    opts.width = *width;
    let est = crate::estimate::estimate_frames_detected(sensor, &ds.frames, dets, &opts, engine)?;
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

/// The detections of a dataset's frames under `algorithm`'s threshold rule, for
/// [`observations`] with any sensor.
pub fn detections(ds: &crate::dataset::Dataset, algorithm: crate::estimate::Algorithm) -> crate::estimate::Detections {
    let opts = crate::estimate::EstimateOptions::new(&ds.sensor, algorithm);
    crate::estimate::Detections::of(&ds.frames, ds.sensor.pixels as usize, &opts.detect)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::geometry::sun_from_angles;
    use crate::Sensor;

    /// A tilted boresight and 1003 observations of a slightly different sensor: real suns,
    /// misses (peaks off the array, NaN), suns at the FOV edge and a block of lab-platform truths.
    fn mixed_observations() -> (CalState, Vec<Observation>) {
        use crate::mounting::PlatformCommand;
        let mut state = CalState::new(Sensor::ss411());
        state.set("boresight.rx", 2e-3);
        state.set("boresight.ry", -1.5e-3);
        state.set("boresight.rz", 0.3);
        let truth_sensor = {
            let mut s = Sensor::ss411();
            s.h = 4.05e-3;
            s.rho_x += 3e-6;
            s
        };
        let fov = truth_sensor.fov_half_angle();
        let obs = (0..1003u64)
            .map(|i| {
                let zeta = match i % 7 {
                    5 => fov - 1e-13,
                    _ => fov * ((i * 37 % 101) as f64 / 101.0),
                };
                let s0 = sun_from_angles(zeta, 0.61 * i as f64);
                let m = match i % 11 {
                    3 => [f64::NAN, 100.0, 110.0, 120.0],
                    7 => [-3.0, 300.0, 110.0, 120.0],
                    _ => truth_sensor.forward(s0).map(|p| p.positions()).unwrap_or([f64::NAN; 4]),
                };
                let truth = if (40..48).contains(&i) {
                    Truth::Platform(PlatformCommand { a1: 0.01 * i as f64, a2: -0.2, a3: 0.1 })
                } else {
                    Truth::Sun(s0)
                };
                Observation { id: i, m, truth }
            })
            .collect();
        (state, obs)
    }

    /// The cost's lanes against `angle_error` one observation at a time ([`mixed_observations`],
    /// a tail past the last group and a start inside the set), on both instruction sets, which
    /// agree bit for bit.
    #[test]
    fn angle_error_lanes_equal_the_scalar_to_two_ulps() {
        let (state, obs) = mixed_observations();
        let model = state.model();
        let lanes = ObservationLanes::new(&obs);
        let miss = 0.5;
        let (mut worst, mut misses) = (0.0f64, 0);
        for first in [0, GROUP] {
            let n = obs.len() - first;
            let (mut base, mut avx) = (vec![0.0; n], vec![0.0; n]);
            angle_errors_on(Isa::Baseline, &model, &lanes, first, miss, &mut base);
            angle_errors_on(Isa::Avx2, &model, &lanes, first, miss, &mut avx);
            assert!(base.iter().zip(&avx).all(|(a, b)| a.to_bits() == b.to_bits()), "instruction sets differ");
            for (o, &got) in obs[first..].iter().zip(&base) {
                let want = model.angle_error(o).unwrap_or(miss);
                misses += (want == miss) as usize;
                let ulp = f64::EPSILON * want.abs().max(f64::MIN_POSITIVE);
                worst = worst.max((got - want).abs() / ulp);
            }
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
        assert!(misses > 100, "{misses} misses: the test must reach the scalar path");
    }

    /// The pooled cost evaluation gives the errors of one thread's pass bit for bit, on pools of
    /// one to three threads, whatever the caller's part ([`caller_share`]).
    #[test]
    fn pooled_angle_errors_equal_one_pass() {
        let (state, obs) = mixed_observations();
        let model = state.model();
        let lanes = ObservationLanes::new(&obs);
        let mut want = vec![0.0; obs.len()];
        model.angle_errors_into(&lanes, 0, 0.5, &mut want);
        for threads in 1..=3 {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let mut got = vec![f64::NAN; obs.len()];
            pool.install(|| model.angle_errors_pooled(&lanes, 0.5, &mut got));
            assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "{threads} threads");
        }
    }

    /// The caller's part: whole groups, never more than there are, all of them on one thread,
    /// its even share plus the head start where there is room, and the rest for the others.
    #[test]
    fn the_caller_takes_its_share_and_a_head_start() {
        assert_eq!(caller_share(800, 2), 480); // (800 + 160) / 2
        assert_eq!(caller_share(800, 1), 800);
        assert_eq!(caller_share(7, 1), 7);
        assert_eq!(caller_share(7, 2), 7); // fewer than the head start: the caller takes all
        assert_eq!(caller_share(100, 2), 100); // (100 + 160) / 2 reaches 100: none handed over
        assert_eq!(caller_share(400, 2), 272); // (400 + 160) / 2 = 280, 17 whole groups
        assert_eq!(caller_share(800, 4), 320); // (800 + 3 * 160) / 4
        for n in [0, 1, 15, 16, 17, 100, 161, 800, 10_000] {
            for threads in 1..=16 {
                let k = caller_share(n, threads);
                assert!(k <= n && (k % GROUP == 0 || k == n), "{n} on {threads}: {k}");
                assert!(threads > 1 || k == n, "{n} on one thread: {k}");
                let even = n / threads / GROUP * GROUP;
                assert!(k >= even.min(n), "{n} on {threads}: {k} below the even share {even}");
            }
        }
    }

    /// The residuals' lanes give `residual`'s bits on both instruction sets ([`mixed_observations`],
    /// a start inside the set, a tail past the last group), and through the pool.
    #[test]
    fn residual_lanes_equal_the_scalar_bit_for_bit() {
        let (state, obs) = mixed_observations();
        let model = state.model();
        let lanes = ObservationLanes::new(&obs);
        let bits = |r: &[[f64; 2]]| r.iter().flat_map(|r| r.map(f64::to_bits)).collect::<Vec<u64>>();
        let (mut penalties, mut nonzero) = (0, 0);
        for first in [0, GROUP, 3 * GROUP] {
            let want: Vec<[f64; 2]> = obs[first..].iter().map(|o| model.residual(o)).collect();
            penalties += want.iter().filter(|r| **r == [NO_SOLUTION_PENALTY; 2]).count();
            nonzero += want.iter().filter(|r| r[0] != 0.0 && r[0].is_finite() && r[0].abs() < 1.0).count();
            for isa in [Isa::Baseline, Isa::Avx2] {
                let mut got = vec![[0.0; 2]; want.len()];
                residuals_on(isa, &model, &lanes, first, &mut got);
                assert_eq!(bits(&got), bits(&want), "{isa:?} from {first}");
            }
        }
        let mut pooled = vec![[0.0; 2]; obs.len()];
        model.residuals_pooled(&lanes, &mut pooled);
        let want: Vec<[f64; 2]> = obs.iter().map(|o| model.residual(o)).collect();
        assert_eq!(bits(&pooled), bits(&want), "pool");
        assert!(penalties > 100, "{penalties} misses: the test must reach the scalar path");
        assert!(nonzero > 1500, "{nonzero} real residuals");
    }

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
