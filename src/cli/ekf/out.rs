//! What every `suncal ekf` case writes and prints: the output directory, per-step CSV, plots,
//! the setup block of `summary.json`, the one-line case summary.

use super::args::EkfArgs;
use crate::cli::progress::Reporter;
use crate::ekf::dynamics::{rates, sun, Vec3};
use crate::ekf::sensors::{SensorModel, GENERIC_SIGMA_DEG, SS411_SIGMA_DEG};
use crate::ekf::study::{CaseSummary, FilterSettings, McStats, Scenario};
use crate::io::{num, write_csv, AtomicFile};
use crate::plot::{line_plot, scatter_map};
use crate::progress::Progress;
use crate::sensor::geometry::angle_between;
use anyhow::{bail, Context, Result};
use serde_json::{json, Value};
use std::io::Write;
use std::path::PathBuf;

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
