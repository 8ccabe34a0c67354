//! Non-linear least squares (thesis §2.3.2, eq 2.17–2.27): the four-Gaussian image model fitted
//! by Gauss–Newton with Levenberg–Marquardt damping, six parameters `a1..a4, m_x1, m_y1` (eq
//! 2.20), each pair's spacing fixed by the geometry and the gap ([`Layout`]), the background
//! estimated from the frame and held fixed, sigma constant or from the width model (eq 3.4).
//!
//! The iteration itself is [`crate::cpu::nlsq`] (CPU twin, f64) and `shaders/nlsq.wgsl`
//! (GPU, f32, [`crate::gpu::nlsq`]); this module builds each frame's starting point and pixel
//! windows ([`Nlsq::setup`]), reads the result back ([`Nlsq::finish`]) and runs batches.

use super::{
    finalize, prepare_with, EstimateOptions, Estimator, FrameContext, FrameEstimate, Refined, Status, Workspace,
};
use crate::cpu::nlsq_lanes::{fit_block_on, LaneScratch};
use crate::detect::Layout;
use crate::engine::Engine;
use crate::estimate::width_model::WidthModel;
use crate::gpu::GpuError;
use crate::sensor::{NoiseModel, Sensor};
use crate::stages::nlsq::{NlsqFrame, NlsqOut, NlsqParams, FLAG_WEIGHTED, NLSQ_CONVERGED};
use rayon::prelude::*;

/// Solver settings of the NLSQ fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NlsqConfig {
    /// Most LM trials (each one evaluation of the model over the windows).
    pub max_iter: u32,
    /// Converged when both position steps are below this \[px\] ...
    pub tol_px: f64,
    /// ... and every amplitude step below this fraction of the amplitude.
    pub tol_rel: f64,
    /// A position that moves further than this from its start has diverged \[px\].
    pub max_shift_px: f64,
    /// Initial Marquardt damping (relative to the Jacobi-scaled normal equations).
    pub lambda0: f64,
    /// Weight residuals by the noise model's inverse variance (iteratively reweighted: the
    /// Poisson-plus-read-noise likelihood's score equation); `false` is the thesis' eq 2.27.
    pub weighted: bool,
    /// Each peak's window reaches this many sigmas either side of its coarse position.
    pub window_sigmas: f64,
    /// Which CPU path fits the frames of a batch (the GPU runs the kernel whatever this says).
    pub cpu: CpuFit,
}

/// The CPU path of a batch's NLSQ fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum CpuFit {
    /// Blocks of [`LANES`](crate::cpu::simd::LANES) frames in f32 lanes, in lockstep
    /// ([`crate::cpu::nlsq_lanes`]), on the best instruction set of this CPU (AVX2 + FMA where
    /// it has them).
    #[default]
    Lanes,
    /// The same lanes on the build's baseline instruction set (SSE2 on x86-64), for
    /// comparisons; same results bit for bit.
    LanesBaseline,
    /// The scalar f64 twin frame by frame ([`crate::cpu::nlsq`]): the reference.
    Scalar,
}

impl CpuFit {
    /// Whether this is a lanes path.
    pub fn is_lanes(self) -> bool {
        self != CpuFit::Scalar
    }

    /// The instruction set the lanes run on.
    pub fn isa(self) -> crate::cpu::simd::Isa {
        match self {
            CpuFit::LanesBaseline => crate::cpu::simd::Isa::Baseline,
            _ => crate::cpu::simd::Isa::current(),
        }
    }
}

impl Default for NlsqConfig {
    fn default() -> Self {
        NlsqConfig {
            max_iter: 50,
            tol_px: 1e-5,
            tol_rel: 1e-5,
            max_shift_px: 3.0,
            lambda0: 1e-3,
            weighted: true,
            window_sigmas: 4.0,
            cpu: CpuFit::Lanes,
        }
    }
}

impl NlsqConfig {
    /// With an iteration cap; rejects 0.
    pub fn with_max_iter(mut self, n: u32) -> Result<Self, String> {
        if n == 0 {
            return Err("max_iter must be at least 1".into());
        }
        self.max_iter = n;
        Ok(self)
    }
}

