//! Host side of the frame renderer's two shaders: `shaders/render.wgsl` (optics: expected
//! electrons per pixel) and `shaders/detector.wgsl` (noise, ADC), run back to back on the device
//! so the electrons never leave it; only the counts and the ideal frame are read back.
//!
//! Optics bindings: 0 = [`OpticsParams`] (uniform), 1 = disc table [`DiscSample`] (storage, read),
//! 2 = sun vectors `[f32; 4]` (read), 3 = electrons `f32` (read_write). Detector bindings:
//! 0 = [`DetectorParams`] (uniform), 1 = gain pattern, 2 = electrons (read), 3 = counts `u32`,
//! 4 = ideal `f32` (read_write). The CPU twins are [`crate::cpu::render`] and
//! [`crate::cpu::detector`]; both shaders run one workgroup per frame on a 2-D grid.

use super::{Gpu, GpuError};
use crate::render::run::{Frames, Renderer};
use crate::render::{pack_suns, DetectorParams, DiscSample, OpticsParams};
use std::sync::Mutex;

/// WGSL source of the optics stage.
pub const RENDER_WGSL: &str = include_str!("../../shaders/render.wgsl");
/// WGSL source of the detector stage.
pub const DETECTOR_WGSL: &str = include_str!("../../shaders/detector.wgsl");

/// Threads per optics workgroup (`WG` in shaders/render.wgsl): one workgroup renders one frame,
/// one thread a pixel (downlevel limits allow 256 invocations a workgroup).
pub const OPTICS_WORKGROUP: u32 = 256;
/// Threads per detector workgroup (`WG` in shaders/detector.wgsl); one workgroup per frame.
pub const DETECTOR_WORKGROUP: u32 = 64;

/// Most frames per dispatch: about 5 KiB of device memory a frame at 256 pixels (electrons,
/// counts, ideal, staging), so 80 MiB, and a dispatch short enough for any watchdog.
pub const MAX_CHUNK_FRAMES: usize = 16384;

/// Loop back edges an llvmpipe/lavapipe invocation may take in all before Mesa silently ends
/// every loop (`LP_MAX_TGSI_LOOP_ITERATIONS`, one counter for the whole shader, never reset).
pub const SOFTWARE_LOOP_BUDGET: u64 = 65_535;

/// Upper bound on the loop back edges one optics invocation takes (shaders/render.wgsl): per
/// pixel it strides over, the disc loop and per sample the depth loop (direct, ghost) and the
/// 8-box loop of `lit_area`; plus the ray-table fill.
pub fn optics_loop_edges(pixels: u32, n_disc: usize, ghost: bool) -> u64 {
    let depths = if ghost { 2 } else { 1 };
    let strides = pixels.div_ceil(OPTICS_WORKGROUP).max(1) as u64;
    let n = n_disc as u64;
    strides * (1 + n * (1 + depths * 9)) + n.div_ceil(OPTICS_WORKGROUP as u64) + 1
}

/// Refuse what a software adapter would get silently wrong (see [`SOFTWARE_LOOP_BUDGET`]).
fn check_budget(gpu: &Gpu, r: &Renderer) -> Result<(), GpuError> {
    let ghost = !r.opts.optics_only && r.sensor.detector.ghost_fraction > 0.0;
    let edges = optics_loop_edges(r.sensor.pixels, r.disc.len(), ghost);
    if gpu.is_software() && edges > SOFTWARE_LOOP_BUDGET {
        return Err(GpuError::Unsupported(format!(
            "{} disc samples on {} pixels need up to {edges} loop iterations an invocation, beyond the \
             {SOFTWARE_LOOP_BUDGET} that {} runs before ending loops early; use a lower sample_scale or \
             the CPU backend",
            r.disc.len(),
            r.sensor.pixels,
            gpu.describe()
        )));
    }
    Ok(())
}

/// Workgroup grid `(x, y)` covering `n` workgroups with at most `max` per dimension.
pub fn grid(n: u32, max: u32) -> (u32, u32) {
    let x = n.clamp(1, max.max(1));
    (x, n.div_ceil(x))
}

