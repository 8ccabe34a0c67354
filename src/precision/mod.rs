//! Precision testing (thesis chapter 4): a centre point imaged K times, annular rings of small
//! offsets around it, the motion-limit t-test, per-annulus best-rotation bias removal and the
//! RMS / offset-normalised RMS precision curves. Decisions in docs/precision.md.

pub mod rotation;
pub mod stats;

use crate::engine::Engine;
use crate::estimate::{estimate_frames, Algorithm, EstimateOptions, Status};
use crate::render::run::{FrameSpec, Renderer};
use crate::render::RenderOptions;
use crate::sensor::geometry::{angle_between, sun_from_angles};
use crate::Sensor;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use stats::{welch_one_sided, Welch};
use thiserror::Error;

/// Why a precision test could not be set up or run.
#[derive(Debug, Error)]
pub enum PrecisionError {
    /// Bad input: a ring specification, count, confidence or centre (the message names the option).
    #[error("{0}")]
    Invalid(String),
    /// Too few frames of the reference set or of a ring gave an estimate.
    #[error("{0}")]
    TooFew(String),
    /// Rendering the frames failed.
    #[error(transparent)]
    Render(#[from] crate::render::run::RenderError),
    /// Estimating the frames on the GPU failed.
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
}

type Result<T> = std::result::Result<T, PrecisionError>;

/// `Err(PrecisionError::Invalid(format!(...)))`.
macro_rules! invalid {
    ($($t:tt)*) => { return Err(PrecisionError::Invalid(format!($($t)*))) };
}

/// What to render and test.
#[derive(Debug, Clone, PartialEq)]
pub struct PrecisionConfig {
    /// Centre direction: off-boresight angle and azimuth \[rad\].
    pub center: (f64, f64),
    /// Images of the centre point (the reference set), K.
    pub repeats: usize,
    /// Ring offsets from the centre \[rad\], increasing.
    pub rings: Vec<f64>,
    /// Points per ring.
    pub ring_points: usize,
    /// Zero-offset control rings (each `ring_points` images of the centre) for the false-alarm rate.
    pub controls: usize,
    /// Confidence at which motion counts as detected.
    pub confidence: f64,
    /// Platform positioning error, rms per axis \[rad\] (the rendered direction wanders, the truth
    /// stays the commanded one).
    pub platform_sigma: f64,
    /// Seed of the platform error (the renderer's noise has its own).
    pub seed: u64,
}

/// Parse a ring specification: comma-separated `STEP/MAX` segments in degrees, each adding rings
/// every STEP out to MAX beyond the previous segment's end. The thesis' default is
/// `0.0025/0.1,0.1/1,1/10`.
pub fn parse_rings(spec: &str) -> Result<Vec<f64>> {
    let mut out: Vec<f64> = Vec::new();
    let mut start = 0.0f64;
    for seg in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let Some((step, max)) = seg.split_once('/') else {
            invalid!("--rings: segment `{seg}` is not STEP/MAX (degrees)")
        };
        let (step, max): (f64, f64) = match (step.trim().parse(), max.trim().parse()) {
            (Ok(a), Ok(b)) => (a, b),
            _ => invalid!("--rings: segment `{seg}` is not two numbers STEP/MAX"),
        };
        if !(step > 0.0 && max > start && step.is_finite() && max.is_finite() && max < 60.0) {
            invalid!("--rings: segment `{seg}` needs 0 < STEP and {start} < MAX < 60 deg");
        }
        let n = ((max - start) / step + 1e-9).floor();
        if n + out.len() as f64 > MAX_RINGS as f64 {
            invalid!("--rings: segment `{seg}` makes more than {MAX_RINGS} rings (a STEP that small is not a test)");
        }
        let n = n as usize;
        out.extend((1..=n).map(|i| (start + i as f64 * step).to_radians()));
        start = max;
    }
    if out.is_empty() {
        invalid!("--rings: no ring");
    }
    Ok(out)
}

/// Most rings one precision test may have (the thesis' default has 147).
pub const MAX_RINGS: usize = 10_000;

/// Most frames one precision test may render (reference, rings and controls together): about
/// 2.5 GB of frames at 256 pixels, rendered and held for the analysis.
pub const MAX_FRAMES: usize = 2_500_000;

/// The default ring specification of §4.3.2.
pub const DEFAULT_RINGS: &str = "0.0025/0.1,0.1/1,1/10";

