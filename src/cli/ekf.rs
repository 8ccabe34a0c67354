//! `suncal ekf`: one case or the four-case study, with per-step CSV, `summary.json` and PNG
//! plots (like thesis Figs 5.1–5.6) written atomically into `--out`.

use super::progress::Reporter;
use crate::ekf::dynamics::{rates, sun, Vec3};
use crate::ekf::frames::FrameSigma;
use crate::ekf::observe::RelModel;
use crate::ekf::sensors::{SensorModel, GENERIC_SIGMA_DEG, SS411_SIGMA_DEG};
use crate::ekf::study::{
    four_cases, monte_carlo, paired_difference, summarize, sweep_variants, CaseSummary, FilterSettings, McStats,
    Scenario, DEFAULT_Q_W, DEFAULT_SUN_ZETA_DEG, THESIS,
};
use crate::engine::Backend;
use crate::estimate::Algorithm;
use crate::io::{num, write_csv, AtomicFile};
use crate::plot::{line_plot, scatter_map};
use crate::progress::Progress;
use crate::sensor::geometry::{angle_between, sun_from_angles};
use anyhow::{bail, Context, Result};
use serde_json::{json, Value};
use std::io::Write;
use std::path::PathBuf;

/// Rate sensing with an EKF (thesis chapter 5): one case, or the four-case study.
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

/// Run `suncal ekf`.
pub fn run(args: &EkfArgs, force: bool) -> Result<()> {
    let (scn, fs) = setup(args)?;
    if !args.cases && args.sensor.is_none() {
        bail!("give --sensor generic|ss411|FILE, or --cases for the four-case study");
    }
    super::check_outputs(&[("--out", &args.out)], force)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create the output directory", args.out.display()))?;
    let out = Out(args.out.clone());
    if args.frames {
        super::ekf_frames::run_frames(args, &scn, &fs, &out)
    } else if args.cases {
        run_cases(args, &scn, &fs, &out)
    } else {
        run_single(args, &scn, &fs, &out)
    }
}

/// The output directory.
pub(super) struct Out(pub(super) PathBuf);

impl Out {
    pub(super) fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
    pub(super) fn s(&self, name: &str) -> String {
        self.path(name).to_string_lossy().into_owned()
    }
    pub(super) fn json(&self, name: &str, v: &Value) -> Result<()> {
        let mut f = AtomicFile::create(&self.s(name))?;
        let text = serde_json::to_string_pretty(v)?;
        f.write_all(text.as_bytes()).and_then(|_| f.write_all(b"\n")).with_context(|| format!("writing {name}"))?;
        f.commit()?;
        Ok(())
    }
}

pub(super) fn progress(total: u64, what: &str) -> Reporter {
    let r = Reporter::new();
    r.start(total, what);
    r
}

pub(super) fn obs_name(relative: bool) -> &'static str {
    if relative {
        "relative"
    } else {
        "vector"
    }
}

fn thesis_value(kind: &str, relative: bool) -> Option<f64> {
    match (kind, relative) {
        ("generic", false) => Some(THESIS.generic_vector),
        ("generic", true) => Some(THESIS.generic_relative),
        ("ss411", false) => Some(THESIS.ss411_vector),
        ("ss411", true) => Some(THESIS.ss411_relative),
        _ => None,
    }
}

fn run_single(args: &EkfArgs, scn: &Scenario, fs: &FilterSettings, out: &Out) -> Result<()> {
    let spec = args.sensor.as_deref().expect("checked by run");
    let sensor = sensor_model(spec, args)?;
    let sensor = match args.sigma_deg {
        Some(d) => with_sigma(&sensor, d.to_radians()),
        None => sensor,
    };
    check_in_view(scn, &sensor)?;
    let pb = progress(args.runs as u64, "ekf");
    let st = monte_carlo(scn, &sensor, fs, &[args.relative], args.runs, args.seed, &|| pb.advance(1))
        .context("Monte Carlo failed")?
        .remove(0);
    pb.finish();
    let kind = sensor.kind();
    let case = summarize(scn, &st, thesis_value(kind, args.relative));
    write_case(out, scn, kind, args.relative, &st)?;
    write_sensor_map(out, &sensor)?;
    let mut cases = serde_json::Map::new();
    cases.insert(kind.into(), json!({ obs_name(args.relative): case }));
    let summary = json!({
        "cases": cases,
        "nees_mean": case.nees_mean,
        "settle_s": scn.settle,
        "setup": setup_json(args, scn, fs, &[&sensor]),
    });
    out.json("summary.json", &summary)?;
    print_case(kind, args.relative, &case);
    Ok(())
}