fn entry(binding: u32, b: &wgpu::Buffer) -> wgpu::BindGroupEntry<'_> {
    wgpu::BindGroupEntry { binding, resource: b.as_entire_binding() }
}

fn pipeline(
    device: &wgpu::Device,
    label: &'static str,
    source: &str,
    entries: &[wgpu::BindGroupLayoutEntry],
) -> (wgpu::ComputePipeline, wgpu::BindGroupLayout) {
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source: wgpu::ShaderSource::Wgsl(source.to_owned().into()),
    });
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(label), entries });
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(label),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(label),
        layout: Some(&pipeline_layout),
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    });
    (pipeline, layout)
}

/// The compiled optics and detector pipelines, plus the last job's buffers for reuse.
#[derive(Debug)]
pub struct RenderKernel {
    optics: wgpu::ComputePipeline,
    optics_layout: wgpu::BindGroupLayout,
    detector: wgpu::ComputePipeline,
    detector_layout: wgpu::BindGroupLayout,
    /// Buffers of the previous run, reused when large enough (a dataset renders chunk after chunk).
    spare: Mutex<Option<RenderJob>>,
}

impl RenderKernel {
    /// Compile both shaders on `gpu` (use [`Gpu::render_kernel`] for a cached kernel).
    pub fn new(gpu: &Gpu) -> Result<RenderKernel, GpuError> {
        Self::from_sources(gpu, RENDER_WGSL, DETECTOR_WGSL)
    }

    /// Compile the two stages from other WGSL sources with the same bindings (shader work).
    #[doc(hidden)]
    pub fn from_sources(gpu: &Gpu, render_wgsl: &str, detector_wgsl: &str) -> Result<RenderKernel, GpuError> {
        gpu.scoped("render pipelines", || {
            let device = &gpu.device;
            let (optics, optics_layout) = pipeline(
                device,
                "render.wgsl",
                render_wgsl,
                &[
                    super::uniform_entry(0, size_of::<OpticsParams>()),
                    super::storage_entry(1, true),
                    super::storage_entry(2, true),
                    super::storage_entry(3, false),
                ],
            );
            let (detector, detector_layout) = pipeline(
                device,
                "detector.wgsl",
                detector_wgsl,
                &[
                    super::uniform_entry(0, size_of::<DetectorParams>()),
                    super::storage_entry(1, true),
                    super::storage_entry(2, true),
                    super::storage_entry(3, false),
                    super::storage_entry(4, false),
                ],
            );
            RenderKernel { optics, optics_layout, detector, detector_layout, spare: Mutex::new(None) }
        })
    }

    /// Frames per dispatch on this device for `pixels` pixels a frame: bounded by
    /// [`MAX_CHUNK_FRAMES`], the storage-binding and buffer size limits, and the workgroup grid.
    pub fn chunk_len(gpu: &Gpu, pixels: u32) -> usize {
        let limits = gpu.device.limits();
        let binding = limits.max_storage_buffer_binding_size.min(limits.max_buffer_size);
        let by_pixels = binding / (pixels.max(1) as u64 * 4);
        // The staging buffer holds counts and ideal together.
        let by_staging = limits.max_buffer_size / (pixels.max(1) as u64 * 8);
        let by_suns = binding / size_of::<[f32; 4]>() as u64;
        let dim = limits.max_compute_workgroups_per_dimension as u64;
        let by_groups = dim * dim;
        (MAX_CHUNK_FRAMES as u64).min(by_pixels).min(by_staging).min(by_suns).min(by_groups).max(1) as usize
    }

    /// Render frames `first_id ..` for the packed sun vectors `suns` (see
    /// [`crate::render::pack_suns`]), one chunk of at most [`RenderKernel::chunk_len`] frames at
    /// a time.
    pub fn run(&self, gpu: &Gpu, r: &Renderer, first_id: u32, suns: &[[f32; 4]]) -> Result<Frames, GpuError> {
        self.run_chunked(gpu, r, first_id, suns, Self::chunk_len(gpu, r.sensor.pixels))
    }

