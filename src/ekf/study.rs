//! The simulation study of §5.4–5.5: truth trajectories, filter runs, Monte Carlo over seeds,
//! the four cases (generic / SS-411 × sun vector / sun vector + relative), NEES/NIS
//! consistency and sensitivity sweeps.
//!
//! Every run draws its randomness from its own seed, and the vector-only and relative filters
//! of one sensor run on the *same* truth and measurements (common random numbers), so their
//! difference is measured run by run.

use super::dynamics::{propagate, rates, state, steps_for, sun, RigidBody, State, Vec3};
use super::filter::{Ekf, FilterConfig};
use super::observe::{measured_relative, stacked_observation, sun_observation, RelModel, RelSetup};
use super::sensors::SensorModel;
use super::EkfError;
use crate::sensor::geometry::{angle_between, sun_from_angles};
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::Serialize;
use statrs::distribution::{ChiSquared, ContinuousCDF};

/// The thesis' mean error magnitudes after settling (§5.4.1, 5.4.2, 5.5.1, 5.5.2).
pub const THESIS: ThesisValues =
    ThesisValues { generic_vector: 1.2e-3, generic_relative: 3.2e-3, ss411_vector: 7.99e-6, ss411_relative: 7.70e-6 };

/// The four printed results.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ThesisValues {
    pub generic_vector: f64,
    pub generic_relative: f64,
    pub ss411_vector: f64,
    pub ss411_relative: f64,
}

/// The simulated world: body, initial motion, sun, timing and truth disturbances.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scenario {
    /// The body (the filter uses the same model).
    pub body: RigidBody,
    /// Initial body rates [rad/s].
    pub w0: Vec3,
    /// Initial body-frame sun direction (unit).
    pub sun0: Vec3,
    /// Measurement interval \[s\].
    pub dt: f64,
    /// Simulated time \[s\].
    pub duration: f64,
    /// Statistics use samples at `t >= settle` \[s\].
    pub settle: f64,
    /// Spectral density of a white random angular acceleration in the truth, per axis
    /// [rad² s⁻³] (held constant over each measurement interval). 0: torque free.
    pub truth_q: f64,
    /// Initial rate error, per axis standard deviation [rad/s] (§5.2.5: 0.001 deg/s).
    pub sigma_w0: f64,
    /// Largest rotation per RK4 step of the filter \[rad\]; the truth uses a quarter of it.
    pub max_turn: f64,
}

/// Default sun direction: 30° off the boresight, in the x–z plane.
pub const DEFAULT_SUN_ZETA_DEG: f64 = 30.0;

impl Default for Scenario {
    /// §5.2.5: I = [10.1, 10.1, 19.8] kg m², w0 = [0.0471, -0.0337, 0.7105] rad/s, rate error
    /// 0.001 deg/s; dt = 0.1 s, 200 s, settle 60 s (§5.4.1), torque-free truth.
    fn default() -> Self {
        let s = sun_from_angles(DEFAULT_SUN_ZETA_DEG.to_radians(), 0.0);
        Scenario {
            body: RigidBody::thesis(),
            w0: Vec3::new(0.0471, -0.0337, 0.7105),
            sun0: Vec3::new(s[0], s[1], s[2]),
            dt: 0.1,
            duration: 200.0,
            settle: 60.0,
            truth_q: 0.0,
            sigma_w0: 0.001f64.to_radians(),
            max_turn: 0.01,
        }
    }
}

impl Scenario {
    /// Number of samples, `t_k = k dt` for `k = 0..samples()`.
    pub fn samples(&self) -> usize {
        (self.duration / self.dt).round() as usize + 1
    }
    /// First sample index counted in the statistics.
    pub fn settle_index(&self) -> usize {
        (self.settle / self.dt).ceil() as usize
    }
}

/// The filter's tuning.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FilterSettings {
    /// Q_C on the rates [rad² s⁻³] (see [`FilterConfig::q_w`]).
    pub q_w: f64,
    /// The filter assumes `r_scale` times the sensor's true noise sigma.
    pub r_scale: f64,
    /// How the relative observation is predicted.
    pub rel_model: RelModel,
    /// Keep the correlation between the relative and the sun-vector parts of one update.
    /// Off by default: with only this one correlation modelled (and the ones with earlier
    /// updates not), the filter is less consistent than with none (docs/ekf.md).
    pub cross_cov: bool,
}

impl Default for FilterSettings {
    fn default() -> Self {
        FilterSettings { q_w: DEFAULT_Q_W, r_scale: 1.0, rel_model: RelModel::Exact, cross_cov: false }
    }
}

