//! The sweep specification (TOML): which sensor, which field points, what each point runs, and
//! which sensor keys vary how. Parsed with `deny_unknown_fields` so a misspelt key is an error
//! naming its line; every entry is then checked and resolved into [`Spec`], the form the
//! manifest records and the shards compare.

use super::keys::{self, KeyKind};
use super::SweepError;
use crate::estimate::Algorithm;
use crate::sensor::Sensor;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Most sweep points one spec may make (a million points of a few hundred frames is weeks of
/// CPU; the design itself stays in memory on every shard).
pub const MAX_POINTS: usize = 1_000_000;

/// How the varied keys are combined into points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Design {
    /// The Cartesian product of every entry's values (first entry slowest).
    #[default]
    Grid,
    /// One at a time: the base sensor, then each entry's values with the others at the base.
    Oat,
    /// Independent draws (Monte Carlo).
    Random,
    /// Latin hypercube: each entry's range cut into `draws` strata, one draw in each.
    Lhs,
    /// Saltelli's scheme on a scrambled Sobol sequence, for Sobol sensitivity indices:
    /// `draws` base samples, `draws × (k + 2)` points.
    Sobol,
}

/// The field points of a set: an annulus set, one cone, or a CSV of sun vectors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct PointsSpec {
    /// Number of field points (annulus set or cone).
    pub count: Option<usize>,
    /// Annuli of the annulus set (eq 2.35–2.39).
    pub annuli: Option<usize>,
    /// Edge of the annulus set, zeta_max \[deg\].
    pub fov_deg: Option<f64>,
    /// All points on one cone this far off boresight \[deg\], evenly in azimuth.
    pub cone_deg: Option<f64>,
    /// Sun vectors (CSV id,s0x,s0y,s0z, sensor frame), relative to the spec file.
    pub sun: Option<PathBuf>,
    /// Turn the points about the boresight \[deg\] (a held-out set that shares no direction with
    /// the calibration set).
    #[serde(default)]
    pub turn_deg: f64,
}

/// What each sweep point runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSpec {
    /// Estimators, by their command-line names.
    pub algorithms: Vec<String>,
    /// Frames per field point, each with its own noise.
    pub repeats: usize,
    /// Detector noise on (counts) or off (the ideal frames).
    pub noise: bool,
    /// Which sensor the estimators are given without calibration: `"drawn"` (the point's own,
    /// known perfectly: a design study) or `"nominal"` (the base sensor: uncalibrated tolerances).
    pub estimate_with: String,
    /// Render the point's ("manufactured") sensor, calibrate the nominal one against the
    /// rendered set, and measure on a held-out set.
    pub calibrate: bool,
    /// Parameters the calibration fits.
    pub params: Vec<String>,
    /// Estimator whose peaks the calibration fits.
    pub calibrate_algorithm: String,
    /// Calibration passes: each re-estimates the peaks with the sensor of the pass before.
    pub passes: usize,
}

impl Default for RunSpec {
    fn default() -> Self {
        RunSpec {
            algorithms: vec!["nlsq".into()],
            repeats: 1,
            noise: true,
            estimate_with: "drawn".into(),
            calibrate: false,
            params: ["rho_x", "rho_y", "phi", "psi", "h", "n_glass", "gap_long", "gap_trans"]
                .map(String::from)
                .to_vec(),
            calibrate_algorithm: "nlsq".into(),
            passes: 2,
        }
    }
}