    /// [`RenderKernel::run`] with at most `chunk` frames per dispatch (clamped to the device's).
    /// Frame ids, hence the random draws, do not depend on `chunk`.
    pub fn run_chunked(
        &self,
        gpu: &Gpu,
        r: &Renderer,
        first_id: u32,
        suns: &[[f32; 4]],
        chunk: usize,
    ) -> Result<Frames, GpuError> {
        check_budget(gpu, r)?;
        let px = r.sensor.pixels as usize;
        let mut out =
            Frames { counts: Vec::with_capacity(suns.len() * px), ideal: Vec::with_capacity(suns.len() * px) };
        if suns.is_empty() {
            return Ok(out);
        }
        let chunk = chunk.clamp(1, Self::chunk_len(gpu, r.sensor.pixels));
        let want = chunk.min(suns.len());
        let spare = self.spare.lock().unwrap_or_else(|p| p.into_inner()).take();
        let mut job = match spare {
            Some(job) if job.fits(r, want) => job,
            _ => {
                drop(spare);
                RenderJob::new(gpu, self, r, want)?
            }
        };
        job.set_renderer(gpu, r)?;
        for (i, part) in suns.chunks(chunk).enumerate() {
            job.upload(gpu, first_id.wrapping_add((i * chunk) as u32), part)?;
            job.dispatch(gpu, true)?;
            job.read_into(gpu, &mut out)?;
        }
        *self.spare.lock().unwrap_or_else(|p| p.into_inner()) = Some(job);
        Ok(out)
    }

    /// Drop the buffers kept from the last run.
    pub fn release_buffers(&self) {
        *self.spare.lock().unwrap_or_else(|p| p.into_inner()) = None;
    }
}

/// Device buffers for one chunk of frames through both stages, reusable across chunks.
#[derive(Debug)]
pub struct RenderJob {
    optics_params: OpticsParams,
    detector_params: DetectorParams,
    optics_buf: wgpu::Buffer,
    detector_buf: wgpu::Buffer,
    disc_buf: wgpu::Buffer,
    gain_buf: wgpu::Buffer,
    suns_buf: wgpu::Buffer,
    counts_buf: wgpu::Buffer,
    ideal_buf: wgpu::Buffer,
    /// Counts then ideal of the chunk, `len * pixels` each.
    readback: wgpu::Buffer,
    optics_group: wgpu::BindGroup,
    detector_group: wgpu::BindGroup,
    optics: wgpu::ComputePipeline,
    detector: wgpu::ComputePipeline,
    max_groups: u32,
    pixels: u32,
    disc_capacity: usize,
    capacity: usize,
    len: usize,
}