/// Which part of the test a frame belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Group {
    Reference,
    Ring(usize),
    Control(usize),
}

/// A rendered precision set: frames (what the sensor saw), their truths and groups.
#[derive(Debug, Clone)]
pub struct PrecisionSet {
    pub frames: Vec<FrameSpec>,
    pub truth: Vec<[f64; 3]>,
    pub group: Vec<Group>,
}

/// The direction `offset` away from unit `c`, at angle `beta` round it.
pub fn around(c: [f64; 3], offset: f64, beta: f64) -> [f64; 3] {
    let (e1, e2) = crate::sensor::geometry::tangent_basis(c);
    let (so, co) = offset.sin_cos();
    let (sb, cb) = beta.sin_cos();
    [0, 1, 2].map(|i| co * c[i] + so * (cb * e1[i] + sb * e2[i]))
}

/// Build the frames of the test; the centre must have peaks on the array.
pub fn build_set(cfg: &PrecisionConfig, sensor: &Sensor) -> Result<PrecisionSet> {
    if cfg.repeats < 2 {
        invalid!("--repeats must be at least 2 (the reference set needs a variance), got {}", cfg.repeats);
    }
    if cfg.ring_points < 2 {
        invalid!("--ring-points must be at least 2, got {}", cfg.ring_points);
    }
    let frames = (cfg.rings.len() as u128 + cfg.controls as u128) * cfg.ring_points as u128 + cfg.repeats as u128;
    if frames > MAX_FRAMES as u128 {
        invalid!(
            "--repeats, --rings, --ring-points and --controls ask for {frames} frames; at most {MAX_FRAMES} per test"
        );
    }
    if !(cfg.confidence > 0.5 && cfg.confidence < 1.0) {
        invalid!("--confidence must be in (0.5, 1), got {}", cfg.confidence);
    }
    let c = sun_from_angles(cfg.center.0, cfg.center.1);
    if let Err(e) = sensor.forward(c) {
        invalid!(
            "--center-deg {:.4},{:.4}: the centre has no peak set ({e})",
            cfg.center.0.to_degrees(),
            cfg.center.1.to_degrees()
        );
    }
    let mut truth = vec![c; cfg.repeats];
    let mut group = vec![Group::Reference; cfg.repeats];
    for (k, &off) in cfg.rings.iter().enumerate() {
        for j in 0..cfg.ring_points {
            let beta = std::f64::consts::TAU * j as f64 / cfg.ring_points as f64;
            truth.push(around(c, off, beta));
            group.push(Group::Ring(k));
        }
    }
    for j in 0..cfg.controls {
        truth.extend(std::iter::repeat_n(c, cfg.ring_points));
        group.extend(std::iter::repeat_n(Group::Control(j), cfg.ring_points));
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed);
    let wander = Normal::new(0.0, cfg.platform_sigma.max(0.0))
        .map_err(|e| PrecisionError::Invalid(format!("platform sigma: {e}")))?;
    let frames = truth
        .iter()
        .enumerate()
        .map(|(i, &t)| {
            let s0 = if cfg.platform_sigma > 0.0 {
                let axis = [wander.sample(&mut rng), wander.sample(&mut rng), wander.sample(&mut rng)];
                perturb(t, axis)
            } else {
                t
            };
            FrameSpec { id: i as u32, s0 }
        })
        .collect();
    Ok(PrecisionSet { frames, truth, group })
}

/// Rotate `v` by the small rotation vector `w` (Rodrigues).
fn perturb(v: [f64; 3], w: [f64; 3]) -> [f64; 3] {
    let phi = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    if phi == 0.0 {
        return v;
    }
    let r = rotation::rodrigues(w, phi);
    let out = r * nalgebra::Vector3::from(v);
    [out[0], out[1], out[2]]
}

/// One ring's results.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RingResult {
    pub offset_rad: f64,
    /// Frames with an estimate.
    pub n: usize,
    /// Mean angle between the ring's estimates and the reference's mean estimate \[rad\].
    pub mean_angle_rad: f64,
    pub welch: Welch,
    pub detected: bool,
    /// Eq 4.21 after the ring's best-rotation bias removal \[rad\].
    pub rms_rad: f64,
    /// Eq 4.22: `rms / offset`.
    pub nrms: f64,
    /// RMS before bias removal \[rad\].
    pub rms_raw_rad: f64,
}

