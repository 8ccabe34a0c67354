//! Host side of a per-frame fit stage: one workgroup per frame, bindings (uniform params,
//! per-frame setups, the frames' f32 pixels, per-frame results). The profile stage
//! (`shaders/profile.wgsl`) runs through it; a stage gives only its WGSL, its Pod blocks and
//! where the pixel count sits in its params.

use super::kernel::{self, Binding, Kernel, Pass, Usage};
use super::{Gpu, GpuError};
use bytemuck::Pod;
use std::marker::PhantomData;

/// The bindings of every fit stage, in order.
pub const BINDINGS: [Binding; 4] = [Binding::Uniform, Binding::Read, Binding::Read, Binding::ReadWrite];

/// A compiled fit stage with params `P`, per-frame setup `S` and per-frame result `O`.
#[derive(Debug)]
pub struct FitKernel<P, S, O> {
    kernel: Kernel,
    _blocks: PhantomData<fn(P, S) -> O>,
}

impl<P: Pod, S: Pod, O: Pod> FitKernel<P, S, O> {
    /// Compile `wgsl` (entry point `main`, one workgroup per frame) on `gpu`.
    pub fn new(gpu: &Gpu, name: &'static str, wgsl: &str) -> Result<Self, GpuError> {
        Ok(FitKernel { kernel: Kernel::new(gpu, name, wgsl, &BINDINGS)?, _blocks: PhantomData })
    }

    /// Frames per dispatch for `pixels`-wide frames on this device.
    pub fn chunk_len(gpu: &Gpu, pixels: usize) -> usize {
        let by_frames = kernel::items_per_binding(gpu, (pixels.max(1) * size_of::<f32>()) as u64);
        let by_groups = gpu.device.limits().max_compute_workgroups_per_dimension as u64;
        by_frames.min(by_groups).max(1) as usize
    }

    /// Fit every frame (`setups[i]` with row `i` of `frames`, `pixels` wide), at most `chunk`
    /// frames a dispatch (and no more than a binding holds).
    ///
    /// # Panics
    /// When `frames` does not hold exactly one row per setup (a caller bug).
    pub fn run(
        &self,
        gpu: &Gpu,
        params: &P,
        pixels: usize,
        setups: &[S],
        frames: &[f32],
        chunk: usize,
    ) -> Result<Vec<O>, GpuError> {
        assert_eq!(frames.len(), setups.len() * pixels, "frames must hold one row per setup");
        let mut out = Vec::with_capacity(setups.len());
        if setups.is_empty() {
            return Ok(out);
        }
        let chunk = chunk.clamp(1, Self::chunk_len(gpu, pixels)).min(setups.len());
        let job = self.job(gpu, params, pixels, chunk)?;
        for (i, part) in setups.chunks(chunk).enumerate() {
            let start = i * chunk * pixels;
            job.dispatch(gpu, part, &frames[start..start + part.len() * pixels], &mut out)?;
        }
        Ok(out)
    }

    fn job(&self, gpu: &Gpu, params: &P, pixels: usize, capacity: usize) -> Result<FitJob<'_>, GpuError> {
        let name = self.kernel.name;
        gpu.scoped("fit buffers", || {
            let params_buf = kernel::buffer(gpu, name, size_of::<P>(), Usage::Uniform);
            kernel::write(gpu, &params_buf, &[*params]);
            let setups = kernel::buffer(gpu, name, capacity * size_of::<S>(), Usage::Input);
            let frames = kernel::buffer(gpu, name, capacity * pixels * size_of::<f32>(), Usage::Input);
            let out_bytes = capacity * size_of::<O>();
            let out = kernel::buffer(gpu, name, out_bytes, Usage::Output);
            let readback = kernel::buffer(gpu, name, out_bytes, Usage::Readback);
            let group = self.kernel.bind(gpu, &[&params_buf, &setups, &frames, &out]);
            FitJob { setups, frames, out, readback, group, kernel: &self.kernel, out_size: size_of::<O>() }
        })
    }
}

/// Device buffers of one chunk.
struct FitJob<'k> {
    setups: wgpu::Buffer,
    frames: wgpu::Buffer,
    out: wgpu::Buffer,
    readback: wgpu::Buffer,
    group: wgpu::BindGroup,
    kernel: &'k Kernel,
    out_size: usize,
}

impl FitJob<'_> {
    fn dispatch<S: Pod, O: Pod>(
        &self,
        gpu: &Gpu,
        setups: &[S],
        frames: &[f32],
        out: &mut Vec<O>,
    ) -> Result<(), GpuError> {
        let n = setups.len();
        let bytes = (n * self.out_size) as u64;
        gpu.scoped("fit upload", || {
            kernel::write(gpu, &self.setups, setups);
            kernel::write(gpu, &self.frames, frames);
        })?;
        let pass = Pass { kernel: self.kernel, group: &self.group, groups: (n as u32, 1) };
        kernel::submit(gpu, "fit dispatch", &[pass], &[(&self.out, 0, &self.readback, 0, bytes)])?;
        kernel::read_back(gpu, &self.readback, bytes, |b| kernel::extend_from_bytes(out, b))
    }
}
