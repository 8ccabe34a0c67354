//! Host side of `shaders/nlsq.wgsl`: the NLSQ fit of eq 2.17–2.27 for a batch of frames in f32,
//! one workgroup per frame (residuals, `Jᵀ W J` and `Jᵀ W r` by workgroup reduction, the
//! damped 6×6 solve on one invocation, iterations until the frame converged or hit the cap).
//!
//! Bindings: 0 = [`NlsqParams`] (uniform), 1 = [`NlsqFrame`] per frame (storage, read),
//! 2 = the frames' pixels, `f32`, row-major `[frame][pixel]` (storage, read),
//! 3 = [`NlsqOut`] per frame (storage, read_write).
//! The CPU twin is [`crate::cpu::nlsq::nlsq_main`], in f64 and the shader's shape.

use super::{Gpu, GpuError};
use crate::detect::Layout;
use crate::estimate::nlsq::NlsqConfig;
use crate::estimate::width_model::WidthModel;
use crate::estimate::NoiseModel;
use bytemuck::{Pod, Zeroable};

/// WGSL source of the NLSQ kernel.
pub const NLSQ_WGSL: &str = include_str!("../../shaders/nlsq.wgsl");

/// Invocations per workgroup (one workgroup per frame), `@workgroup_size` in the shader: one
/// NVIDIA warp; a frame's windows hold ~40 pixels, so wider groups only add idle lanes and
/// barrier cost (64 was half as fast on lavapipe).
pub const WORKGROUP_SIZE: u32 = 32;

/// Fit status codes; keep in sync with shaders/nlsq.wgsl.
/// The step fell below the tolerances.
pub const NLSQ_CONVERGED: u32 = 0;
/// The iteration cap was reached first.
pub const NLSQ_MAX_ITER: u32 = 1;
/// A position moved further than `max_shift_px` from its start.
pub const NLSQ_MOVED: u32 = 2;
/// A parameter became NaN or infinite.
pub const NLSQ_NOT_FINITE: u32 = 3;
/// No usable pixel in the windows (all saturated, or empty windows).
pub const NLSQ_NO_PIXELS: u32 = 4;

/// Bit of [`NlsqParams::counts`]`[3]`: weight residuals by the noise model's inverse variance.
pub const FLAG_WEIGHTED: u32 = 1;

/// Uniform parameters shared by every frame of a dispatch.
/// Keep in sync with `struct NlsqParams` in shaders/nlsq.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct NlsqParams {
    /// Eq 3.4 of the x family: `(a, b, c, x0)`, sigma as a function of u_x1 [px].
    pub width_x: [f32; 4],
    /// Eq 3.4 of the y family.
    pub width_y: [f32; 4],
    /// `(spacing_x, spacing_y, delta_x, delta_y)` of the [`Layout`] [px].
    pub geom: [f32; 4],
    /// `(1 / e_per_adu, read + quantisation variance [ADU²], bias [ADU], saturation level [ADU])`.
    pub noise: [f32; 4],
    /// `(tol_px, tol_rel, max_shift_px, lambda0)`.
    pub solver: [f32; 4],
    /// `(pixels, chip_pixels, max_iter, flags)`.
    pub counts: [u32; 4],
}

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

/// One frame's starting point and pixel windows.
/// Keep in sync with `struct NlsqFrame` in shaders/nlsq.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct NlsqFrame {
    /// Starting amplitudes `a1..a4` of eq 2.18 [ADU above background].
    pub amp: [f32; 4],
    /// `(d_x, d_y, ref_x, ref_y)`: the fitted positions are `u_x1 = ref_x + d_x`,
    /// `u_y1 = ref_y + d_y` (chip-1 coordinates); refs are integers so `k - ref` is exact in f32.
    pub pos: [f32; 4],
    /// Pixel windows `[lo[i], hi[i])`, disjoint; unused ones have `lo == hi`.
    pub lo: [u32; 4],
    /// Ends of the windows (exclusive).
    pub hi: [u32; 4],
    /// `(background [ADU], 0, 0, 0)`: subtracted before the fit, held fixed.
    pub misc: [f32; 4],
    /// Peak j's amplitude is parameter `tie[j]` (normally j): a logical peak merged with one of
    /// the other family (the 3-peak case) takes its pair partner's amplitude, since the two
    /// merged amplitudes alone are not identifiable when the peaks coincide.
    pub tie: [u32; 4],
}

/// One frame's fit. Keep in sync with `struct NlsqOut` in shaders/nlsq.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct NlsqOut {
    /// Fitted amplitudes `a1..a4`.
    pub amp: [f32; 4],
    /// `(d_x, d_y, residual rms [ADU], weighted chi-square per pixel)`.
    pub pos: [f32; 4],
    /// `(iterations, status, pixels used, 0)`; status is one of the `NLSQ_*` codes.
    pub info: [u32; 4],
}

impl NlsqOut {
    /// LM trials taken.
    pub fn iterations(&self) -> u32 {
        self.info[0]
    }
    /// One of the `NLSQ_*` codes.
    pub fn status(&self) -> u32 {
        self.info[1]
    }
}

/// The compiled NLSQ pipeline and its bind-group layout.
#[derive(Debug)]
pub struct NlsqKernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

fn entry(binding: u32, ty: wgpu::BufferBindingType) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer { ty, has_dynamic_offset: false, min_binding_size: None },
        count: None,
    }
}