impl RenderJob {
    /// Allocate buffers for up to `capacity` frames of `r` (at most [`RenderKernel::chunk_len`]).
    pub fn new(gpu: &Gpu, kernel: &RenderKernel, r: &Renderer, capacity: usize) -> Result<RenderJob, GpuError> {
        let pixels = r.sensor.pixels;
        let capacity = capacity.clamp(1, RenderKernel::chunk_len(gpu, pixels));
        let disc_capacity = r.disc.len().max(1);
        gpu.scoped("render buffers", || {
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
            let frame_bytes = capacity * pixels as usize * 4;
            let optics_buf = buffer("optics params", size_of::<OpticsParams>(), U::UNIFORM | U::COPY_DST);
            let detector_buf = buffer("detector params", size_of::<DetectorParams>(), U::UNIFORM | U::COPY_DST);
            let disc_buf = buffer("disc table", disc_capacity * size_of::<DiscSample>(), U::STORAGE | U::COPY_DST);
            let gain_buf = buffer("gain pattern", pixels.max(1) as usize * 4, U::STORAGE | U::COPY_DST);
            let suns_buf = buffer("render suns", capacity * size_of::<[f32; 4]>(), U::STORAGE | U::COPY_DST);
            let electrons_buf = buffer("electrons", frame_bytes, U::STORAGE);
            let counts_buf = buffer("counts", frame_bytes, U::STORAGE | U::COPY_SRC);
            let ideal_buf = buffer("ideal", frame_bytes, U::STORAGE | U::COPY_SRC);
            let readback = buffer("render readback", 2 * frame_bytes, U::MAP_READ | U::COPY_DST);
            let optics_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("render.wgsl"),
                layout: &kernel.optics_layout,
                entries: &[entry(0, &optics_buf), entry(1, &disc_buf), entry(2, &suns_buf), entry(3, &electrons_buf)],
            });
            let detector_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("detector.wgsl"),
                layout: &kernel.detector_layout,
                entries: &[
                    entry(0, &detector_buf),
                    entry(1, &gain_buf),
                    entry(2, &electrons_buf),
                    entry(3, &counts_buf),
                    entry(4, &ideal_buf),
                ],
            });
            let (optics_params, detector_params) = r.params(0, 0);
            RenderJob {
                optics_params,
                detector_params,
                optics_buf,
                detector_buf,
                disc_buf,
                gain_buf,
                suns_buf,
                counts_buf,
                ideal_buf,
                readback,
                optics_group,
                detector_group,
                optics: kernel.optics.clone(),
                detector: kernel.detector.clone(),
                max_groups: gpu.device.limits().max_compute_workgroups_per_dimension,
                pixels,
                disc_capacity,
                capacity,
                len: 0,
            }
        })
    }

    /// Whether these buffers can render `frames` frames of `r` at a time.
    pub fn fits(&self, r: &Renderer, frames: usize) -> bool {
        self.pixels == r.sensor.pixels && self.disc_capacity >= r.disc.len() && self.capacity >= frames
    }

    /// Cap the workgroup grid's width at `width` (tests: exercises the 2-D grid on few frames).
    #[doc(hidden)]
    pub fn limit_grid_width(&mut self, width: u32) {
        self.max_groups = self.max_groups.min(width.max(1));
    }

    /// Most frames one upload takes.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Take `r`'s parameters, disc table and gain pattern (the buffers must [`RenderJob::fits`]).
    pub fn set_renderer(&mut self, gpu: &Gpu, r: &Renderer) -> Result<(), GpuError> {
        check_budget(gpu, r)?;
        if !self.fits(r, 0) || r.gain.len() != self.pixels as usize {
            return Err(GpuError::Unsupported(format!(
                "render buffers for {} pixels and {} disc samples cannot take {} pixels ({} gains) and {} samples",
                self.pixels,
                self.disc_capacity,
                r.sensor.pixels,
                r.gain.len(),
                r.disc.len()
            )));
        }
        (self.optics_params, self.detector_params) = r.params(0, 0);
        gpu.scoped("render tables", || {
            if !r.disc.is_empty() {
                gpu.queue.write_buffer(&self.disc_buf, 0, bytemuck::cast_slice(&r.disc));
            }
            if !r.gain.is_empty() {
                gpu.queue.write_buffer(&self.gain_buf, 0, bytemuck::cast_slice(&r.gain));
            }
        })
    }

    /// Copy up to [`RenderJob::capacity`] sun vectors for frames `first_id ..` to the device.
    pub fn upload(&mut self, gpu: &Gpu, first_id: u32, suns: &[[f32; 4]]) -> Result<(), GpuError> {
        let suns = &suns[..suns.len().min(self.capacity)];
        self.len = suns.len();
        self.optics_params.n_frames = self.len as u32;
        self.detector_params.n_frames = self.len as u32;
        self.detector_params.first_id = first_id;
        gpu.scoped("render upload", || {
            gpu.queue.write_buffer(&self.optics_buf, 0, bytemuck::bytes_of(&self.optics_params));
            gpu.queue.write_buffer(&self.detector_buf, 0, bytemuck::bytes_of(&self.detector_params));
            if !suns.is_empty() {
                gpu.queue.write_buffer(&self.suns_buf, 0, bytemuck::cast_slice(suns));
            }
        })
    }

    /// Run optics then detector over the uploaded frames and wait; with `copy`, also stage the
    /// counts and ideal frames for [`RenderJob::read_into`].
    pub fn dispatch(&self, gpu: &Gpu, copy: bool) -> Result<(), GpuError> {
        if self.len == 0 {
            return Ok(());
        }
        let (gx, gy) = grid(self.len as u32, self.max_groups);
        let submission = gpu.scoped("render dispatch", || {
            let mut encoder =
                gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("render") });
            for (label, pipeline, group) in
                [("optics", &self.optics, &self.optics_group), ("detector", &self.detector, &self.detector_group)]
            {
                let mut pass = encoder
                    .begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(label), timestamp_writes: None });
                pass.set_pipeline(pipeline);
                pass.set_bind_group(0, group, &[]);
                pass.dispatch_workgroups(gx, gy, 1);
            }
            if copy {
                let bytes = (self.len * self.pixels as usize * 4) as u64;
                encoder.copy_buffer_to_buffer(&self.counts_buf, 0, &self.readback, 0, bytes);
                encoder.copy_buffer_to_buffer(&self.ideal_buf, 0, &self.readback, bytes, bytes);
            }
            gpu.queue.submit([encoder.finish()])
        })?;
        gpu.device.poll(wgpu::PollType::Wait { submission_index: Some(submission), timeout: None })?;
        Ok(())
    }

    /// Map the staged frames and append counts and ideal values to `out`.
    pub fn read_into(&self, gpu: &Gpu, out: &mut Frames) -> Result<(), GpuError> {
        if self.len == 0 {
            return Ok(());
        }
        let bytes = self.len * self.pixels as usize * 4;
        let slice = self.readback.slice(..2 * bytes as u64);
        super::map_read(gpu, &slice)?;
        {
            let view = slice.get_mapped_range().map_err(|e| GpuError::Map(e.to_string()))?;
            let (counts, ideal) = view.split_at(bytes);
            out.counts.extend(counts.chunks_exact(4).map(bytemuck::pod_read_unaligned::<u32>));
            out.ideal.extend(ideal.chunks_exact(4).map(bytemuck::pod_read_unaligned::<f32>));
        }
        self.readback.unmap();
        Ok(())
    }
}

