//! Host side of the frame renderer's two shaders: `shaders/render.wgsl` (optics: expected
//! electrons per pixel) and `shaders/detector.wgsl` (noise, ADC), run back to back on the device
//! so the electrons never leave it; only the counts and the ideal frame are read back.
//! The contracts are [`crate::stages::render`] and [`crate::stages::detector`]; the CPU twins
//! [`crate::cpu::render`] and [`crate::cpu::detector`]. Both shaders run one workgroup per frame
//! on a 2-D grid.

use super::kernel::{self, Binding, Kernel, Pass, Usage};
use super::{Gpu, GpuError};
use crate::stages::detector::{DetectorParams, DETECTOR_WGSL};
use crate::stages::render::{
    optics_loop_edges, DiscSample, Frames, OpticsParams, RenderBatch, RenderSetup, DIFFRACTION_FRESNEL, MAX_BLOCKS,
    MAX_CHUNK_FRAMES, RENDER_WGSL, SOFTWARE_LOOP_BUDGET,
};
use std::sync::Mutex;

/// The optics stage's bindings: param blocks, disc table, suns, electrons.
pub const OPTICS_BINDINGS: [Binding; 4] = [Binding::Uniform, Binding::Read, Binding::Read, Binding::ReadWrite];
/// The detector stage's bindings: param blocks, gain, electrons, counts, ideal.
pub const DETECTOR_BINDINGS: [Binding; 5] =
    [Binding::Uniform, Binding::Read, Binding::Read, Binding::ReadWrite, Binding::ReadWrite];

/// Refuse what a software adapter would get silently wrong (see [`SOFTWARE_LOOP_BUDGET`]).
fn check_budget(gpu: &Gpu, r: &RenderSetup) -> Result<(), GpuError> {
    check_budget_of(gpu, r.pixels(), r.disc.len(), r.ghost(), r.diffraction())
}

fn check_budget_of(gpu: &Gpu, pixels: u32, n_disc: usize, ghost: bool, diffraction: bool) -> Result<(), GpuError> {
    let edges = optics_loop_edges(pixels, n_disc, ghost, diffraction);
    if gpu.is_software() && edges > SOFTWARE_LOOP_BUDGET {
        return Err(GpuError::Unsupported(format!(
            "{} disc samples on {} pixels need up to {edges} loop iterations an invocation, beyond the \
             {SOFTWARE_LOOP_BUDGET} that {} runs before ending loops early; use a lower sample_scale or \
             the CPU backend",
            n_disc,
            pixels,
            gpu.describe()
        )));
    }
    Ok(())
}

