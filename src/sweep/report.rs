//! The tables and figures of a sweep, made from its records alone (so a merge writes exactly
//! what an unsharded run writes): `results.csv`, `sensitivity.csv` for random designs, and
//! PNGs of the error against each varied key, with a heat map for two-key grids.

use super::keys::label;
use super::sensitivity::{sobol, src};
use super::store::{Manifest, Record};
use super::SweepError;
use crate::io::write_csv;
use std::collections::BTreeMap;
use std::path::Path;

type Records = BTreeMap<usize, Record>;

/// Write `results.csv` (the records here, point order); with `whole` (every point of the
/// design present) also `sensitivity.csv` and the plots.
pub fn write_tables(out: &Path, m: &Manifest, recs: &Records, whole: bool) -> Result<(), SweepError> {
    let header: Vec<&str> = m.columns.iter().map(|s| s.as_str()).collect();
    let io = |e: crate::io::IoError| SweepError::Io(e.to_string());
    write_csv(&out.join("results.csv").display().to_string(), &header, recs.values().map(|r| r.row())).map_err(io)?;
    if !whole {
        return Ok(());
    }
    if matches!(m.design.as_str(), "random" | "lhs" | "sobol") && !m.keys.is_empty() {
        write_sensitivity(out, m, recs)?;
    }
    plots(out, m, recs)
}

/// The value of column `name` in a record, `NaN` when empty or absent.
pub fn cell(m: &Manifest, r: &Record, name: &str) -> f64 {
    let k = m.keys.len();
    let Some(c) = m.columns.iter().position(|c| c == name) else { return f64::NAN };
    let text = if c == 0 {
        return r.point as f64;
    } else if c <= k {
        &r.values[c - 1]
    } else {
        match r.cells.get(c - 1 - k) {
            Some(t) => t,
            None => return f64::NAN,
        }
    };
    text.parse().unwrap_or(f64::NAN)
}

/// The metrics sensitivity and plots are made of: every `*_mean_rad` and `*_rms_rad`.
fn metrics(m: &Manifest) -> Vec<String> {
    m.columns.iter().filter(|c| c.ends_with("_mean_rad") || c.ends_with("_rms_rad")).cloned().collect()
}

fn write_sensitivity(out: &Path, m: &Manifest, recs: &Records) -> Result<(), SweepError> {
    let k = m.keys.len();
    let base: Vec<f64> = (0..k).map(|d| m.spec["vary"][d]["base"].as_f64().unwrap_or(f64::NAN)).collect();
    let mut rows = Vec::new();
    for metric in metrics(m) {
        let pts: Vec<(Vec<f64>, f64)> = recs
            .values()
            .map(|r| ((0..k).map(|d| r.values[d].parse().unwrap_or(f64::NAN)).collect(), cell(m, r, &metric)))
            .filter(|(x, y): &(Vec<f64>, f64)| y.is_finite() && x.iter().all(|v| v.is_finite()))
            .collect();
        let (x, y): (Vec<Vec<f64>>, Vec<f64>) = pts.into_iter().unzip();
        let s = src(&x, &y);
        // Errors are even functions of a tolerance's deviation: regress on |x - base| as well.
        let dev: Vec<Vec<f64>> = x.iter().map(|r| r.iter().zip(&base).map(|(v, b)| (v - b).abs()).collect()).collect();
        let s_abs = src(&dev, &y);
        let sob = if m.design == "sobol" {
            let ys: Vec<f64> =
                (0..m.counts.design).map(|i| recs.get(&i).map_or(f64::NAN, |r| cell(m, r, &metric))).collect();
            sobol(&ys, k, m.seed)
        } else {
            None
        };
        for d in 0..k {
            let f = |v: Option<f64>| v.filter(|v| v.is_finite()).map(crate::io::num).unwrap_or_default();
            rows.push(vec![
                metric.clone(),
                m.keys[d].clone(),
                f(s.as_ref().map(|s| s.0[d])),
                f(s.as_ref().map(|s| s.1)),
                f(s_abs.as_ref().map(|s| s.0[d])),
                f(s_abs.as_ref().map(|s| s.1)),
                f(sob.as_ref().map(|i| i[d].s1)),
                f(sob.as_ref().map(|i| i[d].s1_conf)),
                f(sob.as_ref().map(|i| i[d].st)),
                f(sob.as_ref().map(|i| i[d].st_conf)),
                y.len().to_string(),
            ]);
        }
    }
    let header =
        ["metric", "key", "src", "src_r2", "src_dev", "src_dev_r2", "s1", "s1_conf95", "st", "st_conf95", "points"];
    write_csv(&out.join("sensitivity.csv").display().to_string(), &header, rows)
        .map_err(|e| SweepError::Io(e.to_string()))
}

