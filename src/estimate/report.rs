//! Accuracy over the field of view: error statistics (mean, RMS, 95th percentile, max, in mrad)
//! overall and by off-boresight angle, the status counts, and PNGs — a field-of-view error map
//! like the thesis' Fig 3.5/3.6 and the statistics against the angle.

use super::FrameEstimate;
use crate::sensor::geometry::angle_between;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use thiserror::Error;

/// Why an accuracy report could not be written; every message is one line naming the file.
#[derive(Debug, Error)]
pub enum ReportError {
    /// The report directory could not be created.
    #[error("{dir}: cannot create the report directory: {error}")]
    CreateDir { dir: String, error: std::io::Error },
    /// A report file could not be written.
    #[error("{file}: cannot write: {error}")]
    Write { file: String, error: std::io::Error },
    /// No frame has an estimate, so the field-of-view map has nothing to show.
    #[error("{0}: no ok frame to map")]
    NoOkFrame(String),
    /// The JSON summary could not be serialised.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// A file could not be created or committed.
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    /// A plot could not be drawn or written.
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
}

type Result<T> = std::result::Result<T, ReportError>;

/// Statistics of a set of angular errors.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ErrorStats {
    pub n: usize,
    pub mean_mrad: f64,
    pub rms_mrad: f64,
    /// Nearest-rank 95th percentile.
    pub p95_mrad: f64,
    pub max_mrad: f64,
}

/// Statistics of `errs` [rad]; `None` when empty.
pub fn error_stats(errs: &[f64]) -> Option<ErrorStats> {
    stats_of_sorted(&sorted_mrad(errs))
}

/// The errors in mrad, in increasing order. Values that compare equal under `total_cmp` are
/// the same bits, so any sort (or merge of sorted parts) gives this sequence, and the sums of
/// [`stats_of_sorted`] (in it) the same bits: the pool's unstable sort.
fn sorted_mrad(errs: &[f64]) -> Vec<f64> {
    let mut v: Vec<f64> = errs.par_iter().map(|e| e * 1e3).collect();
    v.par_sort_unstable_by(f64::total_cmp);
    v
}

/// [`error_stats`] of errors already in mrad and in increasing order.
fn stats_of_sorted(v: &[f64]) -> Option<ErrorStats> {
    if v.is_empty() {
        return None;
    }
    let n = v.len();
    let rank = ((0.95 * n as f64).ceil() as usize).clamp(1, n);
    Some(ErrorStats {
        n,
        mean_mrad: v.iter().sum::<f64>() / n as f64,
        rms_mrad: (v.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt(),
        p95_mrad: v[rank - 1],
        max_mrad: v[n - 1],
    })
}

/// Sorted sequences (under `total_cmp`) merged into one, pairwise.
fn merge_sorted(mut parts: Vec<Vec<f64>>) -> Vec<f64> {
    while parts.len() > 1 {
        let mut next = Vec::with_capacity(parts.len().div_ceil(2));
        let mut it = parts.into_iter();
        while let Some(a) = it.next() {
            next.push(match it.next() {
                Some(b) => merge_two(&a, &b),
                None => a,
            });
        }
        parts = next;
    }
    parts.pop().unwrap_or_default()
}

fn merge_two(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        if b[j].total_cmp(&a[i]).is_lt() {
            out.push(b[j]);
            j += 1;
        } else {
            out.push(a[i]);
            i += 1;
        }
    }
    out.extend_from_slice(&a[i..]);
    out.extend_from_slice(&b[j..]);
    out
}

/// One ring of off-boresight angle.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AngleBin {
    pub zeta_lo_deg: f64,
    pub zeta_hi_deg: f64,
    pub stats: Option<ErrorStats>,
}

/// Width of the off-boresight rings of the report [deg].
pub const BIN_DEG: f64 = 5.0;

/// One algorithm's accuracy on one dataset.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AccuracyReport {
    pub algorithm: String,
    pub frames: usize,
    /// Frames per status word.
    pub statuses: BTreeMap<String, usize>,
    /// Errors of the frames with status ok.
    pub overall: Option<ErrorStats>,
    pub by_angle: Vec<AngleBin>,
}

/// Angular error of every ok frame against its truth `s0` [rad] (`atan2(|a×b|, a·b)`).
pub fn frame_errors(results: &[FrameEstimate], truth: &[[f64; 3]]) -> Vec<Option<f64>> {
    results
        .iter()
        .zip(truth)
        .map(|(r, t)| r.s0.filter(|_| r.status == super::Status::Ok).map(|s| angle_between(s, *t)))
        .collect()
}

