//! `suncal ekf`'s arguments and their checks.

use crate::ekf::dynamics::Vec3;
use crate::ekf::frames::FrameSigma;
use crate::ekf::observe::RelModel;
use crate::ekf::study::{FilterSettings, Scenario, DEFAULT_Q_W, DEFAULT_SUN_ZETA_DEG};
use crate::engine::Backend;
use crate::estimate::Algorithm;
use crate::sensor::geometry::sun_from_angles;
use anyhow::{bail, Result};
use std::path::PathBuf;

/// Rate sensing with an EKF (thesis chapter 5): one case, or the four-case study.
// The fields' docs are `--help` text, plain and not markdown: a `[deg]` there is a unit.
#[allow(rustdoc::broken_intra_doc_links)]
#[derive(clap::Args, Debug, Clone)]
pub struct EkfArgs {
    /// Sensor model: `generic` (sigma 0.07 deg, no bias), `ss411` (built-in bias map, sigma
    /// 0.005 deg), a bias-map CSV (s0x,s0y,s0z or zeta_deg,azimuth_deg, and ex,ey,ez), or a
    /// sensor TOML taken as the truth against the embedded nominal SS-411. With --cases, a file
    /// replaces the built-in SS-411 model.
    #[arg(long)]
    pub sensor: Option<String>,
    /// With a sensor TOML as --sensor (the truth): the sensor model the estimator inverts, e.g.
    /// a calibration result. Default: the embedded SS-411.
    #[arg(long)]
    pub nominal: Option<String>,
    /// Add the relative observation Δs_n × Δs_{n-1} to the sun-vector observation.
    #[arg(long)]
    pub relative: bool,
    /// Measurement interval [s].
    #[arg(long, default_value_t = 0.1, allow_negative_numbers = true)]
    pub dt: f64,
    /// Simulated time [s].
    #[arg(long, default_value_t = 200.0, allow_negative_numbers = true)]
    pub duration: f64,
    /// Monte Carlo runs (seeds) per case.
    #[arg(long, default_value_t = 50)]
    pub runs: usize,
    /// Base seed; run i uses a seed derived from it, so results are reproducible.
    #[arg(long)]
    pub seed: u64,
    /// Output directory (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Run the four-case study (generic and SS-411, each with and without --relative) and the
    /// sensitivity sweep.
    #[arg(long)]
    pub cases: bool,
    /// Statistics use samples from this time on [s] (§5.4.1: 60 s).
    #[arg(long, default_value_t = 60.0, allow_negative_numbers = true)]
    pub settle: f64,
    /// Override the sensor's noise sigma [deg] (single case only).
    #[arg(long = "sigma-deg", allow_negative_numbers = true)]
    pub sigma_deg: Option<f64>,
    /// Filter process noise on the rates, Q_C [rad^2 s^-3].
    #[arg(long, default_value_t = DEFAULT_Q_W, allow_negative_numbers = true)]
    pub q: f64,
    /// White random angular acceleration in the truth [rad^2 s^-3] (0: torque free, §5.2.2).
    #[arg(long = "truth-q", default_value_t = 0.0, allow_negative_numbers = true)]
    pub truth_q: f64,
    /// The filter assumes this multiple of the sensor's noise sigma (R mismatch).
    #[arg(long = "r-scale", default_value_t = 1.0, allow_negative_numbers = true)]
    pub r_scale: f64,
    /// How the filter predicts the relative observation.
    #[arg(long = "rel-model", value_enum, default_value_t = RelModel::Exact)]
    pub rel_model: RelModel,
    /// Keep the noise correlation between the relative and sun-vector parts of one update
    /// (both use the current measurement). Off by default: see docs/ekf.md.
    #[arg(long = "cross-cov")]
    pub cross_cov: bool,
    /// Initial sun direction: degrees off the boresight (in the x–z plane).
    #[arg(long = "sun-zeta-deg", default_value_t = DEFAULT_SUN_ZETA_DEG, allow_negative_numbers = true)]
    pub sun_zeta_deg: f64,
    /// Scale the SS-411 model's bias map (0: noise only).
    #[arg(long = "bias-scale", default_value_t = 1.0, allow_negative_numbers = true)]
    pub bias_scale: f64,
    /// Runs per case in the sensitivity sweep (--cases only).
    #[arg(long = "sweep-runs", default_value_t = 16)]
    pub sweep_runs: usize,
    /// Skip the sensitivity sweep (--cases only).
    #[arg(long = "no-sweep")]
    pub no_sweep: bool,
    /// Feed the filter sun vectors estimated from noisy frames rendered along the trajectory by
    /// the true sensor (`--sensor ss411`: the built-in mismatch's truth; or a sensor TOML),
    /// estimated with `--nominal` (default: the embedded SS-411); the geometry-fed filter runs on
    /// the same truths beside it. The filter's sigma comes from a repeatability test on the
    /// frames unless --sigma-deg is given.
    #[arg(long)]
    pub frames: bool,
    /// Which characterised sigma the filters of --frames assume: image-to-image noise, or the
    /// total error against truth.
    #[arg(long = "frame-sigma", value_enum, default_value = "repeatability")]
    pub frame_sigma: FrameSigma,
    /// Estimator of --frames.
    #[arg(long, value_enum, default_value = "nlsq")]
    pub algorithm: Algorithm,
    /// Engine of --frames (rendering, NLSQ and profile fits).
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: Backend,
}