/// Default filter process noise on the rates [rad² s⁻³]: a white angular acceleration of
/// 1e-7 rad s⁻² /√Hz, i.e. a rate random walk of 1e-5 rad/s after 100 s — the size of the
/// initial rate error, so the filter keeps listening without tracking the noise.
pub const DEFAULT_Q_W: f64 = 1e-14;

/// One true trajectory with its measurements.
#[derive(Debug, Clone)]
pub struct Truth {
    /// True state at `t_k = k dt`.
    pub x: Vec<State>,
    /// The sensor's measurement at each sample (`None`: sun out of view).
    pub z: Vec<Option<Vec3>>,
    /// The filter's initial rate estimate (true rate plus the §5.2.5 error).
    pub w_est0: Vec3,
}

/// Simulate the truth: RK4 with a step a quarter of the filter's, the random acceleration (if
/// any) held over each interval, one measurement per sample.
pub fn simulate_truth(scn: &Scenario, sensor: &SensorModel, rng: &mut StdRng) -> Truth {
    let n = scn.samples();
    let gauss = |rng: &mut StdRng| -> f64 { StandardNormal.sample(rng) };
    let w_est0 = scn.w0 + Vec3::new(gauss(rng), gauss(rng), gauss(rng)) * scn.sigma_w0;
    let mut x = state(&scn.w0, &scn.sun0.normalize());
    let (mut xs, mut zs) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let accel_sd = (scn.truth_q / scn.dt).sqrt();
    for _ in 0..n {
        xs.push(x);
        zs.push(sensor.measure(&sun(&x), rng));
        let a = Vec3::new(gauss(rng), gauss(rng), gauss(rng)) * accel_sd;
        let torque = scn.body.inertia.component_mul(&a);
        let steps = steps_for(&rates(&x), scn.dt, scn.max_turn / 4.0);
        x = propagate(&scn.body, &x, &torque, scn.dt, steps);
        let s = sun(&x).normalize();
        x.fixed_rows_mut::<3>(3).copy_from(&s);
    }
    Truth { x: xs, z: zs, w_est0 }
}

/// One filter sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// Sample index.
    pub k: usize,
    /// True state.
    pub truth: State,
    /// Posterior estimate.
    pub est: State,
    /// Error vector magnitude `|ŝ - s|` (the thesis' metric).
    pub err: f64,
    /// Angle between ŝ and s \[rad\] (`atan2` form).
    pub angle: f64,
    /// `|ŵ - w|` [rad/s].
    pub rate_err: f64,
    /// NEES (5 degrees of freedom).
    pub nees: f64,
    /// NIS of this sample's update and its degrees of freedom (`None`: no update).
    pub nis: Option<(f64, usize)>,
    /// Measured and predicted relative observation (relative runs, when formed).
    pub rel: Option<(Vec3, Vec3)>,
}

/// The filter configuration for a scenario, sensor and tuning.
pub fn filter_config(scn: &Scenario, sensor_sigma: f64, fs: &FilterSettings) -> FilterConfig {
    FilterConfig {
        body: scn.body,
        dt: scn.dt,
        max_turn: scn.max_turn,
        q_w: fs.q_w,
        q_s: 0.0,
        sigma: sensor_sigma * fs.r_scale,
    }
}

/// Run the filter over one truth. With `relative`, every sample that has the two previous
/// measurements uses the stacked observation (eq 5.45), else the sun vector alone (eq 5.44).
pub fn run_filter(
    scn: &Scenario,
    sensor_sigma: f64,
    fs: &FilterSettings,
    relative: bool,
    truth: &Truth,
) -> Result<Vec<Step>, EkfError> {
    let k0 = truth.z.iter().position(Option::is_some).ok_or(EkfError::NoMeasurement)?;
    let cfg = filter_config(scn, sensor_sigma, fs);
    let rs =
        RelSetup { model: fs.rel_model, body: cfg.body, dt: cfg.dt, max_turn: cfg.max_turn, cross_cov: fs.cross_cov };
    let mut f = Ekf::new(cfg, &truth.w_est0, &truth.z[k0].expect("found above"), scn.sigma_w0);
    let mut out = Vec::with_capacity(truth.x.len() - k0);
    out.push(record(&f, k0, &truth.x[k0], None, None)?);
    for k in k0 + 1..truth.x.len() {
        f.predict();
        let (mut nis, mut rel) = (None, None);
        if let Some(z) = truth.z[k] {
            let hist = if relative && k >= k0 + 2 { truth.z[k - 2].zip(truth.z[k - 1]) } else { None };
            if let Some((z2, z1)) = hist {
                let zs = [z2, z1, z];
                let (obs, pred) = stacked_observation(&rs, &f.x, &zs, cfg.sigma);
                rel = Some((measured_relative(&zs), pred.h));
                nis = Some((f.update(&obs)?, 5));
            } else {
                nis = Some((f.update(&sun_observation(&f.x, &z, cfg.sigma))?, 2));
            }
        }
        out.push(record(&f, k, &truth.x[k], nis, rel)?);
    }
    Ok(out)
}