/// The whole test's outcome.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PrecisionSummary {
    /// Smallest ring offset from which every larger ring detects motion \[rad\] (None: none did).
    pub motion_limit_rad: Option<f64>,
    /// The undetected ring below and the detected ring at the limit \[rad\].
    pub motion_limit_bracket_rad: Option<(f64, f64)>,
    /// Where the confidence crosses the threshold, interpolated in log offset \[rad\].
    pub motion_limit_interp_rad: Option<f64>,
    pub confidence: f64,
    /// Fraction of zero-offset control rings that "detected motion".
    pub false_alarm_rate: Option<f64>,
    /// Ring offset with the smallest normalised RMS \[rad\].
    pub nrms_min_offset_rad: f64,
    /// Scatter of the reference estimates about their mean: rms angle \[rad\].
    pub reference_rms_rad: f64,
    pub reference_n: usize,
    pub failed_frames: usize,
    pub rings: Vec<RingResult>,
}

fn mean_direction(v: &[[f64; 3]]) -> [f64; 3] {
    let s = v.iter().fold([0.0; 3], |a, b| [a[0] + b[0], a[1] + b[1], a[2] + b[2]]);
    let n = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
    s.map(|c| c / n)
}

/// Run the statistics on the estimates of `set`'s frames (`None` for frames that failed).
pub fn analyse(cfg: &PrecisionConfig, set: &PrecisionSet, est: &[Option<[f64; 3]>]) -> Result<PrecisionSummary> {
    let pick = |g: Group| -> Vec<([f64; 3], [f64; 3])> {
        set.group
            .iter()
            .zip(est)
            .zip(&set.truth)
            .filter(|((gr, e), _)| **gr == g && e.is_some())
            .map(|((_, e), t)| (e.unwrap(), *t))
            .collect()
    };
    let reference: Vec<[f64; 3]> = pick(Group::Reference).into_iter().map(|(e, _)| e).collect();
    if reference.len() < 2 {
        return Err(PrecisionError::TooFew(format!(
            "only {} of {} reference frames gave a sun vector",
            reference.len(),
            cfg.repeats
        )));
    }
    let m0 = mean_direction(&reference);
    // The reference's own spread: each estimate against the mean of the others, so that a
    // zero-offset ring (against the mean of all) has the same distribution (docs/precision.md).
    let theta0: Vec<f64> = (0..reference.len())
        .map(|i| {
            let others: Vec<[f64; 3]> =
                reference.iter().enumerate().filter(|(j, _)| *j != i).map(|(_, v)| *v).collect();
            angle_between(reference[i], mean_direction(&others))
        })
        .collect();
    let reference_rms_rad =
        (reference.iter().map(|e| angle_between(*e, m0).powi(2)).sum::<f64>() / reference.len() as f64).sqrt();
    let mut rings = Vec::with_capacity(cfg.rings.len());
    for (k, &off) in cfg.rings.iter().enumerate() {
        let pts = pick(Group::Ring(k));
        if pts.len() < 2 {
            return Err(PrecisionError::TooFew(format!("ring {k} ({off:.3e} rad): only {} estimates", pts.len())));
        }
        let theta: Vec<f64> = pts.iter().map(|(e, _)| angle_between(*e, m0)).collect();
        let welch = welch_one_sided(&theta0, &theta);
        let (e, t): (Vec<[f64; 3]>, Vec<[f64; 3]>) = pts.iter().cloned().unzip();
        let r = rotation::best_rotation_quaternion(&e, &t);
        let rms = |f: &dyn Fn(&[f64; 3]) -> [f64; 3]| {
            (e.iter().zip(&t).map(|(a, b)| angle_between(f(a), *b).powi(2)).sum::<f64>() / e.len() as f64).sqrt()
        };
        let rms_rad = rms(&|a| rotation::rotate(&r, *a));
        let rms_raw_rad = rms(&|a| *a);
        rings.push(RingResult {
            offset_rad: off,
            n: pts.len(),
            mean_angle_rad: theta.iter().sum::<f64>() / theta.len() as f64,
            welch,
            detected: welch.confidence >= cfg.confidence,
            rms_rad,
            nrms: rms_rad / off,
            rms_raw_rad,
        });
    }
    let mut fired = 0;
    for j in 0..cfg.controls {
        let theta: Vec<f64> = pick(Group::Control(j)).iter().map(|(e, _)| angle_between(*e, m0)).collect();
        if theta.len() >= 2 && welch_one_sided(&theta0, &theta).confidence >= cfg.confidence {
            fired += 1;
        }
    }
    let (limit, bracket, interp) = motion_limit(&rings, cfg.confidence);
    let nrms_min_offset_rad =
        rings.iter().min_by(|a, b| a.nrms.total_cmp(&b.nrms)).map(|r| r.offset_rad).unwrap_or(f64::NAN);
    Ok(PrecisionSummary {
        motion_limit_rad: limit,
        motion_limit_bracket_rad: bracket,
        motion_limit_interp_rad: interp,
        confidence: cfg.confidence,
        false_alarm_rate: (cfg.controls > 0).then(|| fired as f64 / cfg.controls as f64),
        nrms_min_offset_rad,
        reference_rms_rad,
        reference_n: reference.len(),
        failed_frames: est.iter().filter(|e| e.is_none()).count(),
        rings,
    })
}

