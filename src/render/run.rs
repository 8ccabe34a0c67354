//! Rendering batches of frames on the chosen engine, and whole datasets in bounded memory.

use super::{disc_samples, fixed_pattern, RenderOptions};
use crate::dataset::npy::{Dtype, NpyWriter};
use crate::dataset::DatasetDir;
use crate::engine::Engine;
use crate::progress::Progress;
use crate::sensor::Sensor;
use crate::stages::detector::DetectorParams;
pub use crate::stages::render::Frames;
use crate::stages::render::{DiscSample, OpticsParams, RenderSetup};
use thiserror::Error;

/// What can stop a render.
#[derive(Debug, Error)]
pub enum RenderError {
    /// The GPU path failed.
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    /// A dataset file could not be written.
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
}

/// A configured renderer: sensor, switches, seed, the disc table and the gain table (the gain
/// pattern, then the dark pattern: [`fixed_pattern`]).
pub struct Renderer {
    pub sensor: Sensor,
    pub opts: RenderOptions,
    pub seed: u64,
    pub disc: Vec<DiscSample>,
    pub gain: Vec<f32>,
}

impl Renderer {
    /// Precompute what every batch shares.
    pub fn new(sensor: &Sensor, opts: RenderOptions, seed: u64) -> Renderer {
        let disc = disc_samples(&sensor.source, sensor.n_glass, opts.sample_scale.max(1));
        let gain = fixed_pattern(sensor, opts.optics_only);
        Renderer { sensor: sensor.clone(), opts, seed, disc, gain }
    }

    /// The two stages' parameter blocks for a batch of `n` frames starting at id `first_id`.
    pub fn params(&self, first_id: u32, n: usize) -> (OpticsParams, DetectorParams) {
        let o = OpticsParams::new(&self.sensor, &self.opts, self.disc.len() as u32, n as u32);
        let d = DetectorParams::new(&self.sensor, &self.opts, self.seed, first_id, n as u32);
        (o, d)
    }

    /// What both stages read besides the sun vectors (batch fields zero).
    pub fn setup(&self) -> RenderSetup {
        let (optics, detector) = self.params(0, 0);
        RenderSetup { optics, detector, disc: self.disc.clone(), gain: self.gain.clone() }
    }

    /// Render frames `first_id ..` for the sun vectors `suns` on the CPU twins.
    pub fn render_cpu(&self, first_id: u32, suns: &[[f64; 3]]) -> Frames {
        crate::cpu::render::render_frames(&self.setup(), first_id, &crate::stages::render::pack_suns(suns))
    }

    /// [`Renderer::render_cpu`]'s ideal frames alone (the same values; no noise drawn).
    pub fn render_cpu_ideal(&self, first_id: u32, suns: &[[f64; 3]]) -> Vec<f32> {
        crate::cpu::render::render_ideal(&self.setup(), first_id, &crate::stages::render::pack_suns(suns))
    }

    /// Render on `engine` (the GPU pipelines or the CPU twins).
    pub fn render(&self, engine: &Engine, first_id: u32, suns: &[[f64; 3]]) -> Result<Frames, RenderError> {
        Ok(engine.render(&self.setup(), first_id, suns)?)
    }

    /// [`Renderer::render`]'s ideal frames alone ([`Engine::render_ideal`]).
    pub fn render_ideal(&self, engine: &Engine, first_id: u32, suns: &[[f64; 3]]) -> Result<Vec<f32>, RenderError> {
        Ok(engine.render_ideal(&self.setup(), first_id, suns)?)
    }
}

/// One frame to render: its id, the truth it came from and the sun vector the sensor sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameSpec {
    pub id: u32,
    pub s0: [f64; 3],
}

/// Frames per chunk. A chunk is written while the next renders, so memory stays at about
/// `2 * CHUNK * pixels * 14` bytes whatever the dataset size.
pub const CHUNK: usize = 8192;