/// One `[[vary]]` entry as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct VarySpec {
    /// Dotted sensor key: `h`, `slits.width`, `detector.read_noise_e`, ...
    pub key: String,
    pub values: Option<Vec<f64>>,
    pub from: Option<f64>,
    pub to: Option<f64>,
    pub steps: Option<usize>,
    #[serde(default)]
    pub log: bool,
    /// `normal`, `uniform`, `lognormal`, `triangular`.
    pub dist: Option<String>,
    /// Normal mean (default: the base sensor's value).
    pub mean: Option<f64>,
    pub sd: Option<f64>,
    /// Truncate a normal at `mean ± truncate_sd × sd` (a screened manufacturing tolerance).
    pub truncate_sd: Option<f64>,
    pub low: Option<f64>,
    pub high: Option<f64>,
    /// Uniform `base ± pm`.
    pub pm: Option<f64>,
    pub mode: Option<f64>,
    /// Lognormal median (default: the base value) and the sd of its logarithm.
    pub median: Option<f64>,
    pub sigma_log: Option<f64>,
}

/// The spec file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpecFile {
    pub sensor: Option<PathBuf>,
    pub seed: u64,
    #[serde(default)]
    pub design: Design,
    pub draws: Option<usize>,
    pub points: PointsSpec,
    pub holdout: Option<PointsSpec>,
    #[serde(default)]
    pub run: RunSpec,
    #[serde(default)]
    pub vary: Vec<VarySpec>,
}

/// A probability distribution of one key, by its quantile function.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "dist", rename_all = "lowercase")]
pub enum Dist {
    Normal {
        mean: f64,
        sd: f64,
        lo: f64,
        hi: f64,
    },
    Uniform {
        low: f64,
        high: f64,
    },
    LogUniform {
        low: f64,
        high: f64,
    },
    LogNormal {
        median: f64,
        sigma_log: f64,
    },
    Triangular {
        low: f64,
        mode: f64,
        high: f64,
    },
    /// A uniform choice among listed values.
    Choice {
        n: usize,
    },
}

/// How one key varies, resolved.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Vary {
    pub key: String,
    pub kind: KeyKind,
    /// The base sensor's value.
    pub base: f64,
    /// Grid values (grid and one-at-a-time designs; the choices of [`Dist::Choice`]).
    pub values: Vec<f64>,
    /// The distribution random designs draw from.
    pub dist: Option<Dist>,
}

/// A resolved spec: everything a run depends on, with the base sensor itself (not its path).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Spec {
    pub sensor: Sensor,
    pub sensor_from: String,
    pub seed: u64,
    pub design: Design,
    pub draws: Option<usize>,
    pub run: RunSpec,
    pub vary: Vec<Vary>,
    /// The calibration (or only) set's sun vectors, sensor frame.
    #[serde(skip)]
    pub suns: Vec<[f64; 3]>,
    /// The held-out set's sun vectors (calibrating runs only).
    #[serde(skip)]
    pub holdout: Vec<[f64; 3]>,
    pub points: PointsSpec,
    pub holdout_points: Option<PointsSpec>,
    /// FNV-1a of the sun vectors' bits (the sets are part of the spec's identity).
    pub suns_hash: String,
}

impl Spec {
    /// Estimators of the run, parsed.
    pub fn algorithms(&self) -> Vec<Algorithm> {
        self.run.algorithms.iter().filter_map(|a| algorithm(a)).collect()
    }

    /// Number of sweep points the design makes.
    pub fn point_count(&self) -> usize {
        let k = self.vary.len();
        match self.design {
            Design::Grid => {
                self.vary.iter().map(|v| v.values.len()).try_fold(1usize, |a, n| a.checked_mul(n)).unwrap_or(usize::MAX)
            }
            Design::Oat => 1 + self.vary.iter().map(|v| v.values.len()).sum::<usize>(),
            Design::Random | Design::Lhs => self.draws.unwrap_or(0),
            Design::Sobol => self.draws.unwrap_or(0).saturating_mul(k + 2),
        }
    }

    /// Frames each point renders: (calibration-or-only set + held-out set) × repeats.
    pub fn frames_per_point(&self) -> usize {
        (self.suns.len() + self.holdout.len()) * self.run.repeats
    }

    /// A short hash of everything the results depend on (shards and resumed runs compare it).
    pub fn hash(&self) -> String {
        let json = serde_json::to_string(self).unwrap_or_default();
        format!("{:016x}", fnv1a(json.as_bytes()))
    }
}