fn record(
    f: &Ekf,
    k: usize,
    truth: &State,
    nis: Option<(f64, usize)>,
    rel: Option<(Vec3, Vec3)>,
) -> Result<Step, EkfError> {
    let (s, se) = (sun(truth), sun(&f.x));
    Ok(Step {
        k,
        truth: *truth,
        est: f.x,
        err: (se - s).norm(),
        angle: angle_between([se.x, se.y, se.z], [s.x, s.y, s.z]),
        rate_err: (rates(&f.x) - rates(truth)).norm(),
        nees: f.nees(truth)?,
        nis,
        rel,
    })
}

/// Monte Carlo statistics of one case.
#[derive(Debug, Clone)]
pub struct McStats {
    /// Successful runs: `(run index, mean err after settling, mean rate error after settling)`.
    pub runs: Vec<(usize, f64, f64)>,
    /// Runs whose filter failed.
    pub diverged: usize,
    /// Per sample: the mean over runs of err, NEES and NIS (NaN where no run has a value).
    pub err_mean: Vec<f64>,
    pub rate_err_mean: Vec<f64>,
    pub nees_mean: Vec<f64>,
    pub nis_mean: Vec<f64>,
    /// Per sample: runs contributing to NEES / NIS, and the NIS degrees of freedom.
    pub nees_count: Vec<usize>,
    pub nis_count: Vec<usize>,
    pub nis_dof: Vec<usize>,
    /// The first successful run's samples (for per-step CSV and plots).
    pub trace: Vec<Step>,
}

