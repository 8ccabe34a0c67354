//! Sun-sensor observation models (thesis §5.2.3, eq 5.34–5.37): the generic sensor (zero-mean
//! noise, sigma = 0.07°) and the SS-411 model (a spatially varying bias from a field-of-view
//! error map, plus sigma = 0.005° noise).
//!
//! ## Noise (eq 5.35, 5.37)
//! The observed vector is the true one turned by `θ ~ N(0, σ²)` about a random axis
//! perpendicular to it (uniform in azimuth): a unit vector at angle `|θ|` from the truth, so
//! `|s_obs - s| = sqrt(2 (1 - cos θ))` exactly as eq 5.35 states. Each tangent axis then
//! carries variance `σ²/2`.
//!
//! ## Bias maps (eq 5.36)
//! A [`BiasMap`] holds error vectors `e = s_est - s_true` (sensor frame = body frame, boresight
//! +z) on a regular grid in azimuthal-equidistant coordinates `p = ζ (cos α, sin α)` (ζ off
//! boresight, α azimuth from +x toward +y, radians) and interpolates them with Catmull–Rom
//! (Keys, a = -1/2) bicubic splines: C¹, exact for quadratic fields. A biased measurement is
//! `normalize(s + e(s))`, then noise. Sources:
//! - [`BiasMap::from_mismatch`]: the built-in default. A "true" sensor differs from the nominal
//!   model the estimator uses, and `e(s) = nominal.inverse(truth.forward(s)) - s`.
//! - [`BiasMap::load_csv`]: a calibration's error map, scattered or gridded, resampled by
//!   moving least squares (local weighted linear fit; exact for linear fields).

use super::dynamics::Vec3;
use super::observe::tangent_basis;
use super::SensorModelError;
use crate::io::{num, read_csv, write_csv};
use crate::sensor::geometry::sun_from_angles;
use crate::Sensor;

type Result<T> = std::result::Result<T, SensorModelError>;

/// `return Err(SensorModelError::Invalid(format!(...)))`.
macro_rules! invalid {
    ($($t:tt)*) => { return Err(SensorModelError::Invalid(format!($($t)*))) };
}
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use std::sync::Arc;

/// The generic sensor's noise, §5.4 \[deg\].
pub const GENERIC_SIGMA_DEG: f64 = 0.07;
/// The SS-411 model's image-to-image noise, §5.5 \[deg\].
pub const SS411_SIGMA_DEG: f64 = 0.005;
/// Grid spacing of the built-in and resampled bias maps \[deg\].
pub const MAP_SPACING_DEG: f64 = 1.0;

/// The built-in model mismatch behind the default SS-411 bias map: the "true" sensor is the
/// embedded SS-411 with these three parameters changed; the estimator uses the embedded
/// values (n = 1.51, no gaps).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Mismatch {
    /// True longitudinal chip gap \[m\] (nominal 0).
    pub gap_long: f64,
    /// True transverse chip gap \[m\] (nominal 0).
    pub gap_trans: f64,
    /// True refraction index of the mask glass (nominal 1.51).
    pub n_glass: f64,
}

impl Default for Mismatch {
    fn default() -> Self {
        Mismatch { gap_long: 30e-6, gap_trans: 10e-6, n_glass: 1.49 }
    }
}

impl Mismatch {
    /// The true sensor: the embedded default with the mismatched parameters.
    pub fn truth(&self) -> Sensor {
        let mut s = Sensor::ss411();
        s.gap_long = self.gap_long;
        s.gap_trans = self.gap_trans;
        s.n_glass = self.n_glass;
        s
    }
}

/// A sun-sensor observation model.
#[derive(Debug, Clone)]
pub enum SensorModel {
    /// Zero-mean noise only (eq 5.35).
    Generic {
        /// Angular noise standard deviation \[rad\].
        sigma: f64,
    },
    /// A field-of-view bias map plus noise (eq 5.36, 5.37).
    Biased {
        /// Angular noise standard deviation \[rad\].
        sigma: f64,
        /// The bias map.
        map: Arc<BiasMap>,
        /// Where the map came from (for outputs).
        source: String,
    },
}