fn run_cases(args: &EkfArgs, scn: &Scenario, fs: &FilterSettings, out: &Out) -> Result<()> {
    let generic = SensorModel::from_spec("generic", None)?;
    let ss411_spec = args.sensor.as_deref().filter(|s| *s != "generic").unwrap_or("ss411");
    let ss411 = sensor_model(ss411_spec, args)?;
    check_in_view(scn, &ss411)?;
    let variants = if args.no_sweep { Vec::new() } else { sweep_variants(scn, fs) };
    let total = 2 * args.runs + 2 * args.sweep_runs * variants.len();
    let pb = progress(total as u64, "ekf cases");
    let tick = || pb.advance(1);
    let fc = four_cases(scn, fs, &generic, &ss411, args.runs, args.seed, &tick).context("four-case study failed")?;
    let mut cases = serde_json::Map::new();
    let mut table = Vec::new();
    for (kind, stats) in [("generic", &fc.generic), ("ss411", &fc.ss411)] {
        let v = summarize(scn, &stats[0], thesis_value(kind, false));
        let r = summarize(scn, &stats[1], thesis_value(kind, true));
        let (d, d_sem) = paired_difference(&stats[0], &stats[1]);
        for (rel, st) in [(false, &stats[0]), (true, &stats[1])] {
            write_case(out, scn, kind, rel, st)?;
        }
        print_case(kind, false, &v);
        print_case(kind, true, &r);
        table.push((kind, v.mean_error, r.mean_error));
        let diff = json!({"mean": d, "sem": d_sem, "relative_change": d / v.mean_error});
        cases.insert(kind.into(), json!({"vector": v, "relative": r, "relative_minus_vector": diff}));
    }
    write_consistency_plots(out, scn, &fc)?;
    write_sensor_map(out, &ss411)?;
    let sweep = run_sweep(out, &variants, &generic, &ss411, args, &tick)?;
    pb.finish();
    let nees_mean = cases["generic"]["vector"]["nees_mean"].clone();
    let summary = json!({
        "cases": cases,
        "nees_mean": nees_mean,
        "nees_mean_note": "time mean after settling of the Monte Carlo mean NEES of the generic sun-vector case (5 dof); every case has its own nees_mean",
        "settle_s": scn.settle,
        "thesis": THESIS,
        "setup": setup_json(args, scn, fs, &[&generic, &ss411]),
        "sweep": sweep,
    });
    out.json("summary.json", &summary)?;
    for (kind, v, r) in table {
        println!("{kind:<8} relative/vector = {:.4}", r / v);
    }
    Ok(())
}

/// The sensor of `spec` with `--nominal` and `--bias-scale` applied.
fn sensor_model(spec: &str, args: &EkfArgs) -> Result<SensorModel> {
    let model = match &args.nominal {
        Some(n) if spec.ends_with(".toml") => SensorModel::from_sensor_files(spec, Some(n))?,
        Some(_) => bail!("--nominal needs a sensor TOML as --sensor (the truth), got `{spec}`"),
        None => SensorModel::from_spec(spec, None)?,
    };
    Ok(model.with_bias_scale(args.bias_scale))
}

/// The model with another noise sigma [rad].
fn with_sigma(m: &SensorModel, s: f64) -> SensorModel {
    let mut m = m.clone();
    match &mut m {
        SensorModel::Generic { sigma } | SensorModel::Biased { sigma, .. } => *sigma = s,
    }
    m
}

/// Fail early, with one line, if the sun never enters a biased sensor's field of view.
pub(super) fn check_in_view(scn: &Scenario, sensor: &SensorModel) -> Result<()> {
    if sensor.reading(&scn.sun0.normalize()).is_none() {
        bail!(
            "the initial sun direction ({:.1} deg off boresight) is outside the sensor's field of view",
            angle_between([0.0, 0.0, 1.0], [scn.sun0.x, scn.sun0.y, scn.sun0.z]).to_degrees()
        );
    }
    Ok(())
}

pub(super) fn print_case(kind: &str, relative: bool, c: &CaseSummary) {
    println!(
        "{kind:<8} {:<9} mean error {:.3e} (std {:.2e}, {} runs)  thesis {}  NEES {:.2} [{:.2}, {:.2}]  NIS {:.2} ({} dof)",
        obs_name(relative),
        c.mean_error,
        c.std,
        c.runs,
        c.thesis.map(|t| format!("{t:.3e}")).unwrap_or_else(|| "-".into()),
        c.nees_mean,
        c.nees_bounds[0],
        c.nees_bounds[1],
        c.nis_mean,
        c.nis_dof
    );
}