/// The compiled optics and detector pipelines, plus the last job's buffers for reuse.
#[derive(Debug)]
pub struct RenderKernel {
    optics: Kernel,
    detector: Kernel,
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
        let optics = Kernel::new(gpu, "render.wgsl", render_wgsl, &OPTICS_BINDINGS)?;
        let detector = Kernel::new(gpu, "detector.wgsl", detector_wgsl, &DETECTOR_BINDINGS)?;
        Ok(RenderKernel { optics, detector, spare: Mutex::new(None) })
    }

    /// Frames per dispatch on this device for `pixels` pixels a frame: bounded by
    /// [`MAX_CHUNK_FRAMES`], the storage-binding and buffer size limits, and the workgroup grid.
    pub fn chunk_len(gpu: &Gpu, pixels: u32) -> usize {
        let limits = gpu.device.limits();
        let by_pixels = kernel::items_per_binding(gpu, pixels.max(1) as u64 * 4);
        // The staging buffer holds counts and ideal together.
        let by_staging = limits.max_buffer_size / (pixels.max(1) as u64 * 8);
        let by_suns = kernel::items_per_binding(gpu, size_of::<[f32; 4]>() as u64);
        let dim = limits.max_compute_workgroups_per_dimension as u64;
        let by_groups = dim * dim;
        (MAX_CHUNK_FRAMES as u64).min(by_pixels).min(by_staging).min(by_suns).min(by_groups).max(1) as usize
    }

    /// Render frames `first_id ..` for the packed sun vectors `suns` (see
    /// [`crate::stages::render::pack_suns`]), one chunk of at most [`RenderKernel::chunk_len`]
    /// frames at a time.
    pub fn run(&self, gpu: &Gpu, r: &RenderSetup, first_id: u32, suns: &[[f32; 4]]) -> Result<Frames, GpuError> {
        self.run_chunked(gpu, r, first_id, suns, Self::chunk_len(gpu, r.pixels()))
    }

    /// [`RenderKernel::run`] with at most `chunk` frames per dispatch (clamped to the device's).
    /// Frame ids, hence the random draws, do not depend on `chunk`.
    pub fn run_chunked(
        &self,
        gpu: &Gpu,
        r: &RenderSetup,
        first_id: u32,
        suns: &[[f32; 4]],
        chunk: usize,
    ) -> Result<Frames, GpuError> {
        check_budget(gpu, r)?;
        let px = r.pixels() as usize;
        let mut out =
            Frames { counts: Vec::with_capacity(suns.len() * px), ideal: Vec::with_capacity(suns.len() * px) };
        if suns.is_empty() {
            return Ok(out);
        }
        let chunk = chunk.clamp(1, Self::chunk_len(gpu, r.pixels()));
        let want = chunk.min(suns.len());
        let spare = self.spare.lock().unwrap_or_else(|p| p.into_inner()).take();
        let mut job = match spare {
            Some(job) if job.fits(r, want) => job,
            _ => RenderJob::new(gpu, self, r, want)?,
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

    /// Render `parts` of several `setups` in as few dispatches as the buffers allow, each frame
    /// with its own sensor block: the batched form of [`RenderKernel::run`] (a sweep's points in
    /// one dispatch). `suns` holds every part's sun vectors in part order; a part longer than a
    /// chunk is rendered alone.
    pub fn run_batch(
        &self,
        gpu: &Gpu,
        setups: &[RenderSetup],
        parts: &[crate::stages::render::BatchPart],
        suns: &[[f32; 4]],
    ) -> Result<Frames, GpuError> {
        let Some(first) = setups.first() else { return Ok(Frames { counts: Vec::new(), ideal: Vec::new() }) };
        let chunk = Self::chunk_len(gpu, first.pixels());
        let mut out = Frames { counts: Vec::new(), ideal: Vec::new() };
        let (mut at, mut i) = (0usize, 0usize);
        while i < parts.len() {
            if parts[i].frames > chunk {
                let p = parts[i];
                let f = self.run(gpu, &setups[p.setup], p.first_id, &suns[at..at + p.frames])?;
                out.counts.extend(f.counts);
                out.ideal.extend(f.ideal);
                (at, i) = (at + p.frames, i + 1);
                continue;
            }
            let mut j = i;
            let mut n = 0usize;
            while j < parts.len() && j - i < MAX_BLOCKS && n + parts[j].frames <= chunk {
                n += parts[j].frames;
                j += 1;
            }
            let batch = RenderBatch::new(setups, &parts[i..j]).map_err(GpuError::Unsupported)?;
            let tagged = RenderBatch::tag(&parts[i..j], &suns[at..at + n]);
            let mut job = RenderJob::for_batch(gpu, self, &batch, first)?;
            job.upload_batch(gpu, &batch, &tagged)?;
            job.dispatch(gpu, true)?;
            job.read_into(gpu, &mut out)?;
            (at, i) = (at + n, j);
        }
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
    setup_optics: OpticsParams,
    setup_detector: DetectorParams,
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
    optics: Kernel,
    detector: Kernel,
    max_groups: u32,
    pixels: u32,
    disc_capacity: usize,
    gain_capacity: usize,
    blocks: usize,
    capacity: usize,
    len: usize,
}

/// Buffer sizes of a [`RenderJob`]: frames, parameter blocks, disc samples, gain entries.
struct Sizes {
    pixels: u32,
    frames: usize,
    blocks: usize,
    disc: usize,
    gain: usize,
}

impl RenderJob {
    /// Allocate buffers for up to `capacity` frames of `r` (at most [`RenderKernel::chunk_len`]).
    pub fn new(gpu: &Gpu, rk: &RenderKernel, r: &RenderSetup, capacity: usize) -> Result<RenderJob, GpuError> {
        let sizes = Sizes { pixels: r.pixels(), frames: capacity, blocks: 1, disc: r.disc.len(), gain: r.gain.len() };
        Self::with_sizes(gpu, rk, sizes, r)
    }

    /// Allocate buffers for exactly `batch` (its frames at most [`RenderKernel::chunk_len`]).
    pub fn for_batch(
        gpu: &Gpu,
        rk: &RenderKernel,
        batch: &RenderBatch,
        first: &RenderSetup,
    ) -> Result<RenderJob, GpuError> {
        let sizes = Sizes {
            pixels: batch.pixels(),
            frames: batch.frames(),
            blocks: batch.optics.len(),
            disc: batch.disc.len(),
            gain: batch.gain.len(),
        };
        Self::with_sizes(gpu, rk, sizes, first)
    }

    fn with_sizes(gpu: &Gpu, rk: &RenderKernel, z: Sizes, r: &RenderSetup) -> Result<RenderJob, GpuError> {
        let pixels = z.pixels;
        let capacity = z.frames.clamp(1, RenderKernel::chunk_len(gpu, pixels));
        let (blocks, disc_capacity, gain_capacity) = (z.blocks.clamp(1, MAX_BLOCKS), z.disc.max(1), z.gain.max(1));
        gpu.scoped("render buffers", || {
            let frame_bytes = capacity * pixels as usize * 4;
            let b = |label, bytes, usage| kernel::buffer(gpu, label, bytes, usage);
            // The uniform arrays are bound whole: MAX_BLOCKS blocks whatever the batch holds.
            let optics_buf = b("optics params", MAX_BLOCKS * size_of::<OpticsParams>(), Usage::Uniform);
            let detector_buf = b("detector params", MAX_BLOCKS * size_of::<DetectorParams>(), Usage::Uniform);
            let disc_buf = b("disc table", disc_capacity * size_of::<DiscSample>(), Usage::Input);
            let gain_buf = b("gain pattern", gain_capacity * 4, Usage::Input);
            let suns_buf = b("render suns", capacity * size_of::<[f32; 4]>(), Usage::Input);
            let electrons_buf = b("electrons", frame_bytes, Usage::Scratch);
            let counts_buf = b("counts", frame_bytes, Usage::Output);
            let ideal_buf = b("ideal", frame_bytes, Usage::Output);
            let readback = b("render readback", 2 * frame_bytes, Usage::Readback);
            let optics_group = rk.optics.bind(gpu, &[&optics_buf, &disc_buf, &suns_buf, &electrons_buf]);
            let detector_group =
                rk.detector.bind(gpu, &[&detector_buf, &gain_buf, &electrons_buf, &counts_buf, &ideal_buf]);
            RenderJob {
                setup_optics: r.optics,
                setup_detector: r.detector,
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
                optics: rk.optics.clone(),
                detector: rk.detector.clone(),
                max_groups: gpu.device.limits().max_compute_workgroups_per_dimension,
                pixels,
                disc_capacity,
                gain_capacity,
                blocks,
                capacity,
                len: 0,
            }
        })
    }

    /// Upload a whole batch (blocks, tables, tagged sun vectors) for one dispatch.
    pub fn upload_batch(&mut self, gpu: &Gpu, batch: &RenderBatch, tagged: &[[f32; 4]]) -> Result<(), GpuError> {
        let fits = batch.pixels() == self.pixels
            && batch.optics.len() <= self.blocks
            && batch.disc.len() <= self.disc_capacity
            && batch.gain.len() <= self.gain_capacity
            && tagged.len() <= self.capacity
            && tagged.len() == batch.frames();
        if !fits {
            return Err(GpuError::Unsupported("render batch larger than its buffers".into()));
        }
        let ghost = batch.optics.iter().any(|o| o.ghost_gain > 0.0);
        let n_disc = batch.optics.iter().map(|o| o.n_disc as usize).max().unwrap_or(0);
        let diffraction = batch.optics.iter().any(|o| o.diffraction == DIFFRACTION_FRESNEL);
        check_budget_of(gpu, self.pixels, n_disc, ghost, diffraction)?;
        self.len = tagged.len();
        gpu.scoped("render batch upload", || {
            kernel::write(gpu, &self.optics_buf, &batch.optics);
            kernel::write(gpu, &self.detector_buf, &batch.detector);
            kernel::write(gpu, &self.disc_buf, &batch.disc);
            kernel::write(gpu, &self.gain_buf, &batch.gain);
            kernel::write(gpu, &self.suns_buf, tagged);
        })
    }

    /// Whether these buffers can render `frames` frames of `r` at a time.
    pub fn fits(&self, r: &RenderSetup, frames: usize) -> bool {
        self.pixels == r.pixels()
            && self.disc_capacity >= r.disc.len()
            && self.gain_capacity >= r.gain.len()
            && self.capacity >= frames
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
    pub fn set_renderer(&mut self, gpu: &Gpu, r: &RenderSetup) -> Result<(), GpuError> {
        check_budget(gpu, r)?;
        if !self.fits(r, 0) || r.gain.len() != 2 * self.pixels as usize {
            return Err(GpuError::Unsupported(format!(
                "render buffers for {} pixels and {} disc samples cannot take {} pixels ({} gains) and {} samples",
                self.pixels,
                self.disc_capacity,
                r.pixels(),
                r.gain.len(),
                r.disc.len()
            )));
        }
        (self.setup_optics, self.setup_detector) = (r.optics, r.detector);
        gpu.scoped("render tables", || {
            kernel::write(gpu, &self.disc_buf, &r.disc);
            kernel::write(gpu, &self.gain_buf, &r.gain);
        })
    }

    /// Copy up to [`RenderJob::capacity`] sun vectors for frames `first_id ..` to the device.
    pub fn upload(&mut self, gpu: &Gpu, first_id: u32, suns: &[[f32; 4]]) -> Result<(), GpuError> {
        let suns: Vec<[f32; 4]> =
            suns[..suns.len().min(self.capacity)].iter().map(|s| [s[0], s[1], s[2], 0.0]).collect();
        self.len = suns.len();
        let mut o = self.setup_optics;
        let mut d = self.setup_detector;
        o.n_frames = self.len as u32;
        d.n_frames = self.len as u32;
        d.first_id = first_id;
        (o.disc_offset, d.gain_offset, d.first_frame, d.n_blocks) = (0, 0, 0, 1);
        gpu.scoped("render upload", || {
            kernel::write(gpu, &self.optics_buf, &[o]);
            kernel::write(gpu, &self.detector_buf, &[d]);
            kernel::write(gpu, &self.suns_buf, &suns);
        })
    }

    /// Run optics then detector over the uploaded frames and wait; with `copy`, also stage the
    /// counts and ideal frames for [`RenderJob::read_into`].
    pub fn dispatch(&self, gpu: &Gpu, copy: bool) -> Result<(), GpuError> {
        if self.len == 0 {
            return Ok(());
        }
        let groups = kernel::grid(self.len as u32, self.max_groups);
        let passes = [
            Pass { kernel: &self.optics, group: &self.optics_group, groups },
            Pass { kernel: &self.detector, group: &self.detector_group, groups },
        ];
        let bytes = (self.len * self.pixels as usize * 4) as u64;
        let copies =
            [(&self.counts_buf, 0, &self.readback, 0, bytes), (&self.ideal_buf, 0, &self.readback, bytes, bytes)];
        kernel::submit(gpu, "render dispatch", &passes, if copy { &copies } else { &[] })
    }

    /// Map the staged frames and append counts and ideal values to `out`.
    pub fn read_into(&self, gpu: &Gpu, out: &mut Frames) -> Result<(), GpuError> {
        if self.len == 0 {
            return Ok(());
        }
        let bytes = self.len * self.pixels as usize * 4;
        kernel::read_back(gpu, &self.readback, 2 * bytes as u64, |view| {
            let (counts, ideal) = view.split_at(bytes);
            kernel::extend_from_bytes(&mut out.counts, counts);
            kernel::extend_from_bytes(&mut out.ideal, ideal);
        })
    }
}

#[cfg(test)]
mod tests {
    use crate::stages::render::*;

    #[test]
    fn layouts_match_the_shaders() {
        // 32 and 16 scalars of 4 bytes; the WGSL structs have the same members in the same order.
        assert_eq!(size_of::<OpticsParams>(), 128);
        assert_eq!(size_of::<crate::stages::detector::DetectorParams>(), 64);
        // Uniform arrays need a 16-byte stride.
        assert_eq!(size_of::<OpticsParams>() % 16, 0);
        assert_eq!(size_of::<DiscSample>(), 32);
    }

    #[test]
    fn loop_budget_allows_sample_scale_up_to_7() {
        let samples = |scale: usize| 64 * scale * scale;
        assert!(optics_loop_edges(256, samples(7), true, false) <= SOFTWARE_LOOP_BUDGET);
        assert!(optics_loop_edges(256, samples(8), true, false) > SOFTWARE_LOOP_BUDGET);
        assert!(optics_loop_edges(512, samples(4), true, false) <= SOFTWARE_LOOP_BUDGET);
        // Diffraction: the default 64 samples with the ghost fit, four times as many do not.
        assert!(optics_loop_edges(256, samples(1), true, true) <= SOFTWARE_LOOP_BUDGET);
        assert!(optics_loop_edges(256, samples(2), true, true) > SOFTWARE_LOOP_BUDGET);
    }
}