/// Render frames `first_id ..` for `suns` on the GPU: both stages on the device, chunked within
/// its limits; the GPU twin of [`Renderer::render_cpu`].
pub fn render(gpu: &Gpu, r: &Renderer, first_id: u32, suns: &[[f64; 3]]) -> anyhow::Result<Frames> {
    let kernel = gpu.render_kernel()?;
    Ok(kernel.run(gpu, r, first_id, &pack_suns(suns))?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_match_the_shaders() {
        // 28 scalars of 4 bytes; the WGSL structs have the same members in the same order.
        assert_eq!(size_of::<OpticsParams>(), 112);
        assert_eq!(size_of::<DetectorParams>(), 48);
        assert_eq!(size_of::<DiscSample>(), 16);
    }

    #[test]
    fn loop_budget_allows_sample_scale_up_to_7() {
        let samples = |scale: usize| 64 * scale * scale;
        assert!(optics_loop_edges(256, samples(7), true) <= SOFTWARE_LOOP_BUDGET);
        assert!(optics_loop_edges(256, samples(8), true) > SOFTWARE_LOOP_BUDGET);
        assert!(optics_loop_edges(512, samples(4), true) <= SOFTWARE_LOOP_BUDGET);
    }

    #[test]
    fn grid_covers_every_workgroup() {
        assert_eq!(grid(1, 65535), (1, 1));
        assert_eq!(grid(65535, 65535), (65535, 1));
        assert_eq!(grid(65536, 65535), (65535, 2));
        assert_eq!(grid(0, 65535), (1, 0));
        for n in [1u32, 7, 100, 65_535, 65_536, 200_000, 4_000_000] {
            let (x, y) = grid(n, 65535);
            assert!(x <= 65535 && y <= 65535 && x as u64 * y as u64 >= n as u64);
            assert!((x as u64 * (y as u64 - 1)) < n as u64, "no empty row for {n}");
        }
    }
}
