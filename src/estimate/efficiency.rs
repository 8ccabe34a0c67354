//! Efficiency over the field of view: every estimator's pair-position error on a dataset's
//! frames against the Cramér–Rao bound of the rendered peak shape
//! ([`super::crlb::rendered_bounds`]), binned by the sun's angle off the boresight. The table
//! and figure of `suncal estimate --report`.

use super::crlb::{pair_position, rendered_bounds};
use super::{estimate_frames, Algorithm, EstimateOptions, FrameEstimate, NoiseModel, Status};
use crate::detect::Layout;
use crate::engine::Engine;
use crate::gpu::GpuError;
use crate::render::run::Renderer;
use crate::render::RenderOptions;
use crate::sensor::Sensor;

/// One estimator in one band of off-boresight angle.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EfficiencyBin {
    pub algorithm: String,
    pub zeta_lo_deg: f64,
    pub zeta_hi_deg: f64,
    /// Frames ok for this estimator (of those with a bound).
    pub n: usize,
    /// RMS pair-position error over both families \[px\].
    pub rms_px: f64,
    /// RMS bound over the same frames \[px\].
    pub bound_px: f64,
    /// `rms / bound`: 1 is efficient (bias counts: one frame per point).
    pub efficiency: f64,
    /// The row over every band (the last of each algorithm).
    pub overall: bool,
}

/// Band width of the table \[deg\].
pub const BAND_DEG: f64 = 10.0;

/// The study's frames: at most `max_frames` of those whose four peaks are distinct, evenly
/// spread over the set, each with its truth pair positions and bound.
struct Point {
    index: usize,
    zeta_deg: f64,
    pair: [f64; 2],
    bound: [f64; 2],
}

fn points(sensor: &Sensor, noise: &NoiseModel, truth: &[[f64; 3]], max_frames: usize) -> Vec<Point> {
    let layout = Layout::new(sensor);
    let eligible: Vec<usize> =
        (0..truth.len()).filter(|&i| sensor.forward(truth[i]).is_ok_and(|p| p.physical_count() == 4)).collect();
    let step = eligible.len().div_ceil(max_frames.max(1)).max(1);
    let quiet = Renderer::new(sensor, RenderOptions { noise: false, ..RenderOptions::default() }, 0);
    let chosen: Vec<usize> = eligible.into_iter().step_by(step).collect();
    // Every study frame's bound renders in one batch.
    let suns: Vec<[f64; 3]> = chosen.iter().map(|&i| truth[i]).collect();
    let bounds = rendered_bounds(&quiet, noise, &suns);
    chosen
        .into_iter()
        .zip(bounds)
        .filter_map(|(i, bound)| {
            let s = truth[i];
            let m = sensor.forward(s).ok()?.positions();
            let u: [f64; 4] = std::array::from_fn(|k| layout.u_of_m(Layout::family(k), m[k]));
            let zeta_deg = (s[0].hypot(s[1])).atan2(s[2]).to_degrees();
            Some(Point { index: i, zeta_deg, pair: [u[0], u[2]], bound: bound? })
        })
        .collect()
}

/// Every algorithm of `algorithms` on the study frames of `frames` (row-major, one row per
/// truth sun in the mounting frame), its errors against the bound, by band and over all
/// (the last row of each algorithm, `zeta` 0 to the largest band's end).
pub fn field_efficiency(
    sensor: &Sensor,
    frames: &[f32],
    truth: &[[f64; 3]],
    quantised: bool,
    algorithms: &[Algorithm],
    engine: &Engine,
    max_frames: usize,
) -> Result<Vec<EfficiencyBin>, GpuError> {
    let px = sensor.pixels as usize;
    let mut noise = NoiseModel::from_sensor(sensor);
    noise.quantised = quantised;
    let pts = points(sensor, &noise, truth, max_frames);
    let subset: Vec<f32> = pts.iter().flat_map(|p| frames[p.index * px..(p.index + 1) * px].iter().copied()).collect();
    let layout = Layout::new(sensor);
    let bands = pts.iter().map(|p| (p.zeta_deg / BAND_DEG) as usize).max().map_or(0, |b| b + 1);
    let mut out = Vec::new();
    for &alg in algorithms {
        let mut opts = EstimateOptions::new(sensor, alg);
        opts.noise = noise;
        let results = estimate_frames(sensor, &subset, &opts, engine)?;
        let mut sums = vec![(0usize, 0.0, 0.0); bands + 1];
        for (p, r) in pts.iter().zip(&results) {
            let Some(e) = pair_errors(r, p, &layout) else { continue };
            let b = (p.zeta_deg / BAND_DEG) as usize;
            for slot in [b, bands] {
                sums[slot].0 += 1;
                sums[slot].1 += e[0] * e[0] + e[1] * e[1];
                sums[slot].2 += p.bound[0] * p.bound[0] + p.bound[1] * p.bound[1];
            }
        }
        for (b, &(n, e2, b2)) in sums.iter().enumerate() {
            let (lo, hi) = if b == bands {
                (0.0, bands as f64 * BAND_DEG)
            } else {
                (b as f64 * BAND_DEG, (b + 1) as f64 * BAND_DEG)
            };
            let nn = (2 * n).max(1) as f64;
            out.push(EfficiencyBin {
                algorithm: alg.name().to_string(),
                zeta_lo_deg: lo,
                zeta_hi_deg: hi,
                n,
                rms_px: (e2 / nn).sqrt(),
                bound_px: (b2 / nn).sqrt(),
                efficiency: if b2 > 0.0 { (e2 / b2).sqrt() } else { f64::NAN },
                overall: b == bands,
            });
        }
    }
    Ok(out)
}

/// The two pair-position errors of an ok estimate [px].
fn pair_errors(r: &FrameEstimate, p: &Point, layout: &Layout) -> Option<[f64; 2]> {
    let m = r.m.filter(|_| r.status == Status::Ok)?;
    let u: [f64; 4] = std::array::from_fn(|k| layout.u_of_m(Layout::family(k), m[k]));
    Some([pair_position(&u, layout, 0) - p.pair[0], pair_position(&u, layout, 1) - p.pair[1]])
}

/// The table: one line per band, estimators side by side (`rms / bound`), and the overall row.
pub fn table(bins: &[EfficiencyBin], algorithms: &[Algorithm]) -> String {
    let mut s = String::from("efficiency against the rendered-shape Cramér–Rao bound (rms / bound, pair positions)\n");
    s += &format!("{:<14}{:>10}", "zeta [deg]", "bound [px]");
    for a in algorithms {
        s += &format!("{:>14}", a.name());
    }
    s.push('\n');
    let first = algorithms.first().map(|a| a.name()).unwrap_or_default();
    for lead in bins.iter().filter(|b| b.algorithm == first) {
        let label =
            if lead.overall { "all".to_string() } else { format!("{:.0}-{:.0}", lead.zeta_lo_deg, lead.zeta_hi_deg) };
        s += &format!("{label:<14}{:>10.5}", lead.bound_px);
        for a in algorithms {
            let b = bins
                .iter()
                .find(|b| b.algorithm == a.name() && b.overall == lead.overall && b.zeta_lo_deg == lead.zeta_lo_deg);
            match b {
                Some(b) if b.n > 0 => s += &format!("{:>9.3} ({:>3})", b.efficiency, b.n),
                _ => s += &format!("{:>14}", "-"),
            }
        }
        s.push('\n');
    }
    s
}