pub(super) fn setup_json(args: &EkfArgs, scn: &Scenario, fs: &FilterSettings, sensors: &[&SensorModel]) -> Value {
    let sens: Vec<Value> = sensors
        .iter()
        .map(|s| {
            let map = s.map().map(|m| {
                let (mean, max) = m.magnitude_stats();
                json!({"mean_bias_rad": mean, "max_bias_rad": max, "fov_deg": m.fov().to_degrees()})
            });
            json!({"kind": s.kind(), "description": s.describe(), "sigma_deg": s.sigma().to_degrees(), "bias_map": map})
        })
        .collect();
    json!({
        "dt_s": scn.dt,
        "duration_s": scn.duration,
        "settle_s": scn.settle,
        "runs": args.runs,
        "seed": args.seed,
        "inertia_kg_m2": [scn.body.inertia.x, scn.body.inertia.y, scn.body.inertia.z],
        "w0_rad_s": [scn.w0.x, scn.w0.y, scn.w0.z],
        "sun0_body": [scn.sun0.x, scn.sun0.y, scn.sun0.z],
        "sun_zeta_deg": args.sun_zeta_deg,
        "initial_rate_error_deg_s": scn.sigma_w0.to_degrees(),
        "P0": "blockdiag(sigma_w0^2 I3, sigma_f^2/2 (I3 - z0 z0^T)); state starts at (w_true + N(0, sigma_w0^2), z0 = first measurement)",
        "Q": {"q_w_rad2_s3": fs.q_w, "q_s": 0.0, "truth_q_rad2_s3": scn.truth_q},
        "R": "sun vector: sigma_f^2/2 on each tangent axis; relative: linearised from the three measurements' noise",
        "r_scale": fs.r_scale,
        "rel_model": fs.rel_model.name(),
        "cross_cov": fs.cross_cov,
        "rk4_max_turn_rad": scn.max_turn,
        "default_sigma_deg": {"generic": GENERIC_SIGMA_DEG, "ss411": SS411_SIGMA_DEG},
        "sensors": sens,
    })
}

/// `steps_KIND_OBS.csv`, `err_*.png`, `rate_*.png`, and `relx_KIND.png` for relative runs.
pub(super) fn write_case(out: &Out, scn: &Scenario, kind: &str, relative: bool, st: &McStats) -> Result<()> {
    let tag = format!("{kind}_{}", obs_name(relative));
    write_steps_csv(&out.s(&format!("steps_{tag}.csv")), scn, st)?;
    let t = |k: usize| k as f64 * scn.dt;
    let run0: Vec<(f64, f64)> = st.trace.iter().map(|s| (t(s.k), s.err)).collect();
    let mean: Vec<(f64, f64)> = st.err_mean.iter().enumerate().map(|(k, &v)| (t(k), v)).collect();
    let fig = match (kind, relative) {
        ("generic", false) => " (cf. Fig 5.1)",
        ("generic", true) => " (cf. Fig 5.3)",
        ("ss411", false) => " (cf. Fig 5.4)",
        ("ss411", true) => " (cf. Fig 5.6)",
        _ => "",
    };
    let n = st.runs.len();
    let mean_label = format!("mean of {n} runs");
    line_plot(
        out.path(&format!("err_{tag}.png")),
        &format!("Error vector magnitude in s, {kind}, {}{fig}", obs_name(relative)),
        "time [s]",
        "|s_est - s| (small angle) [rad]",
        &[("run 0", run0), (&mean_label, mean)],
        true,
    )?;
    let rate0: Vec<(f64, f64)> = st.trace.iter().map(|s| (t(s.k), s.rate_err.to_degrees())).collect();
    let rmean: Vec<(f64, f64)> = st.rate_err_mean.iter().enumerate().map(|(k, &v)| (t(k), v.to_degrees())).collect();
    line_plot(
        out.path(&format!("rate_{tag}.png")),
        &format!("Rate error, {kind}, {}", obs_name(relative)),
        "time [s]",
        "|w_est - w| [deg/s]",
        &[("run 0", rate0), (&mean_label, rmean)],
        true,
    )?;
    if relative {
        let meas: Vec<(f64, f64)> = st.trace.iter().filter_map(|s| s.rel.map(|r| (t(s.k), r.0.x))).collect();
        let pred: Vec<(f64, f64)> = st.trace.iter().filter_map(|s| s.rel.map(|r| (t(s.k), r.1.x))).collect();
        let fig = match kind {
            "generic" => " (cf. Fig 5.2)",
            "ss411" => " (cf. Fig 5.5)",
            _ => "",
        };
        if !meas.is_empty() {
            line_plot(
                out.path(&format!("relx_{kind}.png")),
                &format!("x component of the relative observation, {kind}{fig}"),
                "time [s]",
                "(ds_n x ds_n-1)_x",
                &[("measured", meas), ("expected (prior state)", pred)],
                false,
            )?;
        }
    }
    Ok(())
}

