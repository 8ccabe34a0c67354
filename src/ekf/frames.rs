//! The EKF fed by frames (beyond the thesis' geometry-fed study): along each simulated
//! trajectory every sample is rendered as a noisy frame by the *true* sensor, estimated with the
//! sensor file the estimator *believes* (nominal, calibrated, or the truth itself), and the
//! estimated sun vector is the filter's measurement. Frames that fail (peaks off the array, in
//! the gap, ambiguous) give no measurement, exactly as in flight.
//!
//! The geometry-fed filter runs on the same truths in the same call (common random numbers): its
//! measurements are the true direction moved by the mismatch map of the same two sensor files
//! ([`BiasMap::from_mismatch`](super::sensors::BiasMap::from_mismatch)) plus isotropic noise of
//! the same sigma. What separates the two is what only frames contain: the estimator's own bias
//! on the renderer's peaks, the shape of the detector noise after estimation, and failures.
//!
//! ## The filter's R
//! Both filters assume a sigma measured on the frame sensor as a lab would ([`FrameSensor::characterise`]):
//! pairs of frames of the same direction along the trajectory, with independent detector noise.
//! - *Repeatability* (default; no truth involved): with the eq 5.35 model the angle `δ` between two
//!   independent readings of one direction has `E[δ²] = 2σ²` (each tangent axis carries `σ²/2` per
//!   reading), so `σ = sqrt(mean δ² / 2)` ([`sigma_from_pairs`]). Blind to errors that repeat.
//! - *Accuracy*: the readings against the true directions, `σ = sqrt(mean angle²)`
//!   ([`sigma_against_truth`]): noise and fixed errors together, as if all were white.
//!
//! `--sigma-deg` overrides both.

use super::dynamics::{sun, Vec3};
use super::sensors::{BiasMap, SensorModel, MAP_SPACING_DEG};
use super::study::{aggregate, run_filter, run_seed, simulate_truth, FilterSettings, McStats, Scenario, Step, Truth};
use super::EkfError;
use crate::engine::Engine;
use crate::estimate::{estimate_frames, Algorithm, EstimateOptions, Status};
use crate::render::run::{RenderError, Renderer, CHUNK};
use crate::render::RenderOptions;
use crate::sensor::geometry::angle_between;
use crate::Sensor;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::Serialize;
use std::sync::Arc;
use thiserror::Error;

