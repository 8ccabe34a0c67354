//! Host side of `shaders/forward.wgsl`: the forward model for a batch of sun vectors in f32.
//! The contract (blocks, status codes, workgroup size) is [`crate::stages::forward`]; the CPU
//! twin is [`crate::cpu::forward`].

use super::kernel::{self, Binding, Kernel, Pass, Usage};
use super::{Gpu, GpuError};
use crate::sensor::Sensor;
use crate::stages::forward::{ForwardOut, ForwardParams, FORWARD_WGSL, MAX_CHUNK, WORKGROUP_SIZE};

/// The forward pipeline's bindings, in order.
pub const BINDINGS: [Binding; 3] = [Binding::Uniform, Binding::Read, Binding::ReadWrite];

/// The compiled forward pipeline.
#[derive(Debug)]
pub struct ForwardKernel {
    kernel: Kernel,
}

impl ForwardKernel {
    /// Compile `shaders/forward.wgsl` on `gpu` (use [`Gpu::forward_kernel`] for a cached one).
    pub fn new(gpu: &Gpu) -> Result<ForwardKernel, GpuError> {
        Ok(ForwardKernel { kernel: Kernel::new(gpu, "forward.wgsl", FORWARD_WGSL, &BINDINGS)? })
    }

    /// Sun vectors per dispatch on this device.
    pub fn chunk_len(gpu: &Gpu) -> usize {
        let by_binding = kernel::items_per_binding(gpu, size_of::<ForwardOut>() as u64);
        let by_groups = gpu.device.limits().max_compute_workgroups_per_dimension as u64 * WORKGROUP_SIZE as u64;
        (MAX_CHUNK as u64).min(by_binding).min(by_groups).max(1) as usize
    }

    /// Evaluate every sun vector (packed with [`crate::stages::forward::pack_sun`]): upload,
    /// dispatch and read back, one chunk of at most [`ForwardKernel::chunk_len`] vectors at a time.
    pub fn run(&self, gpu: &Gpu, sensor: &Sensor, suns: &[[f32; 4]]) -> Result<Vec<ForwardOut>, GpuError> {
        self.run_chunked(gpu, sensor, suns, Self::chunk_len(gpu))
    }

    /// [`ForwardKernel::run`] with at most `chunk` vectors per dispatch (clamped to the device's).
    pub fn run_chunked(
        &self,
        gpu: &Gpu,
        sensor: &Sensor,
        suns: &[[f32; 4]],
        chunk: usize,
    ) -> Result<Vec<ForwardOut>, GpuError> {
        let mut out = Vec::with_capacity(suns.len());
        if suns.is_empty() {
            return Ok(out);
        }
        let chunk = chunk.clamp(1, Self::chunk_len(gpu));
        let mut job = ForwardJob::new(gpu, self, sensor, chunk.min(suns.len()))?;
        for part in suns.chunks(chunk) {
            job.upload(gpu, part)?;
            job.dispatch(gpu, true)?;
            job.read_into(gpu, &mut out)?;
        }
        Ok(out)
    }
}

/// Device buffers for one chunk of the forward kernel, reusable across chunks.
#[derive(Debug)]
pub struct ForwardJob {
    params: ForwardParams,
    params_buf: wgpu::Buffer,
    suns_buf: wgpu::Buffer,
    out_buf: wgpu::Buffer,
    readback: wgpu::Buffer,
    group: wgpu::BindGroup,
    kernel: Kernel,
    capacity: usize,
    len: usize,
}

impl ForwardJob {
    /// Allocate buffers for up to `capacity` sun vectors (at most [`ForwardKernel::chunk_len`]).
    pub fn new(gpu: &Gpu, fk: &ForwardKernel, sensor: &Sensor, capacity: usize) -> Result<ForwardJob, GpuError> {
        let capacity = capacity.clamp(1, ForwardKernel::chunk_len(gpu));
        gpu.scoped("forward buffers", || {
            let params_buf = kernel::buffer(gpu, "forward params", size_of::<ForwardParams>(), Usage::Uniform);
            let suns_buf = kernel::buffer(gpu, "forward suns", capacity * size_of::<[f32; 4]>(), Usage::Input);
            let out_bytes = capacity * size_of::<ForwardOut>();
            let out_buf = kernel::buffer(gpu, "forward out", out_bytes, Usage::Output);
            let readback = kernel::buffer(gpu, "forward readback", out_bytes, Usage::Readback);
            let group = fk.kernel.bind(gpu, &[&params_buf, &suns_buf, &out_buf]);
            ForwardJob {
                params: ForwardParams::new(sensor, 0),
                params_buf,
                suns_buf,
                out_buf,
                readback,
                group,
                kernel: fk.kernel.clone(),
                capacity,
                len: 0,
            }
        })
    }

    /// Most sun vectors one upload takes.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Copy up to [`ForwardJob::capacity`] sun vectors (and the matching count) to the device.
    pub fn upload(&mut self, gpu: &Gpu, suns: &[[f32; 4]]) -> Result<(), GpuError> {
        let suns = &suns[..suns.len().min(self.capacity)];
        self.len = suns.len();
        self.params.count[0] = self.len as u32;
        gpu.scoped("forward upload", || {
            kernel::write(gpu, &self.params_buf, &[self.params]);
            kernel::write(gpu, &self.suns_buf, suns);
        })
    }

    /// Run the kernel over the uploaded vectors and wait for it; with `copy`, also stage the
    /// results for [`ForwardJob::read_into`].
    pub fn dispatch(&self, gpu: &Gpu, copy: bool) -> Result<(), GpuError> {
        if self.len == 0 {
            return Ok(());
        }
        let pass =
            Pass { kernel: &self.kernel, group: &self.group, groups: ((self.len as u32).div_ceil(WORKGROUP_SIZE), 1) };
        let bytes = (self.len * size_of::<ForwardOut>()) as u64;
        let copies = [(&self.out_buf, 0, &self.readback, 0, bytes)];
        kernel::submit(gpu, "forward dispatch", &[pass], if copy { &copies } else { &[] })
    }

    /// Map the staged results and append them to `out`.
    pub fn read_into(&self, gpu: &Gpu, out: &mut Vec<ForwardOut>) -> Result<(), GpuError> {
        if self.len == 0 {
            return Ok(());
        }
        let bytes = (self.len * size_of::<ForwardOut>()) as u64;
        kernel::read_back(gpu, &self.readback, bytes, |b| kernel::extend_from_bytes(out, b))
    }
}