/// Per-step CSV of the first run with the Monte Carlo means beside it.
fn write_steps_csv(path: &str, scn: &Scenario, st: &McStats) -> Result<()> {
    let mut header: Vec<String> = vec!["k".into(), "t".into()];
    for p in ["w_true", "w_est", "s_true", "s_est"] {
        header.extend(["x", "y", "z"].map(|c| format!("{p}_{c}")));
    }
    header.extend(["err", "angle", "rate_err", "nees", "nis", "nis_dof"].map(String::from));
    for p in ["zrel_meas", "zrel_pred"] {
        header.extend(["x", "y", "z"].map(|c| format!("{p}_{c}")));
    }
    header.extend(["mc_err_mean", "mc_rate_err_mean", "mc_nees_mean", "mc_nis_mean", "mc_runs"].map(String::from));
    let v3 = |v: Vec3| [v.x, v.y, v.z].map(num);
    let rows = st.trace.iter().map(|s| {
        let mut r = vec![s.k.to_string(), num(s.k as f64 * scn.dt)];
        for v in [rates(&s.truth), rates(&s.est), sun(&s.truth), sun(&s.est)] {
            r.extend(v3(v));
        }
        r.extend([num(s.err), num(s.angle), num(s.rate_err), num(s.nees)]);
        match s.nis {
            Some((v, d)) => r.extend([num(v), d.to_string()]),
            None => r.extend([String::new(), "0".into()]),
        }
        match s.rel {
            Some((m, p)) => r.extend(v3(m).into_iter().chain(v3(p))),
            None => r.extend(std::iter::repeat_n(String::new(), 6)),
        }
        let k = s.k;
        let opt = |v: f64| if v.is_finite() { num(v) } else { String::new() };
        r.extend([opt(st.err_mean[k]), opt(st.rate_err_mean[k]), opt(st.nees_mean[k]), opt(st.nis_mean[k])]);
        r.push(st.nees_count[k].to_string());
        r
    });
    let h: Vec<&str> = header.iter().map(String::as_str).collect();
    write_csv(path, &h, rows)?;
    Ok(())
}

/// `nees.png` and `nis.png`: the Monte Carlo mean against its 95% chi-square bounds.
fn write_consistency_plots(out: &Out, scn: &Scenario, fc: &crate::ekf::study::FourCases) -> Result<()> {
    let t = |k: usize| k as f64 * scn.dt;
    let all = [
        ("generic vector", &fc.generic[0]),
        ("generic relative", &fc.generic[1]),
        ("ss411 vector", &fc.ss411[0]),
        ("ss411 relative", &fc.ss411[1]),
    ];
    for (name, dof_of, get) in [
        ("nees", None, (|s: &McStats| &s.nees_mean) as fn(&McStats) -> &Vec<f64>),
        ("nis", Some(()), |s: &McStats| &s.nis_mean),
    ] {
        let mut series: Vec<(String, Vec<(f64, f64)>)> = all
            .iter()
            .map(|(label, st)| (label.to_string(), get(st).iter().enumerate().map(|(k, &v)| (t(k), v)).collect()))
            .collect();
        let st = &fc.generic[0];
        let dof = if dof_of.is_some() { 2 } else { 5 };
        let b = crate::ekf::study::chi2_mean_bounds(dof, st.runs.len());
        let (t0, t1) = (0.0, scn.duration);
        series.push((format!("95% bounds, {dof} dof"), vec![(t0, b[0]), (t1, b[0])]));
        series.push((String::new(), vec![(t0, b[1]), (t1, b[1])]));
        if dof_of.is_some() {
            let b5 = crate::ekf::study::chi2_mean_bounds(5, st.runs.len());
            series.push(("95% bounds, 5 dof".into(), vec![(t0, b5[0]), (t1, b5[0])]));
            series.push((String::new(), vec![(t0, b5[1]), (t1, b5[1])]));
        }
        let refs: Vec<(&str, Vec<(f64, f64)>)> = series.iter().map(|(n, p)| (n.as_str(), p.clone())).collect();
        line_plot(
            out.path(&format!("{name}.png")),
            &format!("{} over {} runs (Monte Carlo mean)", name.to_uppercase(), st.runs.len()),
            "time [s]",
            name,
            &refs,
            true,
        )?;
    }
    Ok(())
}

