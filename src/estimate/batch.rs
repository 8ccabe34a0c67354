//! One batch of a per-frame fit stage run through the engine: detection, matching and the
//! stage's setup on the CPU over rayon, the fits of a whole block in one engine call (a WGSL
//! dispatch on a GPU, the CPU twin otherwise), then the inverse model over rayon.

use super::{finalize, prepare_with, EstimateOptions, FrameContext, FrameEstimate, Prepared, Refined, Status};
use crate::detect::Layout;
use crate::gpu::GpuError;
use crate::sensor::Sensor;
use rayon::prelude::*;

/// Frames per block: bounds memory whatever the dataset size.
pub const BLOCK: usize = 65_536;

/// A fit stage as the batch runner sees it.
pub trait FitStage: Sync {
    /// Per-frame setup block of the stage's contract.
    type Setup: Copy + Send + Sync;
    /// Per-frame result block.
    type Out: Copy + Send;
    /// Starting point and windows of one prepared frame.
    fn setup(&self, ctx: &FrameContext<'_>) -> Self::Setup;
    /// Fit every frame of a block (`frames` holds one row per setup).
    fn fit(&self, setups: &[Self::Setup], frames: &[f32]) -> Result<Vec<Self::Out>, GpuError>;
    /// The refined logical peaks of one fit, or why it failed.
    fn finish(&self, setup: &Self::Setup, out: &Self::Out) -> Result<Refined, Status>;
}

/// Estimate every frame of `frames` through `stage`, [`BLOCK`] frames at a time.
pub fn estimate_batched<F: FitStage>(
    stage: &F,
    sensor: &Sensor,
    frames: &[f32],
    dets: Option<&[super::Detected]>,
    opts: &EstimateOptions,
) -> Result<Vec<FrameEstimate>, GpuError> {
    let px = sensor.pixels as usize;
    let layout = Layout::new(sensor);
    let inverse = sensor.inverse_model();
    let mut out = Vec::with_capacity(frames.len() / px.max(1));
    for (b, block) in frames.chunks(BLOCK * px.max(1)).enumerate() {
        let first = b * BLOCK;
        let block_dets = dets.map(|d| &d[first..first + block.len() / px.max(1)]);
        let prepared: Vec<Result<(Prepared, F::Setup), FrameEstimate>> = block
            .par_chunks(px)
            .enumerate()
            .map_init(Vec::new, |scratch, (i, frame)| {
                match prepare_with(frame, block_dets.map(|d| &d[i]), &layout, opts, scratch) {
                    Err((f, n)) => Err(FrameEstimate::failed(f.into(), n)),
                    Ok(prep) => {
                        let setup = stage.setup(&FrameContext { frame, prep: &prep });
                        Ok((prep, setup))
                    }
                }
            })
            .collect();
        let fitted: Vec<usize> = (0..prepared.len()).filter(|&i| prepared[i].is_ok()).collect();
        let setups: Vec<F::Setup> = prepared.iter().filter_map(|p| p.as_ref().ok().map(|(_, s)| *s)).collect();
        let mut packed = Vec::with_capacity(fitted.len() * px);
        for &i in &fitted {
            packed.extend_from_slice(&block[i * px..(i + 1) * px]);
        }
        let results = stage.fit(&setups, &packed)?;
        if results.len() != setups.len() {
            return Err(GpuError::Map(format!("{} fit results for {} frames", results.len(), setups.len())));
        }
        let mut next = results.iter();
        let done: Vec<FrameEstimate> = prepared
            .into_iter()
            .map(|p| match p {
                Err(e) => e,
                Ok((prep, setup)) => {
                    let r = next.next().expect("one result per fitted frame, checked above");
                    match stage.finish(&setup, r) {
                        Ok(refined) => finalize(&inverse, &layout, &prep, refined),
                        Err(s) => FrameEstimate::failed(s, prep.peaks),
                    }
                }
            })
            .collect();
        out.extend(done);
    }
    Ok(out)
}