/// FNV-1a, 64 bit: a stable fingerprint (not a security hash).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// An estimator name, as on the command line.
pub fn algorithm(name: &str) -> Option<Algorithm> {
    Algorithm::ALL.into_iter().find(|a| a.name() == name)
}

/// Read and resolve a spec file; relative paths inside it are relative to the file.
pub fn load_spec(path: &Path) -> Result<Spec, SweepError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| SweepError::Spec(format!("{file}: cannot read: {e}")))?;
    let raw: SpecFile = toml::from_str(&text).map_err(|e| {
        let line = e.span().map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1).unwrap_or(0);
        let msg = e.message().split_whitespace().collect::<Vec<_>>().join(" ");
        SweepError::Spec(format!("{file}:{line}: {msg}"))
    })?;
    let dir = path.parent().unwrap_or(Path::new("."));
    resolve(&raw, dir).map_err(|m| SweepError::Spec(format!("{file}: {m}")))
}

/// Check every entry of `raw` and resolve it (paths relative to `dir`).
pub fn resolve(raw: &SpecFile, dir: &Path) -> Result<Spec, String> {
    let (sensor, sensor_from) = match &raw.sensor {
        Some(p) => {
            let p = dir.join(p);
            (crate::sensor::load_sensor(&p).map_err(|e| format!("sensor: {e}"))?, p.display().to_string())
        }
        None => (Sensor::ss411(), "embedded default (assets/ss411.toml)".to_string()),
    };
    let run = &raw.run;
    check_run(run)?;
    if raw.vary.is_empty() && raw.design != Design::Grid {
        return Err(format!("design `{}` needs at least one [[vary]] entry", design_name(raw.design)));
    }
    let mut vary: Vec<Vary> = Vec::new();
    for (i, v) in raw.vary.iter().enumerate() {
        let r = resolve_vary(v, raw.design, &sensor).map_err(|m| format!("[[vary]] {} (`{}`): {m}", i + 1, v.key))?;
        if vary.iter().any(|o| o.key == r.key) {
            return Err(format!("[[vary]] {} (`{}`): the key is varied twice", i + 1, v.key));
        }
        vary.push(r);
    }
    if run.calibrate || run.estimate_with == "nominal" {
        if let Some(v) = vary.iter().find(|v| keys::is_structural(&v.key)) {
            return Err(format!(
                "[[vary]] `{}`: frames estimated with the nominal sensor must keep its pixel count",
                v.key
            ));
        }
    }
    let random = matches!(raw.design, Design::Random | Design::Lhs | Design::Sobol);
    let draws = match (random, raw.draws) {
        (true, None) => return Err(format!("design `{}` needs `draws = N`", design_name(raw.design))),
        (true, Some(0)) => return Err("`draws` must be at least 1".into()),
        (true, Some(n)) if raw.design == Design::Sobol && n < 2 => {
            return Err(format!("`draws` = {n}: the Sobol design needs at least 2 base samples"))
        }
        (false, Some(_)) => {
            return Err(format!("`draws` applies to random, lhs and sobol designs, not `{}`", design_name(raw.design)))
        }
        (_, d) => d,
    };
    if raw.design == Design::Sobol && vary.len() > 128 {
        return Err("the Sobol design takes at most 128 [[vary]] entries".into());
    }
    let suns = field_points(&raw.points, dir).map_err(|m| format!("[points]: {m}"))?;
    let holdout_points = match (&raw.holdout, run.calibrate) {
        (Some(_), false) => return Err("[holdout] is used only with [run] calibrate = true".into()),
        (Some(h), true) => Some(h.clone()),
        // The calibration set turned about the boresight: no held-out direction is a calibration one.
        (None, true) => Some(PointsSpec { turn_deg: raw.points.turn_deg + 7.3, ..raw.points.clone() }),
        (None, false) => None,
    };
    let holdout = match &holdout_points {
        Some(h) => field_points(h, dir).map_err(|m| format!("[holdout]: {m}"))?,
        None => Vec::new(),
    };
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for s in suns.iter().chain(&holdout) {
        for c in s {
            h = fnv1a(&[h.to_le_bytes(), c.to_bits().to_le_bytes()].concat());
        }
    }
    let spec = Spec {
        sensor,
        sensor_from,
        seed: raw.seed,
        design: raw.design,
        draws,
        run: run.clone(),
        vary,
        suns,
        holdout,
        points: raw.points.clone(),
        holdout_points,
        suns_hash: format!("{h:016x}"),
    };
    let n = spec.point_count();
    if n > MAX_POINTS {
        return Err(format!("the design makes {n} points; a sweep holds at most {MAX_POINTS}"));
    }
    let frames = (n as u128) * spec.frames_per_point() as u128;
    if frames > u32::MAX as u128 + 1 {
        return Err(format!(
            "{n} points x {} frames is {frames} frames, beyond the 2^32 frame ids of the noise generator",
            spec.frames_per_point()
        ));
    }
    Ok(spec)
}

