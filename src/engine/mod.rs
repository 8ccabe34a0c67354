//! The engine: which backend runs the batch stages, with one meaning of `--backend auto` for
//! every command, and one entry point per stage that runs the WGSL kernel or its CPU twin.
//!
//! The rule: `auto` takes a hardware GPU (discrete, integrated or virtual adapter) when there is
//! one and the CPU twins otherwise; a software adapter (Mesa lavapipe, llvmpipe) is used only
//! when asked for with `gpu`, because on a CPU it runs 15–30× slower than the twins. The engine
//! never prints: [`Engine::resolve`] returns the choice and the reason for the caller to log.

use crate::gpu::{Gpu, GpuError};
use crate::sensor::Sensor;
use crate::stages::forward::{pack_suns, ForwardOut};
use crate::stages::image_normal::{ImageNormalFrame, ImageNormalOut, ImageNormalParams};
use crate::stages::nlsq::{NlsqFrame, NlsqOut, NlsqParams};
use crate::stages::profile::{ProfileFrame, ProfileOut, ProfileParams};
use crate::stages::render::{Frames, RenderSetup};
use rayon::prelude::*;

/// Which engine runs the batch stages, as chosen on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Backend {
    /// A hardware GPU when there is one, else the CPU twins (a software adapter is not used).
    #[default]
    Auto,
    /// A GPU adapter, software (lavapipe) if no hardware one exists; an error if none.
    Gpu,
    /// The CPU twins (rayon).
    Cpu,
}

/// A resolved [`Backend`]: the engine that will actually run.
// One per run, never stored in bulk: boxing the Gpu would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Engine {
    /// The GPU path.
    Gpu(Gpu),
    /// The CPU twins.
    Cpu,
}

/// What [`Engine::resolve`] chose and why, for the caller to log once.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Choice {
    /// `"gpu"` or `"cpu"`.
    pub engine: &'static str,
    /// E.g. `auto: NVIDIA H100 (DiscreteGpu, vulkan)` or `auto: only a software adapter, ...`.
    pub reason: String,
}

impl std::fmt::Display for Choice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "backend {} ({})", self.engine, self.reason)
    }
}

impl Engine {
    /// Resolve `backend` by the rule of this module.
    pub fn resolve(backend: Backend) -> Result<(Engine, Choice), GpuError> {
        let choice = |engine, reason: String| Choice { engine, reason };
        Ok(match backend {
            Backend::Cpu => (Engine::Cpu, choice("cpu", "requested".into())),
            Backend::Gpu => {
                let gpu = Gpu::new()?;
                let c = choice("gpu", format!("requested: {}", gpu.describe()));
                (Engine::Gpu(gpu), c)
            }
            // The adapter's type is known before a device exists: a software one is declined
            // without paying for its device.
            Backend::Auto => match Gpu::best_adapter() {
                Ok(a) if a.get_info().device_type != wgpu::DeviceType::Cpu => {
                    let gpu = Gpu::from_adapter(a)?;
                    let c = choice("gpu", format!("auto: {}", gpu.describe()));
                    (Engine::Gpu(gpu), c)
                }
                Ok(a) => {
                    let what = crate::gpu::describe(&a.get_info());
                    let reason = format!("auto: only a software adapter, {what}; --backend gpu uses it");
                    (Engine::Cpu, choice("cpu", reason))
                }
                Err(e) => (Engine::Cpu, choice("cpu", format!("auto: {e}"))),
            },
        })
    }