/// Why a frame-fed study could not run.
#[derive(Debug, Error)]
pub enum FrameFeedError {
    /// Rendering failed (GPU path).
    #[error(transparent)]
    Render(#[from] RenderError),
    /// Estimation failed (GPU path).
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    /// Every run of a filter failed.
    #[error(transparent)]
    Filter(#[from] EkfError),
    /// Bad input (the message names it).
    #[error("{0}")]
    Invalid(String),
}

type Result<T> = std::result::Result<T, FrameFeedError>;

/// Directions (each read twice) of the characterisation.
pub const REPEAT_PAIRS: usize = 256;

/// A sun sensor simulated through its frames.
pub struct FrameSensor {
    /// Renders with the true sensor (detector noise on).
    renderer: Renderer,
    /// The sensor file the estimator inverts.
    pub believed: Sensor,
    pub algorithm: Algorithm,
}

/// A frame sensor's measurements of a batch of directions.
#[derive(Debug, Clone, PartialEq)]
pub struct Readings {
    /// The estimated sun vector (sensor frame = body frame), `None` where the frame failed.
    pub z: Vec<Option<Vec3>>,
    /// Failed frames by status word.
    pub failures: Vec<(Status, usize)>,
}

impl FrameSensor {
    /// Frames of `truth` rendered with detector-noise seed `seed`, estimated by `algorithm`
    /// with `believed`.
    pub fn new(truth: &Sensor, believed: &Sensor, algorithm: Algorithm, seed: u64) -> Result<FrameSensor> {
        if truth.pixels != believed.pixels {
            return Err(FrameFeedError::Invalid(format!(
                "the estimator's sensor has {} pixels, the true sensor {}: its frames cannot be estimated with it",
                believed.pixels, truth.pixels
            )));
        }
        let renderer = Renderer::new(truth, RenderOptions::default(), seed);
        Ok(FrameSensor { renderer, believed: believed.clone(), algorithm })
    }

    /// The true sensor.
    pub fn truth(&self) -> &Sensor {
        &self.renderer.sensor
    }

    /// Render frames `first_id ..` of the directions `suns` (unit, sensor frame) and estimate
    /// them, a chunk at a time.
    pub fn read(&self, engine: &Engine, first_id: u32, suns: &[Vec3]) -> Result<Readings> {
        let px = self.believed.pixels as usize;
        let opts = EstimateOptions::new(&self.believed, self.algorithm);
        let mut out = Readings { z: Vec::with_capacity(suns.len()), failures: Vec::new() };
        for (c, chunk) in suns.chunks(CHUNK).enumerate() {
            let s: Vec<[f64; 3]> = chunk.iter().map(|v| [v.x, v.y, v.z]).collect();
            let frames = self.renderer.render(engine, first_id + (c * CHUNK) as u32, &s)?;
            let counts: Vec<f32> = frames.counts.iter().map(|&n| n as f32).collect();
            debug_assert_eq!(counts.len(), chunk.len() * px);
            for e in estimate_frames(&self.believed, &counts, &opts, engine)? {
                match (e.status, e.s0) {
                    (Status::Ok, Some(s)) => out.z.push(Some(Vec3::new(s[0], s[1], s[2]))),
                    (st, _) => {
                        out.z.push(None);
                        match out.failures.iter_mut().find(|f| f.0 == st) {
                            Some(f) => f.1 += 1,
                            None => out.failures.push((st, 1)),
                        }
                    }
                }
            }
        }
        Ok(out)
    }

    /// The lab characterisation: each direction of `dirs` read twice (frames `first_id ..`,
    /// fresh noise). Repeatability from the pairs (no truth needed), accuracy from the readings
    /// against the directions (a calibration rig's truth).
    pub fn characterise(&self, engine: &Engine, dirs: &[Vec3], first_id: u32) -> Result<FrameNoise> {
        let doubled: Vec<Vec3> = dirs.iter().flat_map(|d| [*d, *d]).collect();
        let r = self.read(engine, first_id, &doubled)?;
        let pairs: Vec<(Vec3, Vec3)> = r.z.chunks(2).filter_map(|p| p[0].zip(p[1])).collect();
        if pairs.len() < 8 {
            return Err(FrameFeedError::Invalid(format!(
                "the characterisation got {} usable frame pairs of {}: the sensor cannot read this trajectory",
                pairs.len(),
                dirs.len()
            )));
        }
        let against: Vec<(Vec3, Vec3)> = r.z.iter().zip(&doubled).filter_map(|(z, d)| z.map(|z| (z, *d))).collect();
        Ok(FrameNoise {
            repeatability: sigma_from_pairs(&pairs),
            accuracy: sigma_against_truth(&against),
            pairs: pairs.len(),
        })
    }

    /// The geometry-fed counterpart: the mismatch map of the true and believed sensor files
    /// and isotropic noise `sigma` \[rad\].
    pub fn geometry_model(&self, sigma: f64) -> SensorModel {
        let map = BiasMap::from_mismatch(self.truth(), &self.believed, MAP_SPACING_DEG.to_radians());
        let source = "the frame sensor's two files (truth vs the estimator's)".to_string();
        SensorModel::Biased { sigma, map: Arc::new(map), source }
    }
}

/// The frame sensor's noise as a lab measures it, in eq 5.35's sigma \[rad\].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FrameNoise {
    /// Image-to-image noise: blind to every error that repeats at one direction (the
    /// estimator's bias on these peaks, the fixed pattern, a wrong sensor file).
    pub repeatability: f64,
    /// Readings against the truth: noise and every fixed error together.
    pub accuracy: f64,
    /// Pairs used.
    pub pairs: usize,
}

/// Which of [`FrameNoise`]'s sigmas the filters assume.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FrameSigma {
    /// Image-to-image noise (the thesis' SS-411 treatment: the bias is left to the map).
    Repeatability,
    /// Total error against truth (fixed errors treated as if they were white).
    Accuracy,
}

impl FrameNoise {
    /// The sigma of `which`.
    pub fn sigma(&self, which: FrameSigma) -> f64 {
        match which {
            FrameSigma::Repeatability => self.repeatability,
            FrameSigma::Accuracy => self.accuracy,
        }
    }
}

/// Eq 5.35's sigma from pairs of independent readings of one direction each:
/// `sqrt(mean angle² / 2)` (module docs).
pub fn sigma_from_pairs(pairs: &[(Vec3, Vec3)]) -> f64 {
    let a2: f64 = pairs.iter().map(|(a, b)| angle_between([a.x, a.y, a.z], [b.x, b.y, b.z]).powi(2)).sum();
    (a2 / (2.0 * pairs.len().max(1) as f64)).sqrt()
}

/// Eq 5.35's sigma from readings against their true directions: `sqrt(mean angle²)`.
pub fn sigma_against_truth(readings: &[(Vec3, Vec3)]) -> f64 {
    let a2: f64 = readings.iter().map(|(z, s)| angle_between([z.x, z.y, z.z], [s.x, s.y, s.z]).powi(2)).sum();
    (a2 / readings.len().max(1) as f64).sqrt()
}

