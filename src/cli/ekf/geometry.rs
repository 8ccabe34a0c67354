//! The geometry-fed cases: one case, or the four-case study with its sensitivity sweep.

use super::args::EkfArgs;
use super::out::{check_in_view, obs_name, print_case, progress, setup_json, write_case, write_sensor_map, Out};
use crate::ekf::sensors::SensorModel;
use crate::ekf::study::{
    four_cases, monte_carlo, paired_difference, summarize, sweep_variants, CaseSummary, FilterSettings, McStats,
    Scenario, THESIS,
};
use crate::io::{num, write_csv};
use crate::plot::line_plot;
use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use serde_json::{json, Value};

fn thesis_value(kind: &str, relative: bool) -> Option<f64> {
    match (kind, relative) {
        ("generic", false) => Some(THESIS.generic_vector),
        ("generic", true) => Some(THESIS.generic_relative),
        ("ss411", false) => Some(THESIS.ss411_vector),
        ("ss411", true) => Some(THESIS.ss411_relative),
        _ => None,
    }
}

pub(super) fn run_single(args: &EkfArgs, scn: &Scenario, fs: &FilterSettings, out: &Out) -> Result<()> {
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

pub(super) fn run_cases(args: &EkfArgs, scn: &Scenario, fs: &FilterSettings, out: &Out) -> Result<()> {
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