/// The spelling of a design in the spec.
pub fn design_name(d: Design) -> &'static str {
    match d {
        Design::Grid => "grid",
        Design::Oat => "oat",
        Design::Random => "random",
        Design::Lhs => "lhs",
        Design::Sobol => "sobol",
    }
}

fn check_run(run: &RunSpec) -> Result<(), String> {
    if run.algorithms.is_empty() {
        return Err("[run] algorithms: name at least one of centroid, nlsq, linear-phase".into());
    }
    for (i, a) in run.algorithms.iter().enumerate() {
        if algorithm(a).is_none() {
            return Err(format!("[run] algorithms: unknown `{a}` (centroid, nlsq, linear-phase)"));
        }
        if run.algorithms[..i].contains(a) {
            return Err(format!("[run] algorithms: `{a}` is listed twice"));
        }
    }
    if run.repeats == 0 || run.repeats > 100_000 {
        return Err(format!("[run] repeats = {}: must be in 1..=100000", run.repeats));
    }
    if !matches!(run.estimate_with.as_str(), "drawn" | "nominal") {
        return Err(format!("[run] estimate_with = `{}`: must be \"drawn\" or \"nominal\"", run.estimate_with));
    }
    if run.calibrate {
        if algorithm(&run.calibrate_algorithm).is_none() {
            return Err(format!("[run] calibrate_algorithm: unknown `{}`", run.calibrate_algorithm));
        }
        if run.params.is_empty() {
            return Err("[run] params: name at least one parameter to calibrate".into());
        }
        crate::calibrate::params::parse_params(&run.params.join(",")).map_err(|e| format!("[run] params: {e}"))?;
        if run.passes == 0 || run.passes > 10 {
            return Err(format!("[run] passes = {}: must be in 1..=10", run.passes));
        }
    }
    Ok(())
}

fn finite(name: &str, v: Option<f64>) -> Result<Option<f64>, String> {
    match v {
        Some(x) if !x.is_finite() => Err(format!("`{name}` = {x} is not a finite number")),
        v => Ok(v),
    }
}