/// The legend name of a metric column: `nlsq rms`, `uncalibrated rms`.
fn series_name(metric: &str) -> String {
    let base = metric.trim_end_matches("_rad");
    let base = base.replace("cal_before", "uncalibrated (nominal sensor)").replace("cal_fit", "calibration-set fit");
    base.replace('_', " ")
}

fn plots(out: &Path, m: &Manifest, recs: &Records) -> Result<(), SweepError> {
    let k = m.keys.len();
    if k == 0 || recs.is_empty() {
        return Ok(());
    }
    let dir = out.join("plots");
    std::fs::create_dir_all(&dir).map_err(|e| SweepError::Io(format!("{}: {e}", dir.display())))?;
    let shown: Vec<String> = metrics(m).into_iter().filter(|c| c.ends_with("_rms_rad")).collect();
    let lines = (m.design == "grid" && k == 1) || m.design == "oat";
    for d in 0..k {
        let key = &m.keys[d];
        let series: Vec<(String, Vec<(f64, f64)>)> = shown
            .iter()
            .map(|metric| {
                let pts = recs
                    .values()
                    .filter(|r| m.design != "oat" || oat_member(m, recs, r, d))
                    .map(|r| (r.values[d].parse().unwrap_or(f64::NAN), cell(m, r, metric) * 1e3))
                    .collect();
                (series_name(metric), pts)
            })
            .collect();
        let refs: Vec<(&str, Vec<(f64, f64)>)> = series.iter().map(|(n, p)| (n.as_str(), p.clone())).collect();
        let path = dir.join(format!("error_vs_{}.png", key.replace('.', "_")));
        let title = format!("RMS angular error against {key} ({} design)", m.design);
        let y = "RMS angular error [mrad]";
        let r = if lines {
            crate::plot::line_plot(&path, &title, &label(key), y, &refs, false)
        } else {
            crate::plot::scatter_plot(&path, &title, &label(key), y, &refs, false)
        };
        match r {
            Err(crate::plot::PlotError::Empty(_)) => {}
            r => r?,
        }
    }
    if m.design == "grid" && k == 2 {
        heat_maps(&dir, m, recs, &shown)?;
    }
    Ok(())
}

/// One-at-a-time designs: the base point and the points that vary entry `d`.
fn oat_member(m: &Manifest, recs: &Records, r: &Record, d: usize) -> bool {
    let Some(base) = recs.get(&0) else { return false };
    (0..m.keys.len()).all(|e| e == d || r.values[e] == base.values[e])
}

fn heat_maps(dir: &Path, m: &Manifest, recs: &Records, shown: &[String]) -> Result<(), SweepError> {
    let axis = |d: usize| -> Vec<f64> {
        let mut v: Vec<f64> = recs.values().filter_map(|r| r.values[d].parse().ok()).collect();
        v.sort_by(f64::total_cmp);
        v.dedup();
        v
    };
    let (xs, ys) = (axis(0), axis(1));
    for metric in shown {
        let mut z = vec![vec![f64::NAN; ys.len()]; xs.len()];
        for r in recs.values() {
            let (x, y): (f64, f64) = (r.values[0].parse().unwrap_or(f64::NAN), r.values[1].parse().unwrap_or(f64::NAN));
            if let (Some(i), Some(j)) = (xs.iter().position(|&v| v == x), ys.iter().position(|&v| v == y)) {
                z[i][j] = cell(m, r, metric) * 1e3;
            }
        }
        let name = metric.trim_end_matches("_rms_rad");
        let path = dir.join(format!("heatmap_{name}.png"));
        let title = format!(
            "{}: RMS angular error over {} x {}",
            series_name(metric).trim_end_matches(" rms"),
            m.keys[0],
            m.keys[1]
        );
        match crate::plot::heat_map(
            &path,
            &title,
            &label(&m.keys[0]),
            &label(&m.keys[1]),
            "RMS error [mrad]",
            &xs,
            &ys,
            &z,
        ) {
            Err(crate::plot::PlotError::Empty(_)) => {}
            r => r?,
        }
    }
    Ok(())
}