impl SensorModel {
    /// The generic sensor of §5.4 (sigma = 0.07°).
    pub fn generic() -> SensorModel {
        SensorModel::Generic { sigma: GENERIC_SIGMA_DEG.to_radians() }
    }

    /// The SS-411 model of §5.5 with the built-in mismatch map (sigma = 0.005°).
    pub fn ss411() -> SensorModel {
        let m = Mismatch::default();
        let map = BiasMap::from_mismatch(&m.truth(), &Sensor::ss411(), MAP_SPACING_DEG.to_radians());
        let source = format!(
            "built-in: truth gap_long={} m, gap_trans={} m, n_glass={} vs the embedded nominal SS-411",
            m.gap_long, m.gap_trans, m.n_glass
        );
        SensorModel::Biased { sigma: SS411_SIGMA_DEG.to_radians(), map: Arc::new(map), source }
    }

    /// `generic`, `ss411`, a bias-map CSV or a sensor TOML taken as the truth against the
    /// embedded nominal SS-411 (its mismatch defines the map). Noise: `sigma_deg`, else the
    /// model's own (0.07° generic, 0.005° otherwise).
    pub fn from_spec(spec: &str, sigma_deg: Option<f64>) -> Result<SensorModel> {
        let mut model = match spec {
            "generic" => SensorModel::generic(),
            "ss411" => SensorModel::ss411(),
            path if path.ends_with(".toml") => SensorModel::from_sensor_files(path, None)?,
            path => {
                let map = BiasMap::load_csv(path, MAP_SPACING_DEG.to_radians())?;
                SensorModel::Biased { sigma: SS411_SIGMA_DEG.to_radians(), map: Arc::new(map), source: path.into() }
            }
        };
        if let Some(d) = sigma_deg {
            if !(d.is_finite() && d >= 0.0) {
                invalid!("--sigma-deg must be a finite angle >= 0, got {d}");
            }
            match &mut model {
                SensorModel::Generic { sigma } | SensorModel::Biased { sigma, .. } => *sigma = d.to_radians(),
            }
        }
        Ok(model)
    }

    /// The mismatch model of two sensor files: `truth` is the sensor that makes the peaks,
    /// `nominal` the model the estimator inverts (the embedded SS-411 when `None`), e.g. a
    /// manufactured sensor and its calibration. Noise 0.005°.
    pub fn from_sensor_files(truth: &str, nominal: Option<&str>) -> Result<SensorModel> {
        let load = |p: &str| crate::sensor::load_sensor(std::path::Path::new(p));
        let t = load(truth)?;
        let (n, nname) = match nominal {
            Some(p) => (load(p)?, p.to_string()),
            None => (Sensor::ss411(), "the embedded nominal SS-411".to_string()),
        };
        let map = BiasMap::from_mismatch(&t, &n, MAP_SPACING_DEG.to_radians());
        let source = format!("{truth}: truth sensor vs {nname}");
        Ok(SensorModel::Biased { sigma: SS411_SIGMA_DEG.to_radians(), map: Arc::new(map), source })
    }

    /// The same model with its bias map scaled by `f` (0: noise only). Generic: unchanged.
    pub fn with_bias_scale(&self, f: f64) -> SensorModel {
        match self {
            SensorModel::Generic { .. } => self.clone(),
            SensorModel::Biased { sigma, map, source } => SensorModel::Biased {
                sigma: *sigma,
                map: Arc::new(map.scaled(f)),
                source: if f == 1.0 { source.clone() } else { format!("{source}, scaled by {f}") },
            },
        }
    }