fn resolve_vary(v: &VarySpec, design: Design, sensor: &Sensor) -> Result<Vary, String> {
    let (kind, base) = keys::lookup(sensor, &v.key)?;
    let range = v.from.is_some() || v.to.is_some() || v.steps.is_some();
    let forms = [v.values.is_some(), range, v.dist.is_some()].iter().filter(|&&b| b).count();
    if forms != 1 {
        return Err("give exactly one of `values = [...]`, `from`/`to`/`steps`, or `dist`".into());
    }
    for (n, x) in [
        ("from", v.from),
        ("to", v.to),
        ("mean", v.mean),
        ("sd", v.sd),
        ("low", v.low),
        ("high", v.high),
        ("pm", v.pm),
        ("mode", v.mode),
        ("median", v.median),
        ("sigma_log", v.sigma_log),
        ("truncate_sd", v.truncate_sd),
    ] {
        finite(n, x)?;
    }
    let random = matches!(design, Design::Random | Design::Lhs | Design::Sobol);
    let mut out = Vary { key: v.key.clone(), kind, base, values: Vec::new(), dist: None };
    if let Some(values) = &v.values {
        if values.is_empty() {
            return Err("`values` is empty".into());
        }
        if let Some(x) = values.iter().find(|x| !x.is_finite()) {
            return Err(format!("`values` holds {x}, not a finite number"));
        }
        out.values = values.clone();
        out.dist = random.then_some(Dist::Choice { n: values.len() });
    } else if range {
        let (Some(from), Some(to)) = (v.from, v.to) else { return Err("a range needs both `from` and `to`".into()) };
        if v.log && !(from > 0.0 && to > 0.0) {
            return Err(format!("`log = true` needs from and to > 0 (got {from}, {to})"));
        }
        if random {
            if v.steps.is_some() {
                return Err("`steps` makes a grid: random designs draw from `from`..`to` continuously".into());
            }
            if !(from < to) {
                return Err(format!("empty range: from = {from} must be below to = {to}"));
            }
            out.dist = Some(if v.log {
                Dist::LogUniform { low: from, high: to }
            } else {
                Dist::Uniform { low: from, high: to }
            });
        } else {
            let Some(steps) = v.steps else { return Err("a grid range needs `steps`".into()) };
            if steps == 0 {
                return Err("`steps` must be at least 1".into());
            }
            if steps > 100_000 {
                return Err(format!("`steps` = {steps}: at most 100000"));
            }
            if steps > 1 && from == to {
                return Err(format!("empty range: from = to = {from} with {steps} steps"));
            }
            out.values = grid_values(from, to, steps, v.log);
        }
    } else {
        if !random {
            return Err(format!(
                "`dist` needs design = \"random\", \"lhs\" or \"sobol\" (this spec's design is \"{}\")",
                design_name(design)
            ));
        }
        out.dist = Some(resolve_dist(v, base)?);
    }
    if kind == KeyKind::Integer {
        if out.values.iter().any(|x| x.fract() != 0.0) {
            return Err("an integer key takes whole values".into());
        }
        if out.dist.is_some_and(|d| !matches!(d, Dist::Choice { .. })) {
            return Err("an integer key takes `values = [...]` only".into());
        }
    }
    Ok(out)
}

/// `steps` values from `from` to `to`, evenly or (with `log`) geometrically spaced, rounded to
/// 12 significant digits so that a grid reads as written (`1.4e-4`, not `1.4000000000000001e-4`):
/// far finer than any tolerance of the class, and the value the point actually runs with.
pub fn grid_values(from: f64, to: f64, steps: usize, log: bool) -> Vec<f64> {
    if steps == 1 {
        return vec![from];
    }
    let round = |v: f64| format!("{v:.11e}").parse::<f64>().unwrap_or(v);
    (0..steps)
        .map(|i| {
            let t = i as f64 / (steps - 1) as f64;
            if i == steps - 1 {
                to
            } else if log {
                round((from.ln() + t * (to.ln() - from.ln())).exp())
            } else {
                round(from + t * (to - from))
            }
        })
        .collect()
}