impl NlsqKernel {
    /// Compile `shaders/nlsq.wgsl` on `gpu`.
    pub fn new(gpu: &Gpu) -> Result<NlsqKernel, GpuError> {
        gpu.scoped("nlsq pipeline", || {
            let device = &gpu.device;
            let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("nlsq.wgsl"),
                source: wgpu::ShaderSource::Wgsl(NLSQ_WGSL.into()),
            });
            use wgpu::BufferBindingType as B;
            let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("nlsq"),
                entries: &[
                    entry(0, B::Uniform),
                    entry(1, B::Storage { read_only: true }),
                    entry(2, B::Storage { read_only: true }),
                    entry(3, B::Storage { read_only: false }),
                ],
            });
            let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("nlsq"),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
            let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some("nlsq"),
                layout: Some(&pipeline_layout),
                module: &module,
                entry_point: Some("main"),
                compilation_options: Default::default(),
                cache: None,
            });
            NlsqKernel { pipeline, layout }
        })
    }

    /// Frames per dispatch on this device for `pixels`-pixel frames: bounded by the workgroup
    /// count of one dimension and the storage-binding size of the frame buffer.
    pub fn chunk_len(gpu: &Gpu, pixels: usize) -> usize {
        let limits = gpu.device.limits();
        let binding = limits.max_storage_buffer_binding_size.min(limits.max_buffer_size);
        let by_frames = binding / (pixels.max(1) * size_of::<f32>()) as u64;
        let by_groups = limits.max_compute_workgroups_per_dimension as u64;
        by_frames.min(by_groups).max(1) as usize
    }

    /// Fit every frame: `frames` holds `setups.len()` rows of `params.counts[0]` pixels.
    /// Uploads, dispatches and reads back one chunk of at most `chunk` frames at a time
    /// (clamped to [`NlsqKernel::chunk_len`]).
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
        let job = NlsqJob::new(gpu, self, params, chunk)?;
        for (i, part) in setups.chunks(chunk).enumerate() {
            let start = i * chunk * px;
            job.dispatch(gpu, part, &frames[start..start + part.len() * px], &mut out)?;
        }
        Ok(out)
    }
}

/// Device buffers for one chunk, reused across chunks.
#[derive(Debug)]
struct NlsqJob {
    setups: wgpu::Buffer,
    frames: wgpu::Buffer,
    out: wgpu::Buffer,
    readback: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    pipeline: wgpu::ComputePipeline,
}

impl NlsqJob {
    fn new(gpu: &Gpu, kernel: &NlsqKernel, params: &NlsqParams, capacity: usize) -> Result<NlsqJob, GpuError> {
        gpu.scoped("nlsq buffers", || {
            let device = &gpu.device;
            let buffer = |label, size: usize, usage| {
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(label),
                    size: size as u64,
                    usage,
                    mapped_at_creation: false,
                })
            };
            use wgpu::BufferUsages as U;
            let px = params.counts[0] as usize;
            let params_buf = buffer("nlsq params", size_of::<NlsqParams>(), U::UNIFORM | U::COPY_DST);
            gpu.queue.write_buffer(&params_buf, 0, bytemuck::bytes_of(params));
            let setups = buffer("nlsq setups", capacity * size_of::<NlsqFrame>(), U::STORAGE | U::COPY_DST);
            let frames = buffer("nlsq frames", capacity * px * size_of::<f32>(), U::STORAGE | U::COPY_DST);
            let out_bytes = capacity * size_of::<NlsqOut>();
            let out = buffer("nlsq out", out_bytes, U::STORAGE | U::COPY_SRC);
            let readback = buffer("nlsq readback", out_bytes, U::MAP_READ | U::COPY_DST);
            let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("nlsq"),
                layout: &kernel.layout,
                entries: &[
                    wgpu::BindGroupEntry { binding: 0, resource: params_buf.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 1, resource: setups.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 2, resource: frames.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 3, resource: out.as_entire_binding() },
                ],
            });
            NlsqJob { setups, frames, out, readback, bind_group, pipeline: kernel.pipeline.clone() }
        })
    }

    /// Upload one chunk, fit it, and append its results to `out`.
    fn dispatch(
        &self,
        gpu: &Gpu,
        setups: &[NlsqFrame],
        frames: &[f32],
        out: &mut Vec<NlsqOut>,
    ) -> Result<(), GpuError> {
        let n = setups.len();
        let bytes = (n * size_of::<NlsqOut>()) as u64;
        let submission = gpu.scoped("nlsq dispatch", || {
            gpu.queue.write_buffer(&self.setups, 0, bytemuck::cast_slice(setups));
            gpu.queue.write_buffer(&self.frames, 0, bytemuck::cast_slice(frames));
            let mut encoder =
                gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("nlsq") });
            {
                let mut pass = encoder
                    .begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("nlsq"), timestamp_writes: None });
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &self.bind_group, &[]);
                pass.dispatch_workgroups(n as u32, 1, 1);
            }
            encoder.copy_buffer_to_buffer(&self.out, 0, &self.readback, 0, bytes);
            gpu.queue.submit([encoder.finish()])
        })?;
        gpu.device.poll(wgpu::PollType::Wait { submission_index: Some(submission), timeout: None })?;
        let slice = self.readback.slice(..bytes);
        super::map_read(gpu, &slice)?;
        {
            let view = slice.get_mapped_range().map_err(|e| GpuError::Map(e.to_string()))?;
            out.extend(view.chunks_exact(size_of::<NlsqOut>()).map(bytemuck::pod_read_unaligned::<NlsqOut>));
        }
        self.readback.unmap();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_match_the_shader() {
        assert_eq!(size_of::<NlsqParams>(), 96);
        assert_eq!(size_of::<NlsqFrame>(), 96);
        assert_eq!(size_of::<NlsqOut>(), 48);
    }
}