/// Off-boresight angle of a truth vector [deg].
fn zeta_deg(t: &[f64; 3]) -> f64 {
    angle_between(*t, [0.0, 0.0, 1.0]).to_degrees()
}

/// The ring `b < bins` with `b BIN_DEG <= zeta < (b + 1) BIN_DEG`, exactly (the quotient's
/// rounding corrected against the ring's edges), if any.
fn ring_of(zeta: f64, bins: usize) -> Option<usize> {
    if !(zeta >= 0.0) {
        return None;
    }
    let mut b = (zeta / BIN_DEG).floor() as usize;
    if b > 0 && zeta < b as f64 * BIN_DEG {
        b -= 1;
    } else if zeta >= (b + 1) as f64 * BIN_DEG {
        b += 1;
    }
    (b < bins).then_some(b)
}

/// Build the report of `results` against `truth` (one truth vector per frame).
pub fn accuracy(algorithm: &str, results: &[FrameEstimate], truth: &[[f64; 3]]) -> AccuracyReport {
    accuracy_of(algorithm, results.iter().map(|r| r.status), &frame_errors(results, truth), truth)
}

/// [`accuracy`] from each frame's status and error alone (what a streamed run keeps).
pub fn accuracy_of(
    algorithm: &str,
    statuses: impl IntoIterator<Item = super::Status>,
    errs: &[Option<f64>],
    truth: &[[f64; 3]],
) -> AccuracyReport {
    let mut frames = 0;
    let mut counts: BTreeMap<&'static str, usize> = BTreeMap::new();
    for s in statuses {
        *counts.entry(s.as_str()).or_insert(0) += 1;
        frames += 1;
    }
    let statuses = counts.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
    let ok: Vec<f64> = errs.iter().flatten().copied().collect();
    // Each truth's ring once (not one pass over the set per ring), on the pool: this summary
    // is the serial tail of a whole `estimate` run.
    let zetas: Vec<f64> = truth.par_iter().map(zeta_deg).collect();
    let top = zetas.iter().copied().fold(0.0, f64::max);
    let bins = ((top / BIN_DEG).floor() as usize + 1).max(1);
    let mut rings: Vec<Vec<f64>> = vec![Vec::new(); bins];
    for (e, &z) in errs.iter().zip(&zetas) {
        if let (Some(e), Some(b)) = (e, ring_of(z, bins)) {
            rings[b].push(*e);
        }
    }
    let sorted: Vec<Vec<f64>> = rings.par_iter().map(|e| sorted_mrad(e)).collect();
    let by_angle = sorted
        .iter()
        .enumerate()
        .map(|(b, v)| AngleBin {
            zeta_lo_deg: b as f64 * BIN_DEG,
            zeta_hi_deg: (b + 1) as f64 * BIN_DEG,
            stats: stats_of_sorted(v),
        })
        .collect();
    // Every error lies in a ring unless its truth's zeta is not a number: the overall order is
    // then the rings' sorted parts merged, not a second sort of the whole set.
    let overall = if sorted.iter().map(Vec::len).sum::<usize>() == ok.len() {
        stats_of_sorted(&merge_sorted(sorted))
    } else {
        error_stats(&ok)
    };
    AccuracyReport { algorithm: algorithm.to_string(), frames, statuses, overall, by_angle }
}

impl AccuracyReport {
    /// One line: `nlsq  ok 790/800  mean 0.123  rms ...  [mrad]`.
    pub fn line(&self) -> String {
        let ok = self.statuses.get("ok").copied().unwrap_or(0);
        match &self.overall {
            Some(s) => format!(
                "{:<13} ok {ok:>6}/{:<6} mean {:>8.4}  rms {:>8.4}  p95 {:>8.4}  max {:>8.4} mrad",
                self.algorithm, self.frames, s.mean_mrad, s.rms_mrad, s.p95_mrad, s.max_mrad
            ),
            None => format!("{:<13} ok {ok:>6}/{:<6} (no ok frame)", self.algorithm, self.frames),
        }
    }

    /// The full text: statuses, overall line, and the table by angle.
    pub fn text(&self) -> String {
        let mut t = String::new();
        let _ = writeln!(t, "{}", self.line());
        let st: Vec<String> = self.statuses.iter().map(|(k, v)| format!("{k} {v}")).collect();
        let _ = writeln!(t, "  statuses: {}", st.join(", "));
        let _ = writeln!(t, "  zeta [deg]      n   mean    rms    p95    max [mrad]");
        for b in &self.by_angle {
            match &b.stats {
                Some(s) => {
                    let _ = writeln!(
                        t,
                        "  {:>4.0} - {:<4.0} {:>6} {:>6.3} {:>6.3} {:>6.3} {:>6.3}",
                        b.zeta_lo_deg, b.zeta_hi_deg, s.n, s.mean_mrad, s.rms_mrad, s.p95_mrad, s.max_mrad
                    );
                }
                None => {
                    let _ = writeln!(t, "  {:>4.0} - {:<4.0}      0", b.zeta_lo_deg, b.zeta_hi_deg);
                }
            }
        }
        t
    }
}

