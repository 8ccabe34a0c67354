//! Host side of `shaders/nlsq.wgsl`: the NLSQ fit of eq 2.17–2.27 for a batch of frames in f32,
//! one workgroup per frame (residuals, `Jᵀ W J` and `Jᵀ W r` by workgroup reduction, the damped
//! 6×6 solve on one invocation, iterations until the frame converged or hit the cap).
//! The contract is [`crate::stages::nlsq`]; the CPU twin is [`crate::cpu::nlsq::nlsq_main`].

use super::kernel::{self, Binding, Kernel, Pass, Usage};
use super::{Gpu, GpuError};
use crate::stages::nlsq::{NlsqFrame, NlsqOut, NlsqParams, NLSQ_WGSL};

/// The NLSQ pipeline's bindings, in order.
pub const BINDINGS: [Binding; 4] = [Binding::Uniform, Binding::Read, Binding::Read, Binding::ReadWrite];

/// The compiled NLSQ pipeline.
#[derive(Debug)]
pub struct NlsqKernel {
    kernel: Kernel,
}

impl NlsqKernel {
    /// Compile `shaders/nlsq.wgsl` on `gpu` (use [`Gpu::nlsq_kernel`] for a cached one).
    pub fn new(gpu: &Gpu) -> Result<NlsqKernel, GpuError> {
        Ok(NlsqKernel { kernel: Kernel::new(gpu, "nlsq.wgsl", NLSQ_WGSL, &BINDINGS)? })
    }

    /// Frames per dispatch for `pixels`-wide frames on this device.
    pub fn chunk_len(gpu: &Gpu, pixels: usize) -> usize {
        let by_frames = kernel::items_per_binding(gpu, (pixels.max(1) * size_of::<f32>()) as u64);
        let by_groups = gpu.device.limits().max_compute_workgroups_per_dimension as u64;
        by_frames.min(by_groups).max(1) as usize
    }

    /// Fit every frame (`setups[i]` with row `i` of `frames`), at most `chunk` frames a dispatch.
    ///
    /// # Panics
    /// When `frames` does not hold exactly one row per setup (a caller bug).
    pub fn run(
        &self,
        gpu: &Gpu,
        params: &NlsqParams,
        setups: &[NlsqFrame],
        frames: &[f32],
        chunk: usize,
    ) -> Result<Vec<NlsqOut>, GpuError> {
        let px = params.counts[0] as usize;
        assert_eq!(frames.len(), setups.len() * px, "frames must hold one row per setup");
        let mut out = Vec::with_capacity(setups.len());
        if setups.is_empty() {
            return Ok(out);
        }
        let chunk = chunk.clamp(1, Self::chunk_len(gpu, px)).min(setups.len());
        let job = NlsqJob::new(gpu, &self.kernel, params, chunk)?;
        for (i, part) in setups.chunks(chunk).enumerate() {
            let start = i * chunk * px;
            job.dispatch(gpu, part, &frames[start..start + part.len() * px], &mut out)?;
        }
        Ok(out)
    }
}

/// Device buffers of one chunk.
#[derive(Debug)]
struct NlsqJob {
    setups: wgpu::Buffer,
    frames: wgpu::Buffer,
    out: wgpu::Buffer,
    readback: wgpu::Buffer,
    group: wgpu::BindGroup,
    kernel: Kernel,
}

impl NlsqJob {
    fn new(gpu: &Gpu, k: &Kernel, params: &NlsqParams, capacity: usize) -> Result<NlsqJob, GpuError> {
        gpu.scoped("nlsq buffers", || {
            let px = params.counts[0] as usize;
            let params_buf = kernel::buffer(gpu, "nlsq params", size_of::<NlsqParams>(), Usage::Uniform);
            kernel::write(gpu, &params_buf, &[*params]);
            let setups = kernel::buffer(gpu, "nlsq setups", capacity * size_of::<NlsqFrame>(), Usage::Input);
            let frames = kernel::buffer(gpu, "nlsq frames", capacity * px * size_of::<f32>(), Usage::Input);
            let out_bytes = capacity * size_of::<NlsqOut>();
            let out = kernel::buffer(gpu, "nlsq out", out_bytes, Usage::Output);
            let readback = kernel::buffer(gpu, "nlsq readback", out_bytes, Usage::Readback);
            let group = k.bind(gpu, &[&params_buf, &setups, &frames, &out]);
            NlsqJob { setups, frames, out, readback, group, kernel: k.clone() }
        })
    }

    fn dispatch(
        &self,
        gpu: &Gpu,
        setups: &[NlsqFrame],
        frames: &[f32],
        out: &mut Vec<NlsqOut>,
    ) -> Result<(), GpuError> {
        let n = setups.len();
        let bytes = (n * size_of::<NlsqOut>()) as u64;
        gpu.scoped("nlsq upload", || {
            kernel::write(gpu, &self.setups, setups);
            kernel::write(gpu, &self.frames, frames);
        })?;
        let pass = Pass { kernel: &self.kernel, group: &self.group, groups: (n as u32, 1) };
        kernel::submit(gpu, "nlsq dispatch", &[pass], &[(&self.out, 0, &self.readback, 0, bytes)])?;
        kernel::read_back(gpu, &self.readback, bytes, |b| kernel::extend_from_bytes(out, b))
    }
}