/// `bias_map.csv` and `bias_map.png` for a biased sensor.
pub(super) fn write_sensor_map(out: &Out, sensor: &SensorModel) -> Result<()> {
    if let Some(map) = sensor.map() {
        map.write_csv(&out.s("bias_map.csv"))?;
        scatter_map(
            out.path("bias_map.png"),
            "SS-411 model bias |e| over the FOV",
            "zeta cos(azimuth) [deg]",
            "zeta sin(azimuth) [deg]",
            "|e| [rad]",
            &map.magnitude_points(),
        )?;
    }
    Ok(())
}

/// The sensitivity sweep: every variant's four cases with `sweep_runs` runs; `sweep.csv`,
/// `sweep_dt.png`, `sweep_q.png`, `sweep_r.png`. Returns the JSON rows.
fn run_sweep(
    out: &Out,
    variants: &[crate::ekf::study::Variant],
    generic: &SensorModel,
    ss411: &SensorModel,
    args: &EkfArgs,
    tick: &(dyn Fn() + Sync),
) -> Result<Vec<Value>> {
    let mut rows = Vec::new();
    let mut json_rows = Vec::new();
    let mut numeric: Vec<(&str, f64, [f64; 4])> = Vec::new();
    for v in variants {
        let ss411 = ss411.with_bias_scale(v.bias_scale);
        let fc = four_cases(&v.scn, &v.fs, generic, &ss411, args.sweep_runs, args.seed, tick)
            .with_context(|| format!("sweep {} = {}", v.parameter, v.value))?;
        let s = [&fc.generic[0], &fc.generic[1], &fc.ss411[0], &fc.ss411[1]].map(|st| summarize(&v.scn, st, None));
        let mut row = vec![v.parameter.to_string(), v.value.clone()];
        for c in &s {
            row.extend([num(c.mean_error), num(c.sem), num(c.nees_mean), c.diverged.to_string()]);
        }
        rows.push(row);
        let m = s.clone().map(|c| c.mean_error);
        json_rows.push(json!({
            "parameter": v.parameter, "value": v.value,
            "generic": {"vector": case_brief(&s[0]), "relative": case_brief(&s[1])},
            "ss411": {"vector": case_brief(&s[2]), "relative": case_brief(&s[3])},
        }));
        if v.x.is_finite() {
            numeric.push((v.parameter, v.x, m));
        }
    }
    if variants.is_empty() {
        return Ok(json_rows);
    }
    let mut header = vec!["parameter".to_string(), "value".to_string()];
    for c in ["generic_vector", "generic_relative", "ss411_vector", "ss411_relative"] {
        header.extend(["mean_error", "sem", "nees_mean", "diverged"].map(|q| format!("{c}_{q}")));
    }
    let h: Vec<&str> = header.iter().map(String::as_str).collect();
    write_csv(&out.s("sweep.csv"), &h, rows)?;
    for (param, file, xlabel) in [
        ("dt", "sweep_dt.png", "dt [s]"),
        ("q_w", "sweep_q.png", "log10 q_w [rad^2 s^-3] (-18: q_w = 0)"),
        ("r_scale", "sweep_r.png", "r_scale (filter sigma / true sigma)"),
    ] {
        let pts: Vec<&(&str, f64, [f64; 4])> = numeric.iter().filter(|p| p.0 == param).collect();
        if pts.len() < 2 {
            continue;
        }
        let names = ["generic vector", "generic relative", "ss411 vector", "ss411 relative"];
        let series: Vec<(&str, Vec<(f64, f64)>)> =
            (0..4).map(|c| (names[c], pts.iter().map(|p| (p.1, p.2[c])).collect())).collect();
        line_plot(
            out.path(file),
            &format!("Mean error after settling vs {param}"),
            xlabel,
            "mean |s_est - s| (small angle) [rad]",
            &series,
            true,
        )?;
    }
    Ok(json_rows)
}

fn case_brief(c: &CaseSummary) -> Value {
    json!({"mean_error": c.mean_error, "sem": c.sem, "nees_mean": c.nees_mean, "nis_mean": c.nis_mean, "diverged": c.diverged, "runs": c.runs})
}