fn resolve_dist(v: &VarySpec, base: f64) -> Result<Dist, String> {
    let name = v.dist.as_deref().unwrap_or_default();
    let need = |n: &str, x: Option<f64>| x.ok_or_else(|| format!("dist = \"{name}\" needs `{n}`"));
    match name {
        "normal" => {
            let (mean, sd) = (v.mean.unwrap_or(base), need("sd", v.sd)?);
            if !(sd > 0.0) {
                return Err(format!("`sd` = {sd} must be > 0"));
            }
            let t = v.truncate_sd.unwrap_or(f64::INFINITY);
            if !(t > 0.0) {
                return Err(format!("`truncate_sd` = {t} must be > 0"));
            }
            Ok(Dist::Normal { mean, sd, lo: mean - t * sd, hi: mean + t * sd })
        }
        "uniform" => {
            let (low, high) = match (v.pm, v.low, v.high) {
                (Some(pm), None, None) => (base - pm.abs(), base + pm.abs()),
                (None, Some(l), Some(h)) => (l, h),
                _ => return Err("dist = \"uniform\" needs `low` and `high`, or `pm` (base ± pm)".into()),
            };
            if !(low < high) {
                return Err(format!("empty range: low = {low} must be below high = {high}"));
            }
            Ok(Dist::Uniform { low, high })
        }
        "lognormal" => {
            let (median, s) = (v.median.unwrap_or(base), need("sigma_log", v.sigma_log)?);
            if !(median > 0.0 && s > 0.0) {
                return Err(format!("lognormal needs median > 0 and sigma_log > 0 (got {median}, {s})"));
            }
            Ok(Dist::LogNormal { median, sigma_log: s })
        }
        "triangular" => {
            let (low, mode, high) = (need("low", v.low)?, v.mode.unwrap_or(base), need("high", v.high)?);
            if !(low < high && low <= mode && mode <= high) {
                return Err(format!("triangular needs low <= mode <= high, low < high (got {low}, {mode}, {high})"));
            }
            Ok(Dist::Triangular { low, mode, high })
        }
        other => Err(format!("unknown distribution `{other}` (normal, uniform, lognormal, triangular)")),
    }
}