    /// `"gpu"` or `"cpu"`.
    pub fn name(&self) -> &'static str {
        match self {
            Engine::Gpu(_) => "gpu",
            Engine::Cpu => "cpu",
        }
    }

    /// The GPU, when this engine runs on one.
    pub fn gpu(&self) -> Option<&Gpu> {
        match self {
            Engine::Gpu(g) => Some(g),
            Engine::Cpu => None,
        }
    }

    /// Stage `forward`: the forward model of every sun vector, as the shader's [`ForwardOut`]:
    /// the f32 kernel (chunked) or the f64 model over rayon.
    pub fn forward(&self, sensor: &Sensor, suns: &[[f64; 3]]) -> Result<Vec<ForwardOut>, GpuError> {
        match self {
            Engine::Gpu(gpu) => gpu.forward_kernel()?.run(gpu, sensor, &pack_suns(suns)),
            Engine::Cpu => Ok(suns.par_iter().map(|&s| ForwardOut::from_result(&sensor.forward(s))).collect()),
        }
    }

    /// Stages `render` then `detector`: frames `first_id ..` for the sun vectors `suns`.
    pub fn render(&self, setup: &RenderSetup, first_id: u32, suns: &[[f64; 3]]) -> Result<Frames, GpuError> {
        let packed = crate::stages::render::pack_suns(suns);
        match self {
            Engine::Gpu(gpu) => gpu.render_kernel()?.run(gpu, setup, first_id, &packed),
            Engine::Cpu => Ok(crate::cpu::render::render_frames(setup, first_id, &packed)),
        }
    }

    /// [`Engine::render`]'s ideal frames alone, for callers that read no counts: the CPU twins
    /// draw no noise for them ([`crate::cpu::render::render_ideal`], the same values); a GPU runs
    /// both stages and keeps the ideal frames.
    pub fn render_ideal(&self, setup: &RenderSetup, first_id: u32, suns: &[[f64; 3]]) -> Result<Vec<f32>, GpuError> {
        let packed = crate::stages::render::pack_suns(suns);
        match self {
            Engine::Gpu(gpu) => Ok(gpu.render_kernel()?.run(gpu, setup, first_id, &packed)?.ideal),
            Engine::Cpu => Ok(crate::cpu::render::render_ideal(setup, first_id, &packed)),
        }
    }

    /// Stages `render` then `detector` over several sensors at once: `parts` of `setups`, their
    /// sun vectors in part order (see [`crate::stages::render::RenderBatch`]); on a GPU as few
    /// dispatches as fit, each frame reading its own sensor block.
    pub fn render_batch(
        &self,
        setups: &[RenderSetup],
        parts: &[crate::stages::render::BatchPart],
        suns: &[[f64; 3]],
    ) -> Result<Frames, GpuError> {
        let packed = crate::stages::render::pack_suns(suns);
        match self {
            Engine::Gpu(gpu) => gpu.render_kernel()?.run_batch(gpu, setups, parts, &packed),
            Engine::Cpu => Ok(crate::cpu::render::render_batch(setups, parts, &packed)),
        }
    }

    /// Stage `nlsq`: the fit of every frame (`setups[i]` with row `i` of `frames`).
    pub fn nlsq(&self, params: &NlsqParams, setups: &[NlsqFrame], frames: &[f32]) -> Result<Vec<NlsqOut>, GpuError> {
        match self {
            Engine::Gpu(gpu) => gpu.nlsq_kernel()?.run(gpu, params, setups, frames, usize::MAX),
            Engine::Cpu => {
                let mut out = vec![bytemuck::Zeroable::zeroed(); setups.len()];
                crate::cpu::nlsq::nlsq_main(params, setups, frames, &mut out);
                Ok(out)
            }
        }
    }

    /// Stage `profile`: the profile-matched fit of every frame (`setups[i]` with row `i` of
    /// `frames`).
    pub fn profile(
        &self,
        params: &ProfileParams,
        setups: &[ProfileFrame],
        frames: &[f32],
    ) -> Result<Vec<ProfileOut>, GpuError> {
        match self {
            Engine::Gpu(gpu) => {
                gpu.profile_kernel()?.run(gpu, params, params.counts[0] as usize, setups, frames, usize::MAX)
            }
            Engine::Cpu => {
                let mut out = vec![bytemuck::Zeroable::zeroed(); setups.len()];
                crate::cpu::profile::profile_main(params, setups, frames, &mut out);
                Ok(out)
            }
        }
    }

    /// Stage `image_normal`: every frame's image-domain normal-equation blocks (`frames[i]` with
    /// frame `i`'s rows; [`crate::stages::image_normal`]). A software adapter that would end the
    /// shader's loops early is refused.
    pub fn image_normal(
        &self,
        params: &ImageNormalParams,
        frames: &[ImageNormalFrame],
        rows: &[f32],
    ) -> Result<Vec<ImageNormalOut>, GpuError> {
        match self {
            Engine::Gpu(gpu) => {
                let edges = crate::stages::image_normal::loop_edges(params.counts[0]);
                if gpu.is_software() && edges > crate::stages::render::SOFTWARE_LOOP_BUDGET {
                    return Err(GpuError::Unsupported(format!(
                        "image_normal: {edges} loop iterations per invocation exceed the software adapter's {}",
                        crate::stages::render::SOFTWARE_LOOP_BUDGET
                    )));
                }
                gpu.image_normal_kernel()?.run(gpu, params, params.row_len(), frames, rows, usize::MAX)
            }
            Engine::Cpu => {
                let mut out = vec![bytemuck::Zeroable::zeroed(); frames.len()];
                crate::cpu::image_normal::image_normal_main(params, frames, rows, &mut out);
                Ok(out)
            }
        }
    }
}