/// The seed of run `i`.
pub fn run_seed(seed: u64, i: usize) -> u64 {
    seed ^ (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// Monte Carlo: `runs` truths of `sensor`, each filtered once per entry of `modes`
/// (`false`: sun vector only, `true`: with the relative observation). `tick` is called after
/// each run (progress). Errors only if every run of a mode failed.
pub fn monte_carlo(
    scn: &Scenario,
    sensor: &SensorModel,
    fs: &FilterSettings,
    modes: &[bool],
    runs: usize,
    seed: u64,
    tick: &(dyn Fn() + Sync),
) -> Result<Vec<McStats>, EkfError> {
    let results: Vec<Vec<Result<Vec<Step>, EkfError>>> = (0..runs)
        .into_par_iter()
        .map(|i| {
            let mut rng = StdRng::seed_from_u64(run_seed(seed, i));
            let truth = simulate_truth(scn, sensor, &mut rng);
            let r = modes.iter().map(|&rel| run_filter(scn, sensor.sigma(), fs, rel, &truth)).collect();
            tick();
            r
        })
        .collect();
    (0..modes.len()).map(|m| aggregate(scn, results.iter().map(|r| &r[m]))).collect()
}

pub(super) fn aggregate<'a>(
    scn: &Scenario,
    runs: impl Iterator<Item = &'a Result<Vec<Step>, EkfError>>,
) -> Result<McStats, EkfError> {
    let n = scn.samples();
    let ks = scn.settle_index();
    let mut st = McStats {
        runs: Vec::new(),
        diverged: 0,
        err_mean: vec![0.0; n],
        rate_err_mean: vec![0.0; n],
        nees_mean: vec![0.0; n],
        nis_mean: vec![0.0; n],
        nees_count: vec![0; n],
        nis_count: vec![0; n],
        nis_dof: vec![0; n],
        trace: Vec::new(),
    };
    let mut last_err = None;
    for (i, r) in runs.enumerate() {
        let steps = match r {
            Ok(s) => s,
            Err(e) => {
                st.diverged += 1;
                last_err = Some(*e);
                continue;
            }
        };
        let after: Vec<&Step> = steps.iter().filter(|s| s.k >= ks).collect();
        let m = |f: fn(&Step) -> f64| after.iter().map(|s| f(s)).sum::<f64>() / after.len().max(1) as f64;
        st.runs.push((i, m(|s| s.err), m(|s| s.rate_err)));
        for s in steps {
            st.err_mean[s.k] += s.err;
            st.rate_err_mean[s.k] += s.rate_err;
            st.nees_mean[s.k] += s.nees;
            st.nees_count[s.k] += 1;
            if let Some((v, dof)) = s.nis {
                st.nis_mean[s.k] += v;
                st.nis_count[s.k] += 1;
                st.nis_dof[s.k] = dof;
            }
        }
        if st.trace.is_empty() {
            st.trace = steps.clone();
        }
    }
    if st.runs.is_empty() {
        return Err(last_err.unwrap_or(EkfError::NoMeasurement));
    }
    for k in 0..n {
        let c = st.nees_count[k] as f64;
        for v in [&mut st.err_mean[k], &mut st.rate_err_mean[k], &mut st.nees_mean[k]] {
            *v = if c > 0.0 { *v / c } else { f64::NAN };
        }
        let c = st.nis_count[k] as f64;
        st.nis_mean[k] = if c > 0.0 { st.nis_mean[k] / c } else { f64::NAN };
    }
    Ok(st)
}

/// Two-sided 95% bounds of the mean of `runs` independent χ²(dof) values:
/// `χ²⁻¹(0.025; runs·dof) / runs` and `χ²⁻¹(0.975; runs·dof) / runs`.
pub fn chi2_mean_bounds(dof: usize, runs: usize) -> [f64; 2] {
    let n = (dof * runs).max(1) as f64;
    let c = ChiSquared::new(n).expect("positive degrees of freedom");
    [c.inverse_cdf(0.025) / runs as f64, c.inverse_cdf(0.975) / runs as f64]
}

/// Summary of one case, as written to `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct CaseSummary {
    /// Mean over runs of each run's mean error vector magnitude after settling.
    pub mean_error: f64,
    /// Standard deviation of the per-run means (the run-to-run spread).
    pub std: f64,
    /// Standard error of `mean_error` (`std / sqrt(runs)`).
    pub sem: f64,
    /// The same for the rate error `|ŵ - w|` [rad/s].
    pub mean_rate_error: f64,
    /// Successful and failed runs.
    pub runs: usize,
    pub diverged: usize,
    /// Time mean (after settling) of the per-sample Monte Carlo mean NEES; 5 for a consistent filter.
    pub nees_mean: f64,
    pub nees_dof: usize,
    /// 95% bounds of a per-sample Monte Carlo mean, and the fraction of samples inside them.
    pub nees_bounds: [f64; 2],
    pub nees_in_bounds: f64,
    /// The same for NIS (2 degrees of freedom for the sun vector, 5 stacked).
    pub nis_mean: f64,
    pub nis_dof: usize,
    pub nis_bounds: [f64; 2],
    pub nis_in_bounds: f64,
    /// The thesis' value for this case, if it has one.
    pub thesis: Option<f64>,
}

/// Mean and sample standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (m, var.sqrt())
}

/// Summarise one case's Monte Carlo.
pub fn summarize(scn: &Scenario, st: &McStats, thesis: Option<f64>) -> CaseSummary {
    let ks = scn.settle_index();
    let errs: Vec<f64> = st.runs.iter().map(|r| r.1).collect();
    let (mean_error, std) = mean_std(&errs);
    let rate: Vec<f64> = st.runs.iter().map(|r| r.2).collect();
    let runs = st.runs.len();
    let nees_bounds = chi2_mean_bounds(5, runs);
    let (nees_mean, nees_in) = time_stats(&st.nees_mean[ks.min(st.nees_mean.len())..], nees_bounds);
    let nis_dof = st.nis_dof[ks.min(st.nis_dof.len())..].iter().copied().max().unwrap_or(2).max(1);
    let nis_bounds = chi2_mean_bounds(nis_dof, runs);
    let (nis_mean, nis_in) = time_stats(&st.nis_mean[ks.min(st.nis_mean.len())..], nis_bounds);
    CaseSummary {
        mean_error,
        std,
        sem: std / (runs as f64).sqrt(),
        mean_rate_error: mean_std(&rate).0,
        runs,
        diverged: st.diverged,
        nees_mean,
        nees_dof: 5,
        nees_bounds,
        nees_in_bounds: nees_in,
        nis_mean,
        nis_dof,
        nis_bounds,
        nis_in_bounds: nis_in,
        thesis,
    }
}

/// Mean of the finite values and the fraction inside `[lo, hi]`.
fn time_stats(v: &[f64], b: [f64; 2]) -> (f64, f64) {
    let f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if f.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let inside = f.iter().filter(|&&x| x >= b[0] && x <= b[1]).count();
    (f.iter().sum::<f64>() / f.len() as f64, inside as f64 / f.len() as f64)
}