/// The smallest offset from which every larger ring is detected, the bracket round it, and the
/// log-offset interpolation of where the confidence crosses the threshold.
fn motion_limit(rings: &[RingResult], c: f64) -> (Option<f64>, Option<(f64, f64)>, Option<f64>) {
    let first = (0..rings.len()).find(|&k| rings[k..].iter().all(|r| r.detected));
    let Some(k) = first else { return (None, None, None) };
    let hi = rings[k].offset_rad;
    if k == 0 {
        return (Some(hi), Some((0.0, hi)), Some(hi));
    }
    let lo = rings[k - 1].offset_rad;
    let (c0, c1) = (rings[k - 1].welch.confidence, rings[k].welch.confidence);
    let f = if c1 > c0 { ((c - c0) / (c1 - c0)).clamp(0.0, 1.0) } else { 1.0 };
    let interp = (lo.ln() + f * (hi.ln() - lo.ln())).exp();
    (Some(hi), Some((lo, hi)), Some(interp))
}

/// One precision test: its frames, the estimate of every frame (`None`: no sun vector) and
/// the analysis.
#[derive(Debug, Clone)]
pub struct PrecisionRun {
    pub set: PrecisionSet,
    pub est: Vec<Option<[f64; 3]>>,
    pub summary: PrecisionSummary,
}

/// Render the test's frames with `sensor` (the true one), estimate them with `estimate_with`
/// (the same sensor, or the nominal or calibrated one the estimator believes: the chapter-4
/// calibration-bias setting) and analyse them.
pub fn run_test(
    sensor: &Sensor,
    estimate_with: &Sensor,
    cfg: &PrecisionConfig,
    algorithm: Algorithm,
    engine: &Engine,
) -> Result<PrecisionRun> {
    if estimate_with.pixels != sensor.pixels {
        invalid!(
            "--estimate-sensor has {} pixels, the rendering sensor {}: frames cannot be estimated with it",
            estimate_with.pixels,
            sensor.pixels
        );
    }
    let set = build_set(cfg, sensor)?;
    let renderer = Renderer::new(sensor, RenderOptions::default(), cfg.seed);
    let px = sensor.pixels as usize;
    let mut frames = Vec::with_capacity(set.frames.len() * px);
    for chunk in set.frames.chunks(crate::render::run::CHUNK) {
        let suns: Vec<[f64; 3]> = chunk.iter().map(|f| f.s0).collect();
        let out = renderer.render(engine, chunk[0].id, &suns)?;
        frames.extend(out.counts.iter().map(|&c| c as f32));
    }
    let opts = EstimateOptions::new(estimate_with, algorithm);
    let est = estimate_frames(estimate_with, &frames, &opts, engine)?;
    let est: Vec<Option<[f64; 3]>> = est.iter().map(|e| if e.status == Status::Ok { e.s0 } else { None }).collect();
    let summary = analyse(cfg, &set, &est)?;
    Ok(PrecisionRun { set, est, summary })
}

/// One ring frame's estimate-minus-truth in the tangent plane at its truth (`tangent_basis`
/// axes, rad), before and after its ring's best-rotation bias removal (Figs 4.2 and 4.3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorPoint {
    pub ring: usize,
    pub before: [f64; 2],
    pub after: [f64; 2],
}

