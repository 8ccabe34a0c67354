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

/// Statistics of `errs` \[rad\] in mrad ([`spread`]); `None` when empty.
pub fn error_stats(errs: &[f64]) -> Option<ErrorStats> {
    let mut v: Vec<f64> = errs.iter().map(|e| e * 1e3).collect();
    let s = spread(&mut v)?;
    Some(ErrorStats { n: v.len(), mean_mrad: s.mean, rms_mrad: s.rms, p95_mrad: s.p95, max_mrad: s.max })
}

/// Mean, RMS, nearest-rank 95th percentile and maximum of a set of errors, in their unit.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Spread {
    pub mean: f64,
    pub rms: f64,
    pub p95: f64,
    pub max: f64,
}

/// The [`Spread`] of `v` (reordered); `None` when empty. The mean and RMS sum in the given
/// order (a run's frame order); the percentile and the maximum are order statistics under
/// `total_cmp` found by selection, the elements a sort would put there, without a sort.
pub fn spread(v: &mut [f64]) -> Option<Spread> {
    let n = v.len();
    if n == 0 {
        return None;
    }
    let mean = v.iter().sum::<f64>() / n as f64;
    let rms = (v.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
    let max = v.iter().copied().max_by(f64::total_cmp)?;
    let rank = ((0.95 * n as f64).ceil() as usize).clamp(1, n);
    let (_, &mut p95, _) = v.select_nth_unstable_by(rank - 1, f64::total_cmp);
    Some(Spread { mean, rms, p95, max })
}

/// One ring of off-boresight angle.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AngleBin {
    pub zeta_lo_deg: f64,
    pub zeta_hi_deg: f64,
    pub stats: Option<ErrorStats>,
}

/// Width of the off-boresight rings of the report \[deg\].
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

/// Angular error of every ok frame against its truth `s0` \[rad\] (`atan2(|a×b|, a·b)`).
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

/// Every truth's off-boresight angle \[deg\], the rings' key of [`accuracy_of`]: a streamed run
/// finds them beside the fit, as soon as truth.csv is read, not in the summary's serial tail.
pub fn truth_zetas(truth: &[[f64; 3]]) -> Vec<f64> {
    truth.par_iter().map(zeta_deg).collect()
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
    accuracy_of(algorithm, results.iter().map(|r| r.status), &frame_errors(results, truth), &truth_zetas(truth))
}