/// The sun vectors of a `[points]` table (sensor frame).
pub fn field_points(p: &PointsSpec, dir: &Path) -> Result<Vec<[f64; 3]>, String> {
    let forms = [p.annuli.is_some() || p.fov_deg.is_some(), p.cone_deg.is_some(), p.sun.is_some()];
    if forms.iter().filter(|&&b| b).count() != 1 {
        return Err(
            "give `count`, `annuli` and `fov_deg` (an annulus set), `count` and `cone_deg`, or `sun = FILE`".into()
        );
    }
    if !p.turn_deg.is_finite() {
        return Err(format!("`turn_deg` = {} is not finite", p.turn_deg));
    }
    let suns = if let Some(file) = &p.sun {
        let path = dir.join(file).display().to_string();
        let t = crate::io::read_csv(&path).map_err(|e| e.to_string())?;
        let rows = t.f64_columns(["s0x", "s0y", "s0z"]).map_err(|e| e.to_string())?;
        let mut out = Vec::with_capacity(rows.len());
        for (i, s) in rows.into_iter().enumerate() {
            out.push(crate::sensor::geometry::unit(s).ok_or(format!("{path}: row {}: zero sun vector", i + 1))?);
        }
        out
    } else {
        let count = p.count.ok_or("`count` is missing")?;
        if let Some(cone) = p.cone_deg {
            if !(0.0..90.0).contains(&cone) || count == 0 || count > crate::fieldpoints::MAX_POINTS {
                return Err(format!("a cone needs cone_deg in [0, 90) and count >= 1 (got {cone}, {count})"));
            }
            (0..count)
                .map(|i| {
                    let az = std::f64::consts::TAU * i as f64 / count as f64;
                    crate::sensor::geometry::sun_from_angles(cone.to_radians(), az)
                })
                .collect()
        } else {
            let (annuli, fov) = (p.annuli.ok_or("`annuli` is missing")?, p.fov_deg.ok_or("`fov_deg` is missing")?);
            if !(fov > 0.0 && fov < 90.0) {
                return Err(format!("`fov_deg` = {fov} must be in (0, 90)"));
            }
            crate::fieldpoints::annulus_points(count, annuli, fov.to_radians())
                .map_err(|e| e.to_string())?
                .into_iter()
                .map(|f| f.s0)
                .collect()
        }
    };
    if suns.is_empty() {
        return Err("no field points".into());
    }
    let (s, c) = p.turn_deg.to_radians().sin_cos();
    Ok(suns.into_iter().map(|v| [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(text: &str) -> Result<Spec, String> {
        let raw: SpecFile = toml::from_str(text).map_err(|e| e.to_string())?;
        resolve(&raw, Path::new("."))
    }

    const HEAD: &str = "seed = 1\n[points]\ncount = 20\nannuli = 2\nfov_deg = 40\n";

    #[test]
    fn grids_and_logs_resolve() {
        let s = spec(&format!("{HEAD}[[vary]]\nkey = \"h\"\nfrom = 1e-3\nto = 1e-2\nsteps = 3\nlog = true\n")).unwrap();
        let v = &s.vary[0].values;
        assert_eq!(v.len(), 3);
        assert!((v[1] / 10f64.powf(-2.5) - 1.0).abs() < 1e-11 && v[2] == 1e-2, "{v:?}");
        assert_eq!(grid_values(80e-6, 200e-6, 5, false), vec![80e-6, 110e-6, 140e-6, 170e-6, 200e-6]);
        assert_eq!(s.suns.len(), 20);
        assert!(s.holdout.is_empty());
    }

    #[test]
    fn bad_entries_name_themselves() {
        for (body, want) in [
            ("[[vary]]\nkey = \"hh\"\nvalues = [1]\n", "`hh`"),
            ("[[vary]]\nkey = \"h\"\nvalues = []\n", "empty"),
            ("[[vary]]\nkey = \"h\"\nfrom = 1e-3\nto = 2e-3\nsteps = 0\n", "steps"),
            ("[[vary]]\nkey = \"h\"\nfrom = 1e-3\nto = 1e-3\nsteps = 4\n", "empty range"),
            ("[[vary]]\nkey = \"h\"\ndist = \"normal\"\nsd = 1e-5\n", "design"),
            ("design = \"random\"\ndraws = 4\n[[vary]]\nkey = \"h\"\ndist = \"cauchy\"\n", "unknown distribution"),
            ("design = \"random\"\n[[vary]]\nkey = \"h\"\ndist = \"normal\"\nsd = 1e-5\n", "draws"),
            ("[[vary]]\nkey = \"h\"\nvalues = [1e-3]\n[[vary]]\nkey = \"h\"\nvalues = [2e-3]\n", "twice"),
            ("[[vary]]\nkey = \"pixels\"\nvalues = [255.5]\n", "whole"),
            ("[[vary]]\nkey = \"source.dispersion\"\nvalues = [1]\n", "not a number"),
            ("[run]\nalgorithms = [\"gauss\"]\n", "unknown `gauss`"),
        ] {
            let e = spec(&format!("seed = 1\n{body}{}", &HEAD[9..])).map(|_| ()).unwrap_err();
            assert!(e.contains(want), "{body}: {e}");
        }
    }

    #[test]
    fn calibrating_specs_get_a_turned_holdout() {
        let s = spec(&format!("{HEAD}[run]\ncalibrate = true\n")).unwrap();
        assert_eq!(s.holdout.len(), s.suns.len());
        assert!(s
            .holdout
            .iter()
            .skip(1)
            .all(|h| s.suns.iter().all(|c| crate::sensor::geometry::angle_between(*h, *c) > 1e-3)));
        assert_eq!(s.frames_per_point(), 40);
    }

    #[test]
    fn the_hash_follows_the_spec() {
        let a = spec(HEAD).unwrap();
        let b = spec(&HEAD.replace("seed = 1", "seed = 2")).unwrap();
        let c = spec(&HEAD.replace("fov_deg = 40", "fov_deg = 41")).unwrap();
        assert_eq!(a.hash(), spec(HEAD).unwrap().hash());
        assert_ne!(a.hash(), b.hash());
        assert_ne!(a.hash(), c.hash());
    }
}