/// Measurement errors of one feed over all runs: angles between reading and truth.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct ReadingStats {
    /// Samples with a reading, and without (failed frames or out of view).
    pub count: usize,
    pub missing: usize,
    /// Mean, rms and largest angle \[rad\].
    pub mean: f64,
    pub rms: f64,
    pub max: f64,
}

impl ReadingStats {
    fn add(&mut self, truth: &Truth) {
        for (x, z) in truth.x.iter().zip(&truth.z) {
            let Some(z) = z else {
                self.missing += 1;
                continue;
            };
            let s = sun(x);
            let a = angle_between([z.x, z.y, z.z], [s.x, s.y, s.z]);
            self.count += 1;
            self.mean += a;
            self.rms += a * a;
            self.max = self.max.max(a);
        }
    }
    fn finish(mut self) -> ReadingStats {
        let n = self.count.max(1) as f64;
        self.mean /= n;
        self.rms = (self.rms / n).sqrt();
        self
    }
}

/// The frame-fed study: Monte Carlo statistics per mode for both feeds, their measurement
/// errors, and the frames' failures.
#[derive(Debug, Clone)]
pub struct FrameFed {
    pub geometry: Vec<McStats>,
    pub frames: Vec<McStats>,
    pub readings_geometry: ReadingStats,
    pub readings_frames: ReadingStats,
    pub failures: Vec<(Status, usize)>,
    /// Frames rendered along the trajectories.
    pub frames_rendered: usize,
}

/// `runs` truths simulated with the geometry-fed model `geometry`; each is filtered once per
/// mode with its geometric measurements and once with readings of `sensor`'s frames along the
/// same trajectory (frame ids `run × samples + k`; the characterisation uses ids above them).
/// Both filters assume `geometry.sigma()`. `tick` after each run.
#[allow(clippy::too_many_arguments)]
pub fn monte_carlo_frames(
    scn: &Scenario,
    geometry: &SensorModel,
    sensor: &FrameSensor,
    engine: &Engine,
    fs: &FilterSettings,
    modes: &[bool],
    runs: usize,
    seed: u64,
    tick: &dyn Fn(),
) -> Result<FrameFed> {
    let n = scn.samples();
    let ids = runs.checked_mul(n).filter(|&t| t < (u32::MAX / 2) as usize).ok_or_else(|| {
        FrameFeedError::Invalid(format!("--runs {runs} x {n} samples is more frames than the frame ids allow"))
    })?;
    let (mut geo_runs, mut frame_runs) = (Vec::with_capacity(runs), Vec::with_capacity(runs));
    let (mut rg, mut rf) = (ReadingStats::default(), ReadingStats::default());
    let mut failures: Vec<(Status, usize)> = Vec::new();
    for i in 0..runs {
        let mut rng = StdRng::seed_from_u64(run_seed(seed, i));
        let truth = simulate_truth(scn, geometry, &mut rng);
        let suns: Vec<Vec3> = truth.x.iter().map(|x| sun(x).normalize()).collect();
        let r = sensor.read(engine, (i * n) as u32, &suns)?;
        for (st, c) in r.failures {
            match failures.iter_mut().find(|f| f.0 == st) {
                Some(f) => f.1 += c,
                None => failures.push((st, c)),
            }
        }
        let framed = Truth { x: truth.x.clone(), z: r.z, w_est0: truth.w_est0 };
        rg.add(&truth);
        rf.add(&framed);
        let filt = |t: &Truth| -> Vec<std::result::Result<Vec<Step>, EkfError>> {
            modes.iter().map(|&rel| run_filter(scn, geometry.sigma(), fs, rel, t)).collect()
        };
        geo_runs.push(filt(&truth));
        frame_runs.push(filt(&framed));
        tick();
    }
    let agg = |all: &[Vec<std::result::Result<Vec<Step>, EkfError>>]| -> Result<Vec<McStats>> {
        (0..modes.len()).map(|m| Ok(aggregate(scn, all.iter().map(|r| &r[m]))?)).collect()
    };
    Ok(FrameFed {
        geometry: agg(&geo_runs)?,
        frames: agg(&frame_runs)?,
        readings_geometry: rg.finish(),
        readings_frames: rf.finish(),
        failures,
        frames_rendered: ids,
    })
}

/// Directions for the characterisation: `count` samples spread along the first run's truth
/// trajectory (what the filter will see).
pub fn repeat_directions(scn: &Scenario, geometry: &SensorModel, seed: u64, count: usize) -> Vec<Vec3> {
    let mut rng = StdRng::seed_from_u64(run_seed(seed, 0));
    let truth = simulate_truth(scn, geometry, &mut rng);
    let n = truth.x.len();
    (0..count.min(n)).map(|j| sun(&truth.x[j * n / count.min(n)]).normalize()).collect()
}