/// [`accuracy`] from each frame's status and error alone (what a streamed run keeps), and its
/// truth's off-boresight angle ([`truth_zetas`]).
pub fn accuracy_of(
    algorithm: &str,
    statuses: impl IntoIterator<Item = super::Status>,
    errs: &[Option<f64>],
    zetas: &[f64],
) -> AccuracyReport {
    // Counted by status in an array, named once at the end (not a map entry per frame).
    let mut counts = [0usize; super::Status::ALL.len()];
    for s in statuses {
        counts[s as usize] += 1;
    }
    let frames = counts.iter().sum();
    let statuses = super::Status::ALL
        .iter()
        .filter(|&&s| counts[s as usize] > 0)
        .map(|&s| (s.as_str().to_string(), counts[s as usize]))
        .collect();
    let ok: Vec<f64> = errs.iter().flatten().copied().collect();
    // Each truth's ring once (not one pass over the set per ring); the rings keep the frame order.
    let top = zetas.iter().copied().fold(0.0, f64::max);
    let bins = ((top / BIN_DEG).floor() as usize + 1).max(1);
    let mut rings: Vec<Vec<f64>> = vec![Vec::new(); bins];
    for (e, &z) in errs.iter().zip(zetas) {
        if let (Some(e), Some(b)) = (e, ring_of(z, bins)) {
            rings[b].push(*e);
        }
    }
    let (overall, by_angle) = rayon::join(
        || error_stats(&ok),
        || {
            let ring = |(b, e): (usize, &Vec<f64>)| AngleBin {
                zeta_lo_deg: b as f64 * BIN_DEG,
                zeta_hi_deg: (b + 1) as f64 * BIN_DEG,
                stats: error_stats(e),
            };
            rings.par_iter().enumerate().map(ring).collect()
        },
    );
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

    /// Uniform numbers in `[0, 1)` from a fixed seed.
    fn lcg(seed: u64) -> impl FnMut() -> f64 {
        let mut x = seed;
        move || {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (x >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// Selection against a sort: the percentile and maximum the same elements, the sums (in
    /// another order) within rounding.
    #[test]
    fn error_stats_agree_with_a_sort() {
        let mut next = lcg(3);
        for n in [1, 2, 19, 20, 21, 40, 1000, 4099] {
            // Ties: every fourth error repeats one value.
            let errs: Vec<f64> = (0..n).map(|i| if i % 4 == 1 { 2e-4 } else { 1e-3 * next() }).collect();
            let st = error_stats(&errs).unwrap();
            let mut sorted: Vec<f64> = errs.iter().map(|e| e * 1e3).collect();
            sorted.sort_by(f64::total_cmp);
            let rank = ((0.95 * n as f64).ceil() as usize).clamp(1, n);
            assert_eq!(st.n, n);
            assert_eq!(st.p95_mrad.to_bits(), sorted[rank - 1].to_bits(), "n {n}");
            assert_eq!(st.max_mrad.to_bits(), sorted[n - 1].to_bits(), "n {n}");
            let mean = sorted.iter().sum::<f64>() / n as f64;
            let rms = (sorted.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
            assert!((st.mean_mrad - mean).abs() <= 1e-13 * mean, "n {n}: {} vs {mean}", st.mean_mrad);
            assert!((st.rms_mrad - rms).abs() <= 1e-13 * rms, "n {n}: {} vs {rms}", st.rms_mrad);
        }
        assert!(error_stats(&[]).is_none());
        // A NaN error sorts last under total_cmp: the maximum, as a sort would have it.
        assert!(error_stats(&[1e-3, f64::NAN, 2e-3]).unwrap().max_mrad.is_nan());
    }

    /// The summary against a direct count: statuses by word, the overall line equal to the
    /// statistics of every ok error in frame order, each ring holding the errors whose truth
    /// lies in it (a truth whose zeta is not a number in none).
    #[test]
    fn the_summary_counts_statuses_and_rings() {
        use super::super::Status;
        let mut next = lcg(7);
        for case in 0..3 {
            let n = 5000 + 997 * case;
            let truth: Vec<[f64; 3]> = (0..n)
                .map(|i| {
                    if case == 2 && i == 17 {
                        return [f64::NAN, 0.0, 1.0];
                    }
                    let (z, a) = (1.2 * next(), 6.3 * next());
                    [z.sin() * a.cos(), z.sin() * a.sin(), z.cos()]
                })
                .collect();
            let statuses: Vec<Status> = (0..n).map(|i| Status::ALL[(i * 7 + i / 13) % Status::ALL.len()]).collect();
            let errs: Vec<Option<f64>> = (0..n).map(|i| (statuses[i] == Status::Ok).then(|| 1e-3 * next())).collect();
            let rep = accuracy_of("t", statuses.iter().copied(), &errs, &truth_zetas(&truth));
            let mut want: BTreeMap<String, usize> = BTreeMap::new();
            for s in &statuses {
                *want.entry(s.as_str().to_string()).or_insert(0) += 1;
            }
            assert_eq!(rep.statuses, want, "case {case}");
            assert_eq!(rep.frames, n);
            let ok: Vec<f64> = errs.iter().flatten().copied().collect();
            assert_eq!(rep.overall, error_stats(&ok), "case {case}");
            assert!(rep.by_angle.len() > 10, "case {case}: {} rings", rep.by_angle.len());
            for b in &rep.by_angle {
                let inside: Vec<f64> = errs
                    .iter()
                    .zip(&truth)
                    .filter_map(|(e, t)| e.filter(|_| (b.zeta_lo_deg..b.zeta_hi_deg).contains(&zeta_deg(t))))
                    .collect();
                assert_eq!(b.stats, error_stats(&inside), "case {case}: ring {}", b.zeta_lo_deg);
            }
            let in_rings: usize = rep.by_angle.iter().filter_map(|b| b.stats.map(|s| s.n)).sum();
            assert_eq!(in_rings, ok.len() - usize::from(case == 2 && errs[17].is_some()), "case {case}");
        }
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