/// Check every number and build the scenario and filter settings.
pub fn setup(args: &EkfArgs) -> Result<(Scenario, FilterSettings)> {
    let finite_pos = |v: f64| v.is_finite() && v > 0.0;
    if args.runs == 0 {
        bail!("--runs must be at least 1");
    }
    if !finite_pos(args.dt) {
        bail!("--dt must be a finite time > 0 s, got {}", args.dt);
    }
    if !finite_pos(args.duration) || args.duration < 3.0 * args.dt {
        bail!("--duration must be finite and at least 3 dt = {} s, got {}", 3.0 * args.dt, args.duration);
    }
    if !(args.settle.is_finite() && args.settle >= 0.0 && args.settle < args.duration) {
        bail!("--settle must be in [0, duration) s, got {}", args.settle);
    }
    if !(args.q.is_finite() && args.q >= 0.0 && args.truth_q.is_finite() && args.truth_q >= 0.0) {
        bail!("--q and --truth-q must be finite and >= 0");
    }
    if !finite_pos(args.r_scale) {
        bail!("--r-scale must be finite and > 0, got {}", args.r_scale);
    }
    if !(args.sun_zeta_deg.is_finite() && (0.0..90.0).contains(&args.sun_zeta_deg)) {
        bail!("--sun-zeta-deg must be in [0, 90), got {}", args.sun_zeta_deg);
    }
    if let Some(d) = args.sigma_deg.filter(|d| !(d.is_finite() && *d >= 0.0)) {
        bail!("--sigma-deg must be a finite angle >= 0, got {d}");
    }
    if !args.bias_scale.is_finite() {
        bail!("--bias-scale must be finite, got {}", args.bias_scale);
    }
    // Bounds on the work: steps per run and runs × steps (about a microsecond a filter step).
    let steps = args.duration / args.dt;
    if steps > 1e7 {
        bail!("--duration / --dt is {steps:.3e} steps a run; at most 1e7");
    }
    if args.runs > 100_000 || args.runs as f64 * steps > 2e8 {
        bail!("--runs {} x {steps:.3e} steps is beyond 2e8 filter steps (at most 100000 runs)", args.runs);
    }
    if args.q > 1.0 || args.truth_q > 1.0 {
        bail!(
            "--q and --truth-q are rate process noise [rad^2/s^3]; beyond 1 is no spacecraft (got {}, {})",
            args.q,
            args.truth_q
        );
    }
    if args.frames && args.cases {
        bail!("--frames runs one case beside its geometry-fed twin; drop --cases");
    }
    if args.frames && args.bias_scale != 1.0 {
        bail!("--bias-scale scales a bias map; with --frames the frames carry their own bias");
    }
    if args.cases && !args.no_sweep && args.sweep_runs == 0 {
        bail!("--sweep-runs must be at least 1 (or pass --no-sweep)");
    }
    let s = sun_from_angles(args.sun_zeta_deg.to_radians(), 0.0);
    let scn = Scenario {
        dt: args.dt,
        duration: args.duration,
        settle: args.settle,
        truth_q: args.truth_q,
        sun0: Vec3::new(s[0], s[1], s[2]),
        ..Scenario::default()
    };
    let fs =
        FilterSettings { q_w: args.q, r_scale: args.r_scale, rel_model: args.rel_model, cross_cov: args.cross_cov };
    Ok((scn, fs))
}
