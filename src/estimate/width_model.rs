//! Peak width model (thesis §3.2, eq 3.4–3.8): the Gaussian width sigma of each logical peak as an
//! even quartic of its position along the array, one curve per logical-peak family (x pair, y pair).
//!
//! `sigma(x) = a (x - x0)^4 + b (x - x0)^2 + c` \[px\] (eq 3.4), with `x` the position of the
//! family's *first* peak (m_x1 or m_y1) on chip 1's pixel scale (the pixel coordinate on chip 1;
//! on chip 2 it is `m + delta`, the position the peak would have on a gapless array — the two
//! agree when the sensor has no gaps). The second peak of a pair uses the first's curve shifted by
//! the pair spacing (eq 3.7/3.8, with eq 3.8's `sigma_y2(k, k0 + 2 L_y)` fix), so at one sun angle
//! both peaks of a pair have the same width. A constant width is the quartic with `a = b = 0`.
//!
//! File format (TOML, written by the calibration stage, read by `suncal estimate --width-model`):
//!
//! ```toml
//! # sigma(x) = a (x - x0)^4 + b (x - x0)^2 + c  [px], x = m_x1 (resp. m_y1) [px]
//! [x]
//! a = 1.30e-8
//! b = 7.24e-5
//! c = 0.974
//! x0 = 120.42
//! [y]
//! a = 0.0
//! b = 0.0
//! c = 1.15
//! x0 = 0.0
//! ```

use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;

/// Why a width-model file was rejected.
#[derive(Debug, Error)]
pub enum WidthModelError {
    /// The file could not be read.
    #[error("{file}: cannot read: {error}")]
    Io { file: String, error: std::io::Error },
    /// TOML syntax error, unknown or missing key.
    #[error("{file}: {message}")]
    Parse { file: String, message: String },
    /// The curve gives a width outside the physical range somewhere on the array.
    #[error("{file}: [{family}]: {message}")]
    Invalid { file: String, family: &'static str, message: String },
}

/// Smallest width a curve may give anywhere on the array \[px\].
pub const MIN_SIGMA_PX: f64 = 0.2;
/// Largest width a curve may give anywhere on the array \[px\].
pub const MAX_SIGMA_PX: f64 = 20.0;

/// Eq 3.4 for one family: `sigma(x) = a (x - x0)^4 + b (x - x0)^2 + c` \[px\].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Quartic {
    /// Quartic coefficient A [px^-3].
    pub a: f64,
    /// Quadratic coefficient B [px^-1].
    pub b: f64,
    /// Width at the minimum, C \[px\].
    pub c: f64,
    /// Position of the minimum, x0 \[px\].
    pub x0: f64,
}

impl Quartic {
    /// A constant width `sigma` \[px\].
    pub fn constant(sigma: f64) -> Quartic {
        Quartic { a: 0.0, b: 0.0, c: sigma, x0: 0.0 }
    }

    /// Eq 3.4 at `x`.
    pub fn sigma(&self, x: f64) -> f64 {
        let d2 = (x - self.x0) * (x - self.x0);
        (self.a * d2 + self.b) * d2 + self.c
    }

    /// Derivative of eq 3.4 with respect to `x`: `4 a (x - x0)^3 + 2 b (x - x0)`.
    pub fn slope(&self, x: f64) -> f64 {
        let d = x - self.x0;
        (4.0 * self.a * d * d + 2.0 * self.b) * d
    }

    /// Coefficients as the shaders read them: `(a, b, c, x0)`.
    pub fn to_f32(&self) -> [f32; 4] {
        [self.a as f32, self.b as f32, self.c as f32, self.x0 as f32]
    }

    /// Smallest and largest width over `x` in `[lo, hi]` (endpoints and the stationary points).
    pub fn range(&self, lo: f64, hi: f64) -> (f64, f64) {
        let mut xs = vec![lo, hi];
        if (lo..=hi).contains(&self.x0) {
            xs.push(self.x0);
        }
        // Other stationary points: 4 a d^2 + 2 b = 0.
        if self.a != 0.0 && -self.b / (2.0 * self.a) > 0.0 {
            let d = (-self.b / (2.0 * self.a)).sqrt();
            xs.extend([self.x0 - d, self.x0 + d].into_iter().filter(|x| (lo..=hi).contains(x)));
        }
        xs.iter().map(|&x| self.sigma(x)).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), s| (a.min(s), b.max(s)))
    }
}

/// The width model: one eq 3.4 curve per logical-peak family.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WidthModel {
    /// The x pair (m_x1, m_x2).
    pub x: Quartic,
    /// The y pair (m_y1, m_y2).
    pub y: Quartic,
}