    /// Short name for file names: `generic` or `ss411` (any biased model).
    pub fn kind(&self) -> &'static str {
        match self {
            SensorModel::Generic { .. } => "generic",
            SensorModel::Biased { .. } => "ss411",
        }
    }

    /// A one-line description.
    pub fn describe(&self) -> String {
        match self {
            SensorModel::Generic { sigma } => format!("generic, sigma {:.4} deg, no bias", sigma.to_degrees()),
            SensorModel::Biased { sigma, source, .. } => {
                format!("biased, sigma {:.4} deg, bias map {source}", sigma.to_degrees())
            }
        }
    }

    /// The noise standard deviation \[rad\].
    pub fn sigma(&self) -> f64 {
        match self {
            SensorModel::Generic { sigma } | SensorModel::Biased { sigma, .. } => *sigma,
        }
    }

    /// The bias map, if any.
    pub fn map(&self) -> Option<&BiasMap> {
        match self {
            SensorModel::Generic { .. } => None,
            SensorModel::Biased { map, .. } => Some(map),
        }
    }

    /// The noise-free reading for true direction `s` (unit): `s` itself, or `normalize(s + e(s))`.
    /// `None` when the sun is outside the map's field of view.
    pub fn reading(&self, s: &Vec3) -> Option<Vec3> {
        match self {
            SensorModel::Generic { .. } => Some(*s),
            SensorModel::Biased { map, .. } => map.eval(s).map(|e| (s + e).normalize()),
        }
    }

    /// One measurement of the unit direction `s`: the reading turned by random noise.
    pub fn measure<R: Rng + ?Sized>(&self, s: &Vec3, rng: &mut R) -> Option<Vec3> {
        self.reading(s).map(|r| random_tilt(&r, self.sigma(), rng))
    }
}

/// Eq 5.35/5.37: turn the unit vector `s` by `θ ~ N(0, σ²)` about a random axis perpendicular to
/// it (azimuth uniform on [0, 2π)). The result is a unit vector with `|result - s| = 2 |sin(θ/2)|`.
pub fn random_tilt<R: Rng + ?Sized>(s: &Vec3, sigma: f64, rng: &mut R) -> Vec3 {
    let n: f64 = StandardNormal.sample(rng);
    let theta = sigma * n;
    let alpha: f64 = rng.random::<f64>() * std::f64::consts::TAU;
    let e = tangent_basis(s);
    let u = e.column(0) * alpha.cos() + e.column(1) * alpha.sin();
    (s * theta.cos() + u * theta.sin()).normalize()
}

/// Azimuthal-equidistant coordinates `ζ (cos α, sin α)` of a direction (need not be unit).
pub fn fov_coords(s: &Vec3) -> [f64; 2] {
    let rho = s.x.hypot(s.y);
    let zeta = rho.atan2(s.z);
    if rho == 0.0 {
        return [0.0, 0.0];
    }
    [zeta * s.x / rho, zeta * s.y / rho]
}

/// The unit direction at azimuthal-equidistant coordinates `p`.
pub fn fov_direction(p: [f64; 2]) -> Vec3 {
    let zeta = p[0].hypot(p[1]);
    let s = sun_from_angles(zeta, p[1].atan2(p[0]));
    Vec3::new(s[0], s[1], s[2])
}

/// Catmull–Rom (Keys a = -1/2) weights for the four nodes around fractional offset `f`.
fn keys_weights(f: f64) -> [f64; 4] {
    let (f2, f3) = (f * f, f * f * f);
    [0.5 * (-f3 + 2.0 * f2 - f), 0.5 * (3.0 * f3 - 5.0 * f2 + 2.0), 0.5 * (-3.0 * f3 + 4.0 * f2 + f), 0.5 * (f3 - f2)]
}

/// A field-of-view error map on a regular grid (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct BiasMap {
    /// Field-of-view half angle: evaluation beyond it returns `None` [rad].
    fov: f64,
    /// Node spacing [rad].
    step: f64,
    /// Nodes per side; node `i` sits at `(i - (n-1)/2) step`.
    n: usize,
    /// Error vectors, row-major: index `j * n + i` for `(x_i, y_j)`.
    nodes: Vec<Vec3>,
}

impl BiasMap {
    /// Grid geometry for a field of view: two spare rings beyond it for the spline stencil.
    fn grid(fov: f64, step: f64) -> (usize, f64) {
        let half = (fov / step).ceil() as usize + 2;
        (2 * half + 1, half as f64 * step)
    }

    /// Node coordinates.
    fn node_p(&self, i: usize, j: usize) -> [f64; 2] {
        let c = (self.n - 1) as f64 / 2.0;
        [(i as f64 - c) * self.step, (j as f64 - c) * self.step]
    }