// The kernel's uniform block is built here, where its domain types live (the contract in
// `stages::nlsq` stays below the estimator).
impl NlsqParams {
    /// Fold the layout, width model, noise model and solver settings into the uniform block.
    pub fn new(
        layout: &Layout,
        width: &WidthModel,
        noise: &NoiseModel,
        sat_level: f64,
        cfg: &NlsqConfig,
    ) -> NlsqParams {
        let f = |v: f64| v as f32;
        NlsqParams {
            width_x: width.x.to_f32(),
            width_y: width.y.to_f32(),
            geom: [f(layout.spacing[0]), f(layout.spacing[1]), f(layout.delta[0]), f(layout.delta[1])],
            noise: [f(1.0 / noise.e_per_adu), f(noise.floor_variance()), f(noise.bias_adu), f(sat_level)],
            solver: [f(cfg.tol_px), f(cfg.tol_rel), f(cfg.max_shift_px), f(cfg.lambda0)],
            counts: [
                layout.pixels as u32,
                layout.chip as u32,
                cfg.max_iter,
                if cfg.weighted { FLAG_WEIGHTED } else { 0 },
            ],
        }
    }
}
/// The NLSQ estimator: layout, width model and the kernel's uniform block.
#[derive(Debug, Clone)]
pub struct Nlsq {
    pub layout: Layout,
    pub width: WidthModel,
    pub config: NlsqConfig,
    pub params: NlsqParams,
}

impl Nlsq {
    /// The estimator for `layout` with the options' width, noise model, saturation and solver.
    pub fn new(layout: Layout, opts: &EstimateOptions) -> Nlsq {
        let params = NlsqParams::new(&layout, &opts.width, &opts.noise, opts.saturation_adu, &opts.nlsq);
        Nlsq { layout, width: opts.width, config: opts.nlsq, params }
    }

    /// Starting point and windows of one prepared frame: integer references at the rounded
    /// coarse `u_x1`, `u_y1`; amplitudes from the pixel nearest each coarse peak; a window of
    /// `window_sigmas` sigmas either side of every logical peak, merged into at most four
    /// disjoint pixel ranges. A blended x/y pair (merged into one maximum, the 3-peak case, or
    /// closer than `blend_px`) is left out, as §2.3.3 does for linear-phase: each pair is then
    /// fitted on its other member, the spacing fixed (two overlapping flat-topped strips are a
    /// shape no pair of Gaussians fits, and the misfit would pull both pairs); the blended
    /// peaks keep their partners' amplitudes (tied). Runs on this CPU's best instruction set
    /// (`setup_on`).
    pub fn setup(&self, ctx: &FrameContext<'_>) -> NlsqFrame {
        setup_on(crate::cpu::simd::Isa::current(), self, ctx)
    }

    /// [`Nlsq::setup`]'s body, inlined into each instruction set's [`setup_on`].
    #[inline(always)]
    fn setup_frame(&self, ctx: &FrameContext<'_>) -> NlsqFrame {
        let (frame, mt) = (ctx.frame, &ctx.prep.matched);
        let bg = ctx.background();
        let m = mt.m(&self.layout);
        let refs = [mt.u[0].round(), mt.u[2].round()];
        let mut amp = [0.0f32; 4];
        let mut ranges = [(0usize, 0usize); 4];
        for k in 0..4 {
            let f = Layout::family(k);
            let sigma = self.width.family(f).sigma(mt.u[2 * f]);
            let c = m[k].round().clamp(0.0, (frame.len() - 1) as f64) as usize;
            let share = if mt.is_blended(k) { 0.5 } else { 1.0 };
            amp[k] = ((frame[c] as f64 - bg) * share).max(1.0) as f32;
            let half = (self.config.window_sigmas * sigma).ceil() as usize;
            if !mt.is_blended(k) {
                ranges[k] = (c.saturating_sub(half), (c + half + 1).min(frame.len()));
            }
        }
        let (lo, hi) = merge_ranges(ranges);
        let mut tie = [0, 1, 2, 3];
        if let Some((i, j)) = mt.blended {
            for k in [i, j] {
                let partner = k ^ 1;
                tie[k] = partner as u32;
                amp[k] = amp[partner];
            }
        }
        NlsqFrame {
            amp,
            pos: [(mt.u[0] - refs[0]) as f32, (mt.u[2] - refs[1]) as f32, refs[0] as f32, refs[1] as f32],
            lo,
            hi,
            misc: [bg as f32, 0.0, 0.0, 0.0],
            tie,
        }
    }

    /// The fit's logical peaks in chip-1 coordinates, or why it failed (any status other than
    /// converged, or a peak whose amplitude went to zero or below: `diverged`).
    pub fn finish(&self, setup: &NlsqFrame, out: &NlsqOut) -> Result<Refined, Status> {
        if out.status() != NLSQ_CONVERGED || out.amp.iter().any(|&a| !(a > 0.0)) {
            return Err(Status::Diverged);
        }
        let ux = setup.pos[2] as f64 + out.pos[0] as f64;
        let uy = setup.pos[3] as f64 + out.pos[1] as f64;
        let s = self.layout.spacing;
        Ok(Refined {
            u: [ux, ux + s[0], uy, uy + s[1]],
            iterations: out.iterations(),
            residual_rms: Some(out.pos[2] as f64),
        })
    }
}