/// The thesis' constant NLSQ width (Table 3.2, "sigma 1.15").
pub const DEFAULT_SIGMA_PX: f64 = 1.15;

impl Default for WidthModel {
    fn default() -> Self {
        WidthModel::constant(DEFAULT_SIGMA_PX)
    }
}

impl WidthModel {
    /// The same constant width for every peak.
    pub fn constant(sigma: f64) -> WidthModel {
        WidthModel { x: Quartic::constant(sigma), y: Quartic::constant(sigma) }
    }

    /// The curve of family `f` (0 = x, 1 = y).
    pub fn family(&self, f: usize) -> &Quartic {
        if f == 0 {
            &self.x
        } else {
            &self.y
        }
    }

    /// Whether both curves are constant.
    pub fn is_constant(&self) -> bool {
        [self.x, self.y].iter().all(|q| q.a == 0.0 && q.b == 0.0)
    }

    /// Check that both curves stay within [`MIN_SIGMA_PX`, `MAX_SIGMA_PX`] for first-peak
    /// positions over the whole array, `x` in `[-1, pixels]`.
    pub fn validate(&self, pixels: u32) -> Result<(), (&'static str, String)> {
        for (name, q) in [("x", &self.x), ("y", &self.y)] {
            if ![q.a, q.b, q.c, q.x0].iter().all(|v| v.is_finite()) {
                return Err((name, "coefficients must be finite".into()));
            }
            let (lo, hi) = (-1.0, pixels as f64);
            let (smin, smax) = q.range(lo, hi);
            if !(smin >= MIN_SIGMA_PX && smax <= MAX_SIGMA_PX) {
                return Err((
                    name,
                    format!(
                        "sigma ranges over {smin:.3} .. {smax:.3} px on the array; it must stay within \
                         [{MIN_SIGMA_PX}, {MAX_SIGMA_PX}] px"
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Parse and validate TOML text; `file` names it in errors.
    pub fn parse(text: &str, file: &str, pixels: u32) -> Result<WidthModel, WidthModelError> {
        let m: WidthModel = toml::from_str(text).map_err(|e| {
            let line = e.span().map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
            let msg = e.message().split_whitespace().collect::<Vec<_>>().join(" ");
            let message = match line {
                Some(l) => format!("line {l}: {msg}"),
                None => msg,
            };
            WidthModelError::Parse { file: file.to_string(), message }
        })?;
        m.validate(pixels).map_err(|(family, message)| WidthModelError::Invalid {
            file: file.into(),
            family,
            message,
        })?;
        Ok(m)
    }

    /// Read and validate a width-model file.
    pub fn load(path: &Path, pixels: u32) -> Result<WidthModel, WidthModelError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|source| WidthModelError::Io { file: file.clone(), error: source })?;
        WidthModel::parse(&text, &file, pixels)
    }

    /// The TOML text of this model, with the format's comment.
    pub fn to_toml(&self) -> String {
        let q = |name: &str, q: &Quartic| {
            format!("[{name}]\na = {:?}\nb = {:?}\nc = {:?}\nx0 = {:?}\n", q.a, q.b, q.c, q.x0)
        };
        format!(
            "# suncal width model (thesis eq 3.4): sigma(x) = a (x - x0)^4 + b (x - x0)^2 + c [px]\n\
             # x = the family's first peak (m_x1, m_y1) on chip 1's pixel scale; the pair's second\n\
             # peak uses the curve shifted by the pair spacing (eq 3.7/3.8).\n{}{}",
            q("x", &self.x),
            q("y", &self.y)
        )
    }
}

/// Fit eq 3.4 to `(x, sigma)` samples by least squares (eq 3.5/3.6, with the squares eq 3.6
/// drops): for fixed `x0` the model is linear in `(a, b, c)`, so `x0` is found by a golden-section
/// search of the linear fit's residual over the sample range, after a coarse scan. Returns `None`
/// with fewer than four samples or a singular fit.
pub fn fit_quartic(samples: &[(f64, f64)]) -> Option<Quartic> {
    if samples.len() < 4 {
        return None;
    }
    let (lo, hi) = samples.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), s| (a.min(s.0), b.max(s.0)));
    let cost = |x0: f64| linear_fit(samples, x0).map(|(_, c)| c).unwrap_or(f64::INFINITY);
    let steps = 64;
    let grid = |i: usize| lo + (hi - lo) * i as f64 / steps as f64;
    let best = (0..=steps).min_by(|&i, &j| cost(grid(i)).total_cmp(&cost(grid(j))))?;
    let (mut a, mut b) = (grid(best.saturating_sub(1)), grid((best + 1).min(steps)));
    let g = (5f64.sqrt() - 1.0) / 2.0;
    for _ in 0..80 {
        let (c, d) = (b - g * (b - a), a + g * (b - a));
        if cost(c) < cost(d) {
            b = d;
        } else {
            a = c;
        }
    }
    let x0 = 0.5 * (a + b);
    linear_fit(samples, x0).map(|(q, _)| q)
}

/// Least squares `(a, b, c)` for fixed `x0` and the residual sum of squares.
fn linear_fit(samples: &[(f64, f64)], x0: f64) -> Option<(Quartic, f64)> {
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    let mut v = nalgebra::Vector3::<f64>::zeros();
    // Scale the basis so the normal equations stay well conditioned over a 256-pixel array.
    let scale = 100.0;
    for &(x, s) in samples {
        let d2 = ((x - x0) / scale).powi(2);
        let row = nalgebra::Vector3::new(d2 * d2, d2, 1.0);
        m += row * row.transpose();
        v += row * s;
    }
    let sol = m.cholesky()?.solve(&v);
    let q = Quartic { a: sol[0] / scale.powi(4), b: sol[1] / scale.powi(2), c: sol[2], x0 };
    let rss = samples.iter().map(|&(x, s)| (q.sigma(x) - s).powi(2)).sum();
    Some((q, rss))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Table 3.1 of the thesis.
    const TABLE_3_1: Quartic = Quartic { a: 1.30e-8, b: 7.24e-5, c: 0.974, x0: 120.42 };

    #[test]
    fn slope_matches_finite_difference() {
        for x in [0.0, 50.0, 120.42, 200.0, 255.0] {
            let h = 1e-4;
            let fd = (TABLE_3_1.sigma(x + h) - TABLE_3_1.sigma(x - h)) / (2.0 * h);
            assert!((fd - TABLE_3_1.slope(x)).abs() < 1e-9, "{x}: {fd} vs {}", TABLE_3_1.slope(x));
        }
    }

    #[test]
    fn toml_round_trip() {
        let m = WidthModel { x: TABLE_3_1, y: Quartic::constant(1.2) };
        let back = WidthModel::parse(&m.to_toml(), "w.toml", 256).unwrap();
        assert_eq!(back, m);
    }

    #[test]
    fn bad_files_are_one_line_errors() {
        let ok = WidthModel::constant(1.0).to_toml();
        let cases = [
            (ok.replace("x0 = 0.0\n[y]", "x0 = 0.0\nz = 1\n[y]"), "unknown field `z`"),
            (ok.replace("c = 1.0\nx0 = 0.0\n[y]", "x0 = 0.0\n[y]"), "missing field `c`"),
            (ok.replacen("c = 1.0", "c = -1.0", 1), "[x]: sigma ranges"),
            (ok.replacen("a = 0.0", "a = 1.0", 2), "must stay within"),
            (ok.replacen("c = 1.0", "c = nan", 1), "finite"),
        ];
        for (text, want) in cases {
            let e = WidthModel::parse(&text, "w.toml", 256).unwrap_err().to_string();
            assert!(e.contains(want) && e.starts_with("w.toml") && !e.contains('\n'), "{want}: {e}");
        }
    }

    #[test]
    fn quartic_fit_recovers_table_3_1() {
        let samples: Vec<(f64, f64)> = (0..200).map(|i| (10.0 + i as f64 * 1.2, 0.0)).collect();
        let samples: Vec<(f64, f64)> = samples.iter().map(|&(x, _)| (x, TABLE_3_1.sigma(x))).collect();
        let q = fit_quartic(&samples).unwrap();
        for x in [10.0, 60.0, 120.0, 180.0, 248.0] {
            assert!((q.sigma(x) - TABLE_3_1.sigma(x)).abs() < 1e-6, "{x}: {q:?}");
        }
        assert!((q.x0 - TABLE_3_1.x0).abs() < 0.05, "{q:?}");
        assert!(fit_quartic(&samples[..3]).is_none());
    }

    #[test]
    fn range_finds_interior_minimum() {
        let (lo, hi) = TABLE_3_1.range(0.0, 256.0);
        assert!((lo - 0.974).abs() < 1e-12 && hi > 2.0, "{lo} {hi}");
        let w = Quartic { a: -1e-8, b: 1e-4, c: 1.0, x0: 100.0 };
        let (lo, hi) = w.range(0.0, 300.0);
        assert!((hi - 1.25).abs() < 1e-9 && lo == w.sigma(300.0), "{lo} {hi}");
    }
}