    /// Sample `f` (direction → error vector, `None` where undefined) at every node ahead of the
    /// horizon (ζ < 90°); undefined nodes are filled from their neighbours (`fill_holes`).
    pub fn from_fn(fov: f64, step: f64, f: impl Fn(&Vec3) -> Option<Vec3>) -> BiasMap {
        let (n, _) = Self::grid(fov, step);
        let mut map = BiasMap { fov, step, n, nodes: vec![Vec3::zeros(); n * n] };
        let mut known = vec![false; n * n];
        for j in 0..n {
            for i in 0..n {
                let p = map.node_p(i, j);
                if p[0].hypot(p[1]) < std::f64::consts::FRAC_PI_2 {
                    if let Some(e) = f(&fov_direction(p)) {
                        map.nodes[j * n + i] = e;
                        known[j * n + i] = true;
                    }
                }
            }
        }
        fill_holes(&mut map.nodes, &mut known, n);
        map
    }

    /// The map of a model mismatch: `e(s) = nominal.inverse(truth.forward(s)) - s` over the true
    /// sensor's field of view. Directions whose peaks fall off the array or into the true chip
    /// gap have no reading and are filled from neighbours.
    pub fn from_mismatch(truth: &Sensor, nominal: &Sensor, step: f64) -> BiasMap {
        BiasMap::from_fn(truth.fov_half_angle(), step, |s| mismatch_error(truth, nominal, s))
    }

    /// Resample scattered error vectors `(true direction, e)` onto the grid by moving least
    /// squares: at each node a weighted linear fit to the `k = 12` nearest samples (Gaussian
    /// weights, width = distance to the 12th), falling back to the weighted mean where the
    /// samples are collinear. Needs at least 3 samples.
    pub fn from_scattered(samples: &[(Vec3, Vec3)], fov: f64, step: f64) -> Result<BiasMap> {
        if samples.len() < 3 {
            invalid!("a bias map needs at least 3 samples, got {}", samples.len());
        }
        let pts: Vec<([f64; 2], Vec3)> = samples.iter().map(|(s, e)| (fov_coords(s), *e)).collect();
        Ok(BiasMap::from_fn(fov, step, |s| Some(mls_fit(&pts, fov_coords(s), 12))))
    }

    /// Load a calibration's error map from CSV. Columns: the true direction as `s0x,s0y,s0z`
    /// (sensor frame, need not be unit) or as `zeta_deg,azimuth_deg`, and the error vector
    /// `ex,ey,ez = s_est - s_true`; other columns are ignored. Field of view: the largest ζ in
    /// the file. Resampled with [`BiasMap::from_scattered`] at `step` \[rad\].
    pub fn load_csv(path: &str, step: f64) -> Result<BiasMap> {
        // One line: the I/O error already names the file and its cause.
        let t = read_csv(path).map_err(SensorModelError::BiasMapRead)?;
        let dirs: Vec<Vec3> = if t.has_column("s0x") {
            t.f64_columns(["s0x", "s0y", "s0z"])?.into_iter().map(|v| Vec3::new(v[0], v[1], v[2])).collect()
        } else if t.has_column("zeta_deg") {
            let za = t.f64_columns(["zeta_deg", "azimuth_deg"])?;
            za.into_iter()
                .map(|[z, a]| {
                    let s = sun_from_angles(z.to_radians(), a.to_radians());
                    Vec3::new(s[0], s[1], s[2])
                })
                .collect()
        } else {
            invalid!("{path}: a bias map needs columns s0x,s0y,s0z or zeta_deg,azimuth_deg (and ex,ey,ez)");
        };
        let errs = t.f64_columns(["ex", "ey", "ez"])?;
        let mut samples = Vec::with_capacity(dirs.len());
        for (row, (d, e)) in dirs.iter().zip(errs).enumerate() {
            if d.norm() == 0.0 || d.z <= 0.0 {
                invalid!("{path}: row {}: direction must point ahead of the sensor (s0z > 0)", row + 1);
            }
            samples.push((d.normalize(), Vec3::new(e[0], e[1], e[2])));
        }
        let fov = samples.iter().map(|(s, _)| s.x.hypot(s.y).atan2(s.z)).fold(0.0, f64::max);
        if fov <= 0.0 {
            invalid!("{path}: all directions are on the boresight; the map has no extent");
        }
        BiasMap::from_scattered(&samples, fov, step)
            .map_err(|e| SensorModelError::Invalid(format!("{path}: building the bias map: {e}")))
    }