/// Run-by-run difference `relative - vector` of the mean error (common random numbers):
/// `(mean, standard error)` over the runs where both filters succeeded.
pub fn paired_difference(vector: &McStats, relative: &McStats) -> (f64, f64) {
    let d: Vec<f64> =
        relative.runs.iter().filter_map(|&(i, e, _)| vector.runs.iter().find(|r| r.0 == i).map(|r| e - r.1)).collect();
    if d.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let (m, s) = mean_std(&d);
    (m, s / (d.len() as f64).sqrt())
}

/// The four cases: `[vector, relative]` for the generic sensor and for the SS-411 model.
pub struct FourCases {
    pub generic: Vec<McStats>,
    pub ss411: Vec<McStats>,
}

/// Run the four-case study with `runs` Monte Carlo runs per sensor.
pub fn four_cases(
    scn: &Scenario,
    fs: &FilterSettings,
    generic: &SensorModel,
    ss411: &SensorModel,
    runs: usize,
    seed: u64,
    tick: &(dyn Fn() + Sync),
) -> Result<FourCases, EkfError> {
    let generic = monte_carlo(scn, generic, fs, &[false, true], runs, seed, tick)?;
    let ss411 = monte_carlo(scn, ss411, fs, &[false, true], runs, seed, tick)?;
    Ok(FourCases { generic, ss411 })
}

/// One sensitivity-sweep variant: which setting changed, to what, and the scenario/tuning.
#[derive(Debug, Clone)]
pub struct Variant {
    pub parameter: &'static str,
    pub value: String,
    /// The value as a number for plotting (log10 for process noise), NaN if categorical.
    pub x: f64,
    pub scn: Scenario,
    pub fs: FilterSettings,
    /// Factor on the SS-411 model's bias map (1: as given, 0: noise only).
    pub bias_scale: f64,
}

/// The sweep around a base setup: dt, filter process noise, R mismatch, relative model,
/// cross-covariance, truth disturbance, sun angle and bias size, one at a time.
pub fn sweep_variants(base: &Scenario, fs: &FilterSettings) -> Vec<Variant> {
    let mut v = Vec::new();
    let mut push = |parameter, value: String, x, scn: Scenario, fs: FilterSettings| {
        v.push(Variant { parameter, value, x, scn, fs, bias_scale: 1.0 })
    };
    for dt in [0.05, 0.1, 0.2, 0.5] {
        push("dt", format!("{dt}"), dt, Scenario { dt, ..*base }, *fs);
    }
    for q in [0.0, 1e-16, 1e-14, 1e-12, 1e-10] {
        let x = if q > 0.0 { f64::log10(q) } else { -18.0 };
        push("q_w", format!("{q:e}"), x, *base, FilterSettings { q_w: q, ..*fs });
    }
    for r in [0.5, 2.0, 10.0] {
        push("r_scale", format!("{r}"), r, *base, FilterSettings { r_scale: r, ..*fs });
    }
    for m in [RelModel::Rate, RelModel::Thesis, RelModel::ThesisPrinted] {
        push("rel_model", m.name().into(), f64::NAN, *base, FilterSettings { rel_model: m, ..*fs });
    }
    push(
        "cross_cov",
        format!("{}", !fs.cross_cov),
        f64::NAN,
        *base,
        FilterSettings { cross_cov: !fs.cross_cov, ..*fs },
    );
    for tq in [1e-14, 1e-12] {
        push("truth_q", format!("{tq:e}"), f64::log10(tq), Scenario { truth_q: tq, ..*base }, *fs);
    }
    for z in [10.0f64, 50.0] {
        let s = sun_from_angles(z.to_radians(), 0.0);
        push("sun_zeta_deg", format!("{z}"), z, Scenario { sun0: Vec3::new(s[0], s[1], s[2]), ..*base }, *fs);
    }
    for b in [0.0, 0.1] {
        v.push(Variant { parameter: "bias_scale", value: format!("{b}"), x: b, scn: *base, fs: *fs, bias_scale: b });
    }
    // The thesis' form of h on a quiet, unbiased sensor (where its truncation error shows).
    v.push(Variant {
        parameter: "rel_model+bias_scale",
        value: "thesis+0".into(),
        x: f64::NAN,
        scn: *base,
        fs: FilterSettings { rel_model: RelModel::Thesis, ..*fs },
        bias_scale: 0.0,
    });
    v
}