crate::cpu::simd::dispatch! {
    /// [`Nlsq::setup`] compiled for `isa`: on AVX2 its six roundings are instructions, not libm
    /// calls; nothing is fused, so the setups are the same on both.
    fn setup_on(nlsq: &Nlsq, ctx: &FrameContext<'_>) -> NlsqFrame {
        nlsq.setup_frame(ctx)
    }
}

/// Merge four `[lo, hi)` ranges into sorted disjoint ones (unused slots `lo == hi == 0`).
pub fn merge_ranges(mut r: [(usize, usize); 4]) -> ([u32; 4], [u32; 4]) {
    r.sort_unstable();
    let mut lo = [0u32; 4];
    let mut hi = [0u32; 4];
    let mut n = 0;
    for (a, b) in r {
        if b <= a {
            continue;
        }
        if n > 0 && a <= hi[n - 1] as usize {
            hi[n - 1] = hi[n - 1].max(b as u32);
        } else {
            lo[n] = a as u32;
            hi[n] = b as u32;
            n += 1;
        }
    }
    (lo, hi)
}

impl Estimator for Nlsq {
    fn refine(&self, ctx: &FrameContext<'_>, _ws: &mut Workspace) -> Result<Refined, Status> {
        let setup = self.setup(ctx);
        let out = crate::cpu::nlsq::fit_frame(&self.params, &setup, ctx.frame);
        self.finish(&setup, &out)
    }
}

/// NLSQ of every frame on the CPU through the lanes path ([`super::lanes`]; [`fit_block_on`] fits
/// eight frames in lockstep).
pub fn estimate_lanes(
    sensor: &Sensor,
    frames: &[f32],
    dets: Option<&[super::Detected]>,
    opts: &EstimateOptions,
) -> Vec<FrameEstimate> {
    super::lanes::estimate_lanes(&Nlsq::new(Layout::new(sensor), opts), sensor, frames, dets, opts)
}

impl super::lanes::LaneFit for Nlsq {
    type Setup = NlsqFrame;
    type Out = NlsqOut;
    type Scratch = LaneScratch;
    fn layout(&self) -> &Layout {
        &self.layout
    }
    fn lane_setup(&self, ctx: &FrameContext<'_>) -> NlsqFrame {
        self.setup(ctx)
    }
    fn fit_lanes(&self, setups: &[NlsqFrame], rows: &[&[f32]], out: &mut [NlsqOut], scratch: &mut LaneScratch) {
        fit_block_on(self.config.cpu.isa(), &self.params, setups, rows, out, scratch)
    }
    fn lane_finish(&self, setup: &NlsqFrame, out: &NlsqOut) -> Result<Refined, Status> {
        self.finish(setup, out)
    }
}

/// Frames per GPU block: detection and matching for a block on the CPU, then one upload and
/// dispatch, then the inverse model; bounds memory whatever the dataset size.
pub const GPU_BLOCK: usize = 65_536;

/// What the CPU stage leaves for the GPU stage of one frame.
enum Stage {
    Failed(FrameEstimate),
    Fit(Box<super::Prepared>, NlsqFrame),
}