/// Write `ALG_summary.txt`, `ALG_summary.json`, `ALG_by_angle.csv`, `ALG_fov_error_map.png` and
/// `ALG_error_vs_angle.png` into `dir` (created if needed).
pub fn write_report(dir: &Path, rep: &AccuracyReport, results: &[FrameEstimate], truth: &[[f64; 3]]) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|error| ReportError::CreateDir { dir: dir.display().to_string(), error })?;
    let name = |suffix: &str| dir.join(format!("{}_{suffix}", rep.algorithm));
    let write = |path: std::path::PathBuf, text: String| -> Result<()> {
        let mut f = crate::io::AtomicFile::create(&path.display().to_string())?;
        std::io::Write::write_all(&mut f, text.as_bytes())
            .map_err(|error| ReportError::Write { file: path.display().to_string(), error })?;
        f.commit()?;
        Ok(())
    };
    write(name("summary.txt"), rep.text())?;
    write(name("summary.json"), serde_json::to_string_pretty(rep)? + "\n")?;
    let rows = rep.by_angle.iter().map(|b| {
        let mut r = vec![crate::io::num(b.zeta_lo_deg), crate::io::num(b.zeta_hi_deg)];
        match &b.stats {
            Some(s) => r.extend([
                s.n.to_string(),
                crate::io::num(s.mean_mrad),
                crate::io::num(s.rms_mrad),
                crate::io::num(s.p95_mrad),
                crate::io::num(s.max_mrad),
            ]),
            None => r.extend(["0".to_string(), String::new(), String::new(), String::new(), String::new()]),
        }
        r
    });
    let header = ["zeta_lo_deg", "zeta_hi_deg", "n", "mean_mrad", "rms_mrad", "p95_mrad", "max_mrad"];
    crate::io::write_csv(&name("by_angle.csv").display().to_string(), &header, rows)?;
    fov_map(&name("fov_error_map.png"), rep, results, truth)?;
    let series = |f: fn(&ErrorStats) -> f64| -> Vec<(f64, f64)> {
        rep.by_angle
            .iter()
            .filter_map(|b| b.stats.as_ref().map(|s| (0.5 * (b.zeta_lo_deg + b.zeta_hi_deg), f(s))))
            .collect()
    };
    let lines = [
        ("mean", series(|s| s.mean_mrad)),
        ("rms", series(|s| s.rms_mrad)),
        ("95th percentile", series(|s| s.p95_mrad)),
        ("max", series(|s| s.max_mrad)),
    ];
    let title = format!("{}: sun-vector error by off-boresight angle", rep.algorithm);
    crate::plot::line_plot(
        name("error_vs_angle.png"),
        &title,
        "off-boresight angle zeta [deg]",
        "error [mrad]",
        &lines,
        true,
    )?;
    Ok(())
}