/// Render `n` frames, frame `i` given by `frame(i)` (made a chunk at a time, so that no list of
/// all frames is ever held), into `frames.npy` (unless `ideal_only`) and `frames_ideal.npy`
/// inside `dir`, reporting progress; returns the frames' count of saturated pixels.
///
/// A writer thread takes each rendered chunk (the counts clamped to uint16, the saturated pixels
/// counted, both files and the PNG rows appended) while the engine renders the next, so the
/// pool (or the GPU) is not idle through the writes; the files' bytes are those of writing each
/// chunk in turn.
#[allow(clippy::too_many_arguments)]
pub fn render_dataset(
    renderer: &Renderer,
    engine: &Engine,
    n: usize,
    frame: &dyn Fn(usize) -> FrameSpec,
    dir: &DatasetDir,
    ideal_only: bool,
    png_rows: Option<&mut Vec<u16>>,
    progress: &dyn Progress,
) -> Result<u64, RenderError> {
    let px = renderer.sensor.pixels as usize;
    let counts = if ideal_only { None } else { Some(NpyWriter::create(&dir.file("frames.npy"), Dtype::U16, n, px)?) };
    let ideal = NpyWriter::create(&dir.file("frames_ideal.npy"), Dtype::F32, n, px)?;
    let full = (1u32 << renderer.sensor.detector.adc_bits) - 1;
    let mut sink = ChunkSink { counts, ideal, png_rows, full, saturated: 0 };
    progress.start(n as u64, "rendering");
    let setup = renderer.setup();
    let result = std::thread::scope(|s| {
        // A rendezvous: the next chunk is handed over when the last one is written (two chunks
        // held at most).
        let (give, take) = std::sync::mpsc::sync_channel::<Frames>(0);
        let writer = s.spawn(move || -> Result<ChunkSink, RenderError> {
            for out in take {
                sink.write(&out)?;
            }
            Ok(sink)
        });
        let rendered = (|| -> Result<(), RenderError> {
            for start in (0..n).step_by(CHUNK) {
                let chunk: Vec<FrameSpec> = (start..(start + CHUNK).min(n)).map(frame).collect();
                // Frame ids run consecutively from the first (`render --first-id`), so a chunk's do too.
                let suns: Vec<[f64; 3]> = chunk.iter().map(|f| f.s0).collect();
                let out = if ideal_only {
                    Frames { counts: Vec::new(), ideal: engine.render_ideal(&setup, chunk[0].id, &suns)? }
                } else {
                    engine.render(&setup, chunk[0].id, &suns)?
                };
                if give.send(out).is_err() {
                    break; // the writer stopped on an error, which it returns
                }
                progress.advance(chunk.len() as u64);
            }
            Ok(())
        })();
        drop(give);
        let written = writer.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic));
        rendered.and(written)
    });
    progress.finish();
    result?.finish()
}

/// Where [`render_dataset`]'s chunks go: the two files, the PNG rows, the saturation count.
struct ChunkSink<'a> {
    counts: Option<NpyWriter>,
    ideal: NpyWriter,
    png_rows: Option<&'a mut Vec<u16>>,
    /// The ADC's full scale [ADU].
    full: u32,
    saturated: u64,
}

impl ChunkSink<'_> {
    fn write(&mut self, out: &Frames) -> Result<(), RenderError> {
        let full = self.full;
        if let Some(w) = self.counts.as_mut() {
            let c16: Vec<u16> = out.counts.iter().map(|&c| c.min(u16::MAX as u32) as u16).collect();
            self.saturated += out.counts.iter().filter(|&&c| c >= full).count() as u64;
            w.write_u16(&c16)?;
            if let Some(rows) = self.png_rows.as_deref_mut() {
                rows.extend(c16.iter().map(|&c| ((c as u32 * 65535) / full.max(1)) as u16));
            }
        } else if let Some(rows) = self.png_rows.as_deref_mut() {
            rows.extend(out.ideal.iter().map(|&v| ((v / full as f32).clamp(0.0, 1.0) * 65535.0) as u16));
        }
        self.ideal.write_f32(&out.ideal)?;
        Ok(())
    }

    /// Flush both files; the saturation count.
    fn finish(self) -> Result<u64, RenderError> {
        if let Some(w) = self.counts {
            w.finish()?;
        }
        self.ideal.finish()?;
        Ok(self.saturated)
    }
}