/// The ring frames' errors before and after bias removal, ring by ring, each ring corrected by
/// its own best rotation exactly as [`analyse`] does for its RMS; failed frames are left out.
pub fn error_points(cfg: &PrecisionConfig, set: &PrecisionSet, est: &[Option<[f64; 3]>]) -> Vec<ErrorPoint> {
    let tangent = |e: [f64; 3], t: [f64; 3]| {
        let (e1, e2) = crate::sensor::geometry::tangent_basis(t);
        let d = [e[0] - t[0], e[1] - t[1], e[2] - t[2]];
        let dot = |a: [f64; 3]| a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
        [dot(e1), dot(e2)]
    };
    let mut out = Vec::new();
    for k in 0..cfg.rings.len() {
        let (e, t): (Vec<[f64; 3]>, Vec<[f64; 3]>) = set
            .group
            .iter()
            .zip(est)
            .zip(&set.truth)
            .filter_map(|((g, e), t)| (*g == Group::Ring(k)).then_some((*e)?).map(|e| (e, *t)))
            .unzip();
        if e.len() < 2 {
            continue;
        }
        let r = rotation::best_rotation_quaternion(&e, &t);
        for (a, b) in e.iter().zip(&t) {
            out.push(ErrorPoint { ring: k, before: tangent(*a, *b), after: tangent(rotation::rotate(&r, *a), *b) });
        }
    }
    out
}

/// One centre of the precision map: where it is, the seed its frames were drawn with, and its
/// result — (interpolated motion limit \[rad\], RMS at the map's ring \[rad\]) — or why it
/// failed.
#[derive(Debug, Clone, PartialEq)]
pub struct MapCell {
    pub x_deg: f64,
    pub y_deg: f64,
    pub seed: u64,
    pub result: std::result::Result<(Option<f64>, f64), String>,
}

/// The seed of map cell `index` (row-major over the grid): every centre its own noise and
/// platform draws, none the base test's.
pub fn map_seed(base: u64, index: usize) -> u64 {
    base.wrapping_add(1 + index as u64)
}