/// The field-of-view error map: every ok frame at `(zeta cos az, zeta sin az)` [deg], coloured
/// by its error [mrad], the colour scale clipped at the 99th percentile so one outlier does not
/// wash out the map (the caption gives the range).
fn fov_map(path: &Path, rep: &AccuracyReport, results: &[FrameEstimate], truth: &[[f64; 3]]) -> Result<()> {
    let errs = frame_errors(results, truth);
    let mut mrad: Vec<f64> = errs.iter().flatten().map(|e| e * 1e3).collect();
    if mrad.is_empty() {
        return Err(ReportError::NoOkFrame(path.display().to_string()));
    }
    mrad.sort_by(f64::total_cmp);
    let clip = mrad[((0.99 * mrad.len() as f64).ceil() as usize).clamp(1, mrad.len()) - 1];
    let pts: Vec<(f64, f64, f64)> = errs
        .iter()
        .zip(truth)
        .filter_map(|(e, t)| {
            let e = (*e)?;
            let (z, az) = (zeta_deg(t), t[1].atan2(t[0]));
            Some((z * az.cos(), z * az.sin(), (e * 1e3).min(clip)))
        })
        .collect();
    let title = format!("{}: sun-vector error over the FOV (colour clipped at the 99th percentile)", rep.algorithm);
    crate::plot::scatter_map(path, &title, "zeta cos(azimuth) [deg]", "zeta sin(azimuth) [deg]", "error [mrad]", &pts)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_of_known_values() {
        let errs: Vec<f64> = (1..=100).map(|i| i as f64 * 1e-3).collect();
        let s = error_stats(&errs).unwrap();
        assert_eq!((s.n, s.p95_mrad, s.max_mrad), (100, 95.0, 100.0));
        assert!((s.mean_mrad - 50.5).abs() < 1e-9);
        assert!((s.rms_mrad - (338_350.0f64 / 100.0).sqrt()).abs() < 1e-9);
        assert!(error_stats(&[]).is_none());
    }

    #[test]
    fn rings_follow_the_half_open_ranges_at_their_edges() {
        // The rule the ring index must equal: `lo <= zeta < hi` for lo = 5 b, hi = 5 (b + 1).
        let by_range =
            |z: f64, bins: usize| (0..bins).find(|&b| (b as f64 * BIN_DEG..(b + 1) as f64 * BIN_DEG).contains(&z));
        let mut zs = vec![0.0, -0.0, -1e-300, 90.0, 1e9, f64::NAN];
        for b in 0..20 {
            let edge = b as f64 * BIN_DEG;
            zs.extend([edge, edge.next_down(), edge.next_up(), edge + 2.5, (edge / 3.0) * 3.0]);
        }
        for z in zs {
            for bins in [1, 7, 19] {
                assert_eq!(ring_of(z, bins), by_range(z, bins), "zeta {z:e}, {bins} rings");
            }
        }
    }

    /// The overall summary from the merged rings equals the sort of every error, bit for bit:
    /// with ties, frames without an error, and a truth whose zeta is not a number (which takes
    /// the sort); and the merge of sorted parts (empty ones too) equals one sort.
    #[test]
    fn the_overall_summary_from_the_rings_equals_one_sort() {
        let mut x = 7u64;
        let mut next = move || {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        for case in 0..4 {
            let n = 5000 + 997 * case;
            let truth: Vec<[f64; 3]> = (0..n)
                .map(|i| {
                    if case == 3 && i == 17 {
                        return [f64::NAN, 0.0, 1.0];
                    }
                    let (z, a) = (1.2 * next(), 6.3 * next());
                    [z.sin() * a.cos(), z.sin() * a.sin(), z.cos()]
                })
                .collect();
            // Every third error repeats an earlier one; every eleventh frame has none.
            let mut errs: Vec<Option<f64>> = Vec::with_capacity(n);
            for i in 0..n {
                let e = if i % 3 == 2 { errs[i / 2].unwrap_or(1e-4) } else { 1e-3 * next() };
                errs.push((i % 11 != 5).then_some(e));
            }
            let rep = accuracy_of("t", (0..n).map(|_| super::super::Status::Ok), &errs, &truth);
            let ok: Vec<f64> = errs.iter().flatten().copied().collect();
            let (a, b) = (rep.overall.unwrap(), error_stats(&ok).unwrap());
            let bits = |s: &ErrorStats| [s.mean_mrad, s.rms_mrad, s.p95_mrad, s.max_mrad].map(f64::to_bits);
            assert_eq!((a.n, bits(&a)), (b.n, bits(&b)), "case {case}");
            assert!(rep.by_angle.len() > 10, "case {case}: {} rings", rep.by_angle.len());
        }
        let all: Vec<f64> = (0..3000).map(|i| if i % 4 == 0 { 0.5 } else { next() }).collect();
        let mut parts: Vec<Vec<f64>> = vec![Vec::new(); 7];
        for (i, &v) in all.iter().enumerate() {
            parts[(i * 31 + i / 5) % 6].push(v);
        }
        for p in &mut parts {
            p.sort_by(f64::total_cmp);
        }
        let mut want = all.clone();
        want.sort_by(f64::total_cmp);
        assert_eq!(
            merge_sorted(parts).iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        assert!(merge_sorted(Vec::new()).is_empty());
    }

    #[test]
    fn a_report_without_ok_frames_names_its_map() {
        let dir = tempfile::tempdir().unwrap();
        let rep = accuracy("alg", &[], &[]);
        let e = write_report(dir.path(), &rep, &[], &[]).unwrap_err();
        assert!(matches!(e, ReportError::NoOkFrame(_)), "{e:?}");
        let map = dir.path().join("alg_fov_error_map.png");
        assert_eq!(e.to_string(), format!("{}: no ok frame to map", map.display()));
    }
}