/// NLSQ of every frame as one batch per block: [`prepare`](crate::estimate::prepare) and
/// [`Nlsq::setup`] over rayon, the fits by the engine's `nlsq` stage (the WGSL kernel on a GPU),
/// [`finalize`] over rayon.
pub fn estimate_batched(
    engine: &Engine,
    sensor: &Sensor,
    frames: &[f32],
    dets: Option<&[super::Detected]>,
    opts: &EstimateOptions,
) -> Result<Vec<FrameEstimate>, GpuError> {
    let px = sensor.pixels as usize;
    let layout = Layout::new(sensor);
    let inverse = sensor.inverse_model();
    let nlsq = Nlsq::new(layout, opts);
    let mut out = Vec::with_capacity(frames.len() / px.max(1));
    for (b, block) in frames.chunks(GPU_BLOCK * px).enumerate() {
        let first = b * GPU_BLOCK;
        let block_dets = dets.map(|d| &d[first..first + block.len() / px.max(1)]);
        let stages: Vec<Stage> = block
            .par_chunks(px)
            .enumerate()
            .map_init(Vec::new, |scratch, (i, frame)| {
                match prepare_with(frame, block_dets.map(|d| &d[i]), &layout, opts, scratch) {
                    Err((f, n)) => Stage::Failed(FrameEstimate::failed(f.into(), n)),
                    Ok(prep) => {
                        let setup = nlsq.setup(&FrameContext { frame, prep: &prep });
                        Stage::Fit(Box::new(prep), setup)
                    }
                }
            })
            .collect();
        let fit: Vec<usize> = (0..stages.len()).filter(|&i| matches!(stages[i], Stage::Fit(..))).collect();
        let setups: Vec<NlsqFrame> =
            fit.iter().map(|&i| if let Stage::Fit(_, s) = &stages[i] { *s } else { unreachable!() }).collect();
        let mut packed = Vec::with_capacity(fit.len() * px);
        for &i in &fit {
            packed.extend_from_slice(&block[i * px..(i + 1) * px]);
        }
        let mut results = engine.nlsq(&nlsq.params, &setups, &packed)?.into_iter();
        let mut done = Vec::with_capacity(stages.len());
        for st in stages {
            done.push(match st {
                Stage::Failed(e) => e,
                Stage::Fit(prep, setup) => {
                    let r = results.next().ok_or_else(|| GpuError::Map("fewer NLSQ results than frames".into()))?;
                    match nlsq.finish(&setup, &r) {
                        Ok(refined) => finalize(&inverse, &layout, &prep, refined),
                        Err(s) => FrameEstimate::failed(s, prep.peaks),
                    }
                }
            });
        }
        out.extend(done);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The AVX2 clones of the preparation and of the NLSQ setup give the baseline's, to the bit,
    /// on noisy frames over the field of view (blended pairs and cut peaks among them).
    #[test]
    fn preparation_and_setup_are_the_same_on_both_instruction_sets() {
        use crate::cpu::simd::Isa;
        use crate::estimate::synth::{draw, expected_frame, truth, SynthSpec};
        use rand::SeedableRng;
        // (Without AVX2 both calls run the baseline; CI's machines have it.)
        let sensor = Sensor::ss411();
        let opts = EstimateOptions::new(&sensor, super::super::Algorithm::Nlsq);
        let layout = Layout::new(&sensor);
        let nlsq = Nlsq::new(layout, &opts);
        let (spec, noise) = (SynthSpec::default(), NoiseModel::from_sensor(&sensor));
        let mut rng = rand::rngs::StdRng::seed_from_u64(23);
        let (mut set_up, mut failed, mut left_out) = (0, 0, 0);
        for i in 0..500 {
            let (a, b) = (i as f64 * 0.61, 2.6 * (i as f64 / 500.0));
            let Ok(t) = truth(&sensor, &spec, [b * a.cos(), b * a.sin(), 1.0]) else { continue };
            let frame = draw(&expected_frame(&layout, &spec.width, t.u, t.amp, spec.background_adu), &noise, &mut rng);
            let det = super::super::detected(&frame, &opts.detect, &mut Vec::new());
            let [x, y] = [Isa::Baseline, Isa::Avx2]
                .map(|isa| super::super::prepare_detected_on(isa, &frame, &det, &layout, &opts));
            assert_eq!(x, y, "frame {i}");
            let Ok(prep) = x else {
                failed += 1;
                continue;
            };
            let ctx = FrameContext { frame: &frame, prep: &prep };
            let [p, q] = [Isa::Baseline, Isa::Avx2].map(|isa| setup_on(isa, &nlsq, &ctx));
            assert_eq!(bytemuck::bytes_of(&p), bytemuck::bytes_of(&q), "frame {i}");
            set_up += 1;
            left_out += prep.excluded.contains(&true) as usize;
        }
        assert!(set_up > 300 && left_out > 5, "set up {set_up}, with peaks left out {left_out}, failed {failed}");
    }

    #[test]
    fn ranges_merge() {
        let (lo, hi) = merge_ranges([(30, 40), (10, 20), (18, 25), (50, 51)]);
        assert_eq!((lo, hi), ([10, 30, 50, 0], [25, 40, 51, 0]));
        let (lo, hi) = merge_ranges([(0, 5), (5, 9), (3, 4), (0, 0)]);
        assert_eq!((lo, hi), ([0, 0, 0, 0], [9, 0, 0, 0]));
    }

    #[test]
    fn config_builder_rejects_zero() {
        assert!(NlsqConfig::default().with_max_iter(0).unwrap_err().contains("at least 1"));
        assert_eq!(NlsqConfig::default().with_max_iter(7).unwrap().max_iter, 7);
    }
}