    /// Write the map's nodes inside the field of view as CSV:
    /// `s0x,s0y,s0z,zeta_deg,azimuth_deg,ex,ey,ez` (readable by [`BiasMap::load_csv`]).
    pub fn write_csv(&self, path: &str) -> Result<()> {
        let mut rows = Vec::new();
        for j in 0..self.n {
            for i in 0..self.n {
                let p = self.node_p(i, j);
                let zeta = p[0].hypot(p[1]);
                if zeta > self.fov + 1e-12 {
                    continue;
                }
                let (s, e) = (fov_direction(p), self.nodes[j * self.n + i]);
                let mut r: Vec<String> = [s.x, s.y, s.z].map(num).into();
                r.extend([num(zeta.to_degrees()), num(p[1].atan2(p[0]).to_degrees())]);
                r.extend([e.x, e.y, e.z].map(num));
                rows.push(r);
            }
        }
        write_csv(path, &["s0x", "s0y", "s0z", "zeta_deg", "azimuth_deg", "ex", "ey", "ez"], rows)?;
        Ok(())
    }

    /// The map with every error vector multiplied by `f`.
    pub fn scaled(&self, f: f64) -> BiasMap {
        BiasMap { nodes: self.nodes.iter().map(|e| e * f).collect(), ..self.clone() }
    }

    /// Field-of-view half angle \[rad\].
    pub fn fov(&self) -> f64 {
        self.fov
    }

    /// Interpolated error vector at direction `s` (Catmull–Rom bicubic); `None` beyond the FOV.
    pub fn eval(&self, s: &Vec3) -> Option<Vec3> {
        let p = fov_coords(s);
        if p[0].hypot(p[1]) > self.fov || !p.iter().all(|v| v.is_finite()) {
            return None;
        }
        let c = (self.n - 1) as f64 / 2.0;
        let (u, v) = (p[0] / self.step + c, p[1] / self.step + c);
        let (i0, j0) = (u.floor(), v.floor());
        let (wx, wy) = (keys_weights(u - i0), keys_weights(v - j0));
        let clamp = |k: f64| (k.max(0.0) as usize).min(self.n - 1);
        let mut e = Vec3::zeros();
        for (b, wyb) in wy.iter().enumerate() {
            let j = clamp(j0 + b as f64 - 1.0);
            for (a, wxa) in wx.iter().enumerate() {
                let i = clamp(i0 + a as f64 - 1.0);
                e += self.nodes[j * self.n + i] * (wxa * wyb);
            }
        }
        Some(e)
    }

    /// Sample points for a plot: `(ζ cos α, ζ sin α)` in degrees and `|e|` \[rad\], every node
    /// inside the field of view.
    pub fn magnitude_points(&self) -> Vec<(f64, f64, f64)> {
        let mut out = Vec::new();
        for j in 0..self.n {
            for i in 0..self.n {
                let p = self.node_p(i, j);
                if p[0].hypot(p[1]) <= self.fov {
                    out.push((p[0].to_degrees(), p[1].to_degrees(), self.nodes[j * self.n + i].norm()));
                }
            }
        }
        out
    }

    /// Mean and largest `|e|` over the nodes inside the field of view \[rad\].
    pub fn magnitude_stats(&self) -> (f64, f64) {
        let m = self.magnitude_points();
        let mean = m.iter().map(|p| p.2).sum::<f64>() / m.len().max(1) as f64;
        (mean, m.iter().map(|p| p.2).fold(0.0, f64::max))
    }
}

/// The error of one direction under a model mismatch: `nominal.inverse(truth.forward(s)) - s`.
pub fn mismatch_error(truth: &Sensor, nominal: &Sensor, s: &Vec3) -> Option<Vec3> {
    let peaks = truth.forward([s.x, s.y, s.z]).ok()?;
    let est = nominal.inverse(peaks.positions()).ok()?;
    Some(Vec3::new(est[0], est[1], est[2]) - s)
}