/// The precision map: the test (no control rings) at an `n`×`n` grid over ±95 % of the field of
/// view (centres outside it skipped), each centre with fresh noise ([`map_seed`]). A centre
/// whose test cannot be set up or gives too few estimates is kept with its reason, never
/// dropped; a render or GPU failure ends the map. `ring` picks the RMS ring.
#[allow(clippy::too_many_arguments)]
pub fn precision_map(
    sensor: &Sensor,
    estimate_with: &Sensor,
    base: &PrecisionConfig,
    algorithm: Algorithm,
    engine: &Engine,
    n: usize,
    ring: usize,
    progress: &dyn crate::progress::Progress,
) -> Result<Vec<MapCell>> {
    if !(2..=25).contains(&n) {
        invalid!("--map must be in 2..=25, got {n}");
    }
    if ring >= base.rings.len() {
        invalid!("map ring {ring} beyond the {} rings", base.rings.len());
    }
    let lim = sensor.fov_half_angle().to_degrees() * 0.95;
    let mut cells = Vec::new();
    progress.start((n * n) as u64, "precision map");
    for i in 0..n {
        for j in 0..n {
            progress.advance(1);
            let (x, y) = (-lim + 2.0 * lim * i as f64 / (n - 1) as f64, -lim + 2.0 * lim * j as f64 / (n - 1) as f64);
            let zeta = x.hypot(y);
            if zeta > lim {
                continue;
            }
            let seed = map_seed(base.seed, i * n + j);
            let cfg = PrecisionConfig { center: (zeta.to_radians(), y.atan2(x)), controls: 0, seed, ..base.clone() };
            let result = match run_test(sensor, estimate_with, &cfg, algorithm, engine) {
                Ok(r) => Ok((r.summary.motion_limit_interp_rad, r.summary.rings[ring].rms_rad)),
                Err(e @ (PrecisionError::Invalid(_) | PrecisionError::TooFew(_))) => Err(e.to_string()),
                Err(e) => {
                    progress.finish();
                    return Err(e);
                }
            };
            cells.push(MapCell { x_deg: x, y_deg: y, seed, result });
        }
    }
    progress.finish();
    Ok(cells)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(controls: usize) -> PrecisionConfig {
        PrecisionConfig {
            center: (0.3, 0.5),
            repeats: 40,
            rings: parse_rings("0.0025/0.1,0.1/1").unwrap(),
            ring_points: 20,
            controls,
            confidence: 0.95,
            platform_sigma: 0.0,
            seed: 3,
        }
    }

    /// Estimates = truth + isotropic Gaussian noise of `sigma` rad per axis.
    fn noisy(set: &PrecisionSet, sigma: f64, seed: u64) -> Vec<Option<[f64; 3]>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = Normal::new(0.0, sigma).unwrap();
        set.truth
            .iter()
            .map(|&t| Some(perturb(t, [n.sample(&mut rng), n.sample(&mut rng), n.sample(&mut rng)])))
            .collect()
    }

    #[test]
    fn ring_spec_parses_the_thesis_default() {
        let r = parse_rings(DEFAULT_RINGS).unwrap();
        assert_eq!(r.len(), 40 + 9 + 9);
        assert!((r[0] - 0.0025f64.to_radians()).abs() < 1e-15);
        assert!((r[39] - 0.1f64.to_radians()).abs() < 1e-12);
        assert!((r[57] - 10f64.to_radians()).abs() < 1e-12);
        assert!(parse_rings("1/0.5").is_err() && parse_rings("x").is_err() && parse_rings("").is_err());
        let e = parse_rings("x").unwrap_err();
        assert!(matches!(e, PrecisionError::Invalid(_)), "{e:?}");
        assert_eq!(e.to_string(), "--rings: segment `x` is not STEP/MAX (degrees)");
    }

    #[test]
    fn rings_lie_at_their_offsets() {
        let c = cfg(0);
        let s = build_set(&c, &Sensor::ss411()).unwrap();
        let centre = s.truth[0];
        for (t, g) in s.truth.iter().zip(&s.group) {
            if let Group::Ring(k) = g {
                assert!((angle_between(*t, centre) - c.rings[*k]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn control_rings_fire_at_the_false_alarm_rate() {
        let c = cfg(400);
        let s = build_set(&c, &Sensor::ss411()).unwrap();
        let mut rates = Vec::new();
        for seed in 0..5 {
            let sum = analyse(&c, &s, &noisy(&s, 1e-4, seed)).unwrap();
            rates.push(sum.false_alarm_rate.unwrap());
        }
        let rate = rates.iter().sum::<f64>() / rates.len() as f64;
        // Shown with --nocapture: the rates behind the assertion below.
        #[allow(clippy::print_stderr)]
        {
            eprintln!("false-alarm rates {rates:?}");
        }
        // 2000 control rings at alpha = 5%: binomial sd 0.5%; the reference's own sampling
        // error is shared by the rings of one seed, so allow a little more.
        assert!(rate < 0.05 + 0.025, "false-alarm rate {rate} ({rates:?})");
    }

    #[test]
    fn motion_limit_scales_with_noise() {
        let c = PrecisionConfig { rings: parse_rings("0.0005/0.05").unwrap(), repeats: 200, ring_points: 60, ..cfg(0) };
        let s = build_set(&c, &Sensor::ss411()).unwrap();
        let limit = |sigma: f64| -> f64 {
            let v: Vec<f64> = (0..6)
                .map(|seed| analyse(&c, &s, &noisy(&s, sigma, seed)).unwrap().motion_limit_interp_rad.unwrap())
                .collect();
            v.iter().sum::<f64>() / v.len() as f64
        };
        let (a, b) = (limit(2e-5), limit(4e-5));
        assert!((b / a - 2.0).abs() < 0.4, "limit {a:e} at sigma, {b:e} at 2 sigma");
    }

    #[test]
    fn bias_removal_takes_out_a_common_rotation() {
        let c = cfg(0);
        let s = build_set(&c, &Sensor::ss411()).unwrap();
        // A 1 mrad rotation about the boresight plus tiny noise: raw RMS ~ mrad, corrected ~ noise.
        let mut est = noisy(&s, 1e-7, 1);
        for e in est.iter_mut().flatten() {
            *e = perturb(*e, [0.0, 0.0, 1e-3]);
        }
        let sum = analyse(&c, &s, &est).unwrap();
        let last = sum.rings.last().unwrap();
        assert!(last.rms_raw_rad > 1e-4 && last.rms_rad < 1e-6, "{last:?}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let s = Sensor::ss411();
        assert!(build_set(&PrecisionConfig { repeats: 0, ..cfg(0) }, &s).is_err());
        let e = build_set(&PrecisionConfig { center: (80f64.to_radians(), 0.0), ..cfg(0) }, &s).unwrap_err();
        assert!(e.to_string().contains("--center-deg"), "{e}");
    }
}
