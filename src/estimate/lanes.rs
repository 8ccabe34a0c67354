//! The CPU lanes path of a per-frame fit, shared by NLSQ and the profile fit: chunks of
//! [`LANE_CHUNK`] frames over rayon, each prepared (detection, matching) frame by frame, the
//! frames that matched compacted into blocks of [`LANES`] and fitted in lockstep as a workgroup
//! runs its invocations, then finished frame by frame; no allocation per frame or chunk once the
//! per-thread scratch has grown.

use super::{
    finalize, prepare_with, Detected, EstimateOptions, FrameContext, FrameEstimate, Prepared, Refined, Status,
};
use crate::cpu::nlsq_lanes::LANES;
use crate::detect::Layout;
use crate::sensor::Sensor;
use bytemuck::Zeroable;
use rayon::prelude::*;

/// Frames per rayon task of the lanes path.
pub const LANE_CHUNK: usize = 64;

/// A fit stage as the lanes path sees it.
pub trait LaneFit: Sync {
    /// Per-frame setup block of the stage's contract.
    type Setup: Copy + Zeroable;
    /// Per-frame result block.
    type Out: Copy + Zeroable;
    /// Per-thread scratch of the lockstep fit.
    type Scratch: Default;
    /// The array layout the frames are prepared with.
    fn layout(&self) -> &Layout;
    /// Starting point and windows of one prepared frame.
    fn lane_setup(&self, ctx: &FrameContext<'_>) -> Self::Setup;
    /// Fit up to [`LANES`] frames in lockstep (`rows[l]` is lane `l`'s frame).
    fn fit_lanes(&self, setups: &[Self::Setup], rows: &[&[f32]], out: &mut [Self::Out], scratch: &mut Self::Scratch);
    /// The refined logical peaks of one fit, or why it failed.
    fn lane_finish(&self, setup: &Self::Setup, out: &Self::Out) -> Result<Refined, Status>;
}

/// Per-thread scratch, reused from chunk to chunk.
struct Work<S, C> {
    median: Vec<f32>,
    lanes: C,
    /// The chunk's frames to fit: row in the chunk, detection and matching, setup.
    fits: Vec<(usize, Prepared, S)>,
    /// `fits` in the order they are fitted ([`lockstep_key`]).
    order: Vec<(u64, u32)>,
}

impl<S, C: Default> Default for Work<S, C> {
    fn default() -> Self {
        Work { median: Vec::new(), lanes: C::default(), fits: Vec::new(), order: Vec::new() }
    }
}

/// Estimate every frame of `frames` (row-major, `sensor.pixels` per row) through `fit`'s lanes.
pub fn estimate_lanes<F: LaneFit>(
    fit: &F,
    sensor: &Sensor,
    frames: &[f32],
    dets: Option<&[Detected]>,
    opts: &EstimateOptions,
) -> Vec<FrameEstimate> {
    let px = sensor.pixels as usize;
    let mut out = vec![FrameEstimate::failed(Status::NoPeaks, 0); frames.len() / px.max(1)];
    out.par_chunks_mut(LANE_CHUNK).zip(frames.par_chunks(LANE_CHUNK * px)).enumerate().for_each_init(
        Work::default,
        |w, (c, (o, chunk))| {
            let dets = dets.map(|d| &d[c * LANE_CHUNK..c * LANE_CHUNK + o.len()]);
            estimate_chunk(fit, sensor, opts, chunk, dets, o, w)
        },
    );
    out
}

/// One chunk of [`estimate_lanes`].
fn estimate_chunk<F: LaneFit>(
    fit: &F,
    sensor: &Sensor,
    opts: &EstimateOptions,
    chunk: &[f32],
    dets: Option<&[Detected]>,
    out: &mut [FrameEstimate],
    w: &mut Work<F::Setup, F::Scratch>,
) {
    let layout = fit.layout();
    let inverse = sensor.inverse_model();
    let px = layout.pixels;
    w.fits.clear();
    for (i, frame) in chunk.chunks(px).enumerate() {
        match prepare_with(frame, dets.map(|d| &d[i]), layout, opts, &mut w.median) {
            Err((f, n)) => out[i] = FrameEstimate::failed(f.into(), n),
            Ok(prep) => {
                let setup = fit.lane_setup(&FrameContext { frame, prep: &prep });
                w.fits.push((i, prep, setup));
            }
        }
    }
    // A lane's fit does not depend on the other lanes of its block, so the chunk's frames are
    // fitted in an order that puts alike frames (same peak order, nearby peaks) in one block.
    w.order.clear();
    w.order.extend(w.fits.iter().enumerate().map(|(j, f)| (lockstep_key(&f.1), j as u32)));
    w.order.sort_unstable();
    for block in w.order.chunks(LANES) {
        let block: [Option<&(usize, Prepared, F::Setup)>; LANES] =
            std::array::from_fn(|l| block.get(l).map(|&(_, j)| &w.fits[j as usize]));
        let n = block.iter().flatten().count();
        let setups: [F::Setup; LANES] = std::array::from_fn(|l| block[l].map(|b| b.2).unwrap_or_else(F::Setup::zeroed));
        let rows: [&[f32]; LANES] =
            std::array::from_fn(|l| block[l].map(|b| &chunk[b.0 * px..(b.0 + 1) * px]).unwrap_or(&[]));
        let mut fits = [F::Out::zeroed(); LANES];
        fit.fit_lanes(&setups[..n], &rows[..n], &mut fits, &mut w.lanes);
        for ((i, prep, setup), r) in block.iter().flatten().zip(&fits) {
            out[*i] = match fit.lane_finish(setup, r) {
                Ok(refined) => finalize(&inverse, layout, prep, refined),
                Err(s) => FrameEstimate::failed(s, prep.peaks),
            };
        }
    }
}

/// Frames whose logical peaks lie in the same order along the array, with the same blend, and
/// near the same place sort together: their lanes then take the same branches (the same pixel
/// slots see the same peaks) and converge in about the same number of steps.
fn lockstep_key(prep: &Prepared) -> u64 {
    let u = prep.matched.u;
    let rank = |k: usize| u.iter().filter(|&&v| v < u[k]).count() as u64;
    let order = (0..4).fold(0, |acc, k| acc * 4 + rank(k));
    let blended = prep.matched.blended.is_some() as u64;
    let place = u[0] as u32 as u64; // saturating: below 0 (or NaN) is 0
    (blended << 40) | (order << 32) | place
}