/// Fill unknown grid nodes, ring by ring, with the mean of their known 8-neighbours.
fn fill_holes(nodes: &mut [Vec3], known: &mut [bool], n: usize) {
    loop {
        let mut updates = Vec::new();
        for j in 0..n {
            for i in 0..n {
                if known[j * n + i] {
                    continue;
                }
                let (mut sum, mut cnt) = (Vec3::zeros(), 0usize);
                for dj in -1i64..=1 {
                    for di in -1i64..=1 {
                        let (ii, jj) = (i as i64 + di, j as i64 + dj);
                        if ii >= 0
                            && jj >= 0
                            && (ii as usize) < n
                            && (jj as usize) < n
                            && known[jj as usize * n + ii as usize]
                        {
                            sum += nodes[jj as usize * n + ii as usize];
                            cnt += 1;
                        }
                    }
                }
                if cnt > 0 {
                    updates.push((j * n + i, sum / cnt as f64));
                }
            }
        }
        if updates.is_empty() {
            return;
        }
        for (k, v) in updates {
            nodes[k] = v;
            known[k] = true;
        }
    }
}

/// Moving-least-squares value at `q` from the `k` nearest of `pts` (brute force search).
fn mls_fit(pts: &[([f64; 2], Vec3)], q: [f64; 2], k: usize) -> Vec3 {
    let mut d: Vec<(f64, usize)> =
        pts.iter().enumerate().map(|(i, (p, _))| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2), i)).collect();
    let k = k.min(d.len());
    d.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
    let near = &d[..k];
    let h2 = near.iter().map(|x| x.0).fold(0.0, f64::max).max(1e-18);
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut atb = nalgebra::Matrix3::<f64>::zeros(); // columns: x, y, z error components
    let (mut wsum, mut wmean) = (0.0, Vec3::zeros());
    for &(d2, i) in near {
        let w = (-d2 / h2).exp();
        let (p, e) = &pts[i];
        let a = nalgebra::Vector3::new(1.0, p[0] - q[0], p[1] - q[1]);
        ata += a * a.transpose() * w;
        atb += a * e.transpose() * w;
        wsum += w;
        wmean += e * w;
    }
    // The constant term of the local linear fit is the value at q.
    let scale = ata.norm();
    match ata.cholesky() {
        Some(ch) if ch.l().diagonal().min() > 1e-9 * scale.sqrt() => {
            let coef = ch.solve(&atb);
            Vec3::new(coef[(0, 0)], coef[(0, 1)], coef[(0, 2)])
        }
        _ => wmean / wsum,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_weights_reproduce_quadratics() {
        // Σ w_k = 1, Σ w_k k = f, Σ w_k k² = f² for nodes at -1, 0, 1, 2.
        for f in [0.0, 0.13, 0.5, 0.77, 0.999] {
            let w = keys_weights(f);
            let m = |p: i32| w.iter().enumerate().map(|(k, wk)| wk * (k as f64 - 1.0).powi(p)).sum::<f64>();
            assert!((m(0) - 1.0).abs() < 1e-15 && (m(1) - f).abs() < 1e-15 && (m(2) - f * f).abs() < 1e-14);
        }
    }

    #[test]
    fn fov_coords_round_trip() {
        for (z, a) in [(0.3, 0.2), (1.2, -2.0), (0.0, 0.0), (1e-9, 1.0)] {
            let s = sun_from_angles(z, a);
            let v = Vec3::new(s[0], s[1], s[2]);
            let back = fov_direction(fov_coords(&v));
            assert!((back - v).norm() < 1e-15, "{z} {a}");
        }
    }

    #[test]
    fn bias_map_errors_name_their_file() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("none.csv");
        let e = BiasMap::load_csv(missing.to_str().unwrap(), 0.05).unwrap_err();
        assert!(matches!(e, SensorModelError::BiasMapRead(_)), "{e:?}");
        assert!(e.to_string().starts_with(&format!("bias map {}: ", missing.display())), "{e}");
        let few = dir.path().join("few.csv");
        std::fs::write(&few, "zeta_deg,azimuth_deg,ex,ey,ez\n10,0,0,0,0\n20,90,0,0,0\n").unwrap();
        let f = few.to_str().unwrap();
        let e = BiasMap::load_csv(f, 0.05).unwrap_err().to_string();
        assert_eq!(e, format!("{f}: building the bias map: a bias map needs at least 3 samples, got 2"));
    }
}
