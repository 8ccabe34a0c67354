//! Throughput benchmarks behind `suncal bench`: every backend measured in one run, whatever the
//! engine rule would pick (a software adapter included), with ratios against the simplest
//! honest alternative.

pub mod estimate;

use crate::cpu::detector::detector_pixel;
use crate::cpu::forward::forward as twin;
use crate::cpu::render::{frame_rays, pixel_from_rays};
use crate::gpu::forward::{ForwardJob, ForwardKernel};
use crate::gpu::{Gpu, GpuError};
use crate::render::pack_suns as pack_render_suns;
use crate::render::run::{Frames, Renderer};
use crate::render::RenderOptions;
use crate::sensor::geometry::sun_from_angles;
use crate::stages::forward::{pack_suns, ForwardOut};
use crate::Sensor;
use std::fmt::Write;
use std::hint::black_box;
use std::time::{Duration, Instant};

/// A bench's report as it is written: the text, and each finished line handed at once to `echo`
/// (the CLI prints it), so a long bench shows its lines as they come and one cut short by a time
/// limit (`bench/device.sh`) leaves those it finished.
pub struct Report<'a> {
    text: String,
    /// Bytes of `text` already handed to `echo`.
    echoed: usize,
    echo: Box<dyn FnMut(&str) + 'a>,
}

impl<'a> Report<'a> {
    /// A report whose lines also go to `echo`, one call per line (without its newline).
    pub fn new(echo: impl FnMut(&str) + 'a) -> Report<'a> {
        Report { text: String::new(), echoed: 0, echo: Box::new(echo) }
    }

    /// A report that only collects its text.
    pub fn quiet() -> Report<'static> {
        Report::new(|_| {})
    }

    /// The text so far.
    pub fn text(&self) -> &str {
        &self.text
    }

    /// Hand a last line that has no newline to `echo`; the whole text.
    pub fn finish(mut self) -> String {
        if self.echoed < self.text.len() {
            (self.echo)(&self.text[self.echoed..]);
        }
        self.text
    }
}

impl Write for Report<'_> {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        self.text.push_str(s);
        while let Some(k) = self.text[self.echoed..].find('\n') {
            let end = self.echoed + k;
            (self.echo)(&self.text[self.echoed..end]);
            self.echoed = end + 1;
        }
        Ok(())
    }
}

/// Timed repetitions per case; the best one is reported.
pub(crate) const REPEATS: usize = 3;

/// Best wall time of `REPEATS` runs of `f`, after one untimed warm-up run.
pub(crate) fn best_of<T>(mut f: impl FnMut() -> T) -> Duration {
    black_box(f());
    (0..REPEATS)
        .map(|_| {
            let t = Instant::now();
            black_box(f());
            t.elapsed()
        })
        .min()
        .unwrap_or_default()
}

/// `n` unit sun vectors on a golden-angle spiral, uniform in solid angle over the field of view.
pub(crate) fn spiral(sensor: &Sensor, n: usize) -> Vec<[f64; 3]> {
    let cos_fov = sensor.fov_half_angle().cos();
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let cz = 1.0 - (1.0 - cos_fov) * (i as f64 + 0.5) / n as f64;
            sun_from_angles(cz.clamp(-1.0, 1.0).acos(), i as f64 * golden)
        })
        .collect()
}

fn line(report: &mut Report<'_>, what: &str, n: usize, t: Duration, base: Duration) {
    let secs = t.as_secs_f64().max(1e-9);
    let ratio = base.as_secs_f64() / secs;
    let _ = writeln!(
        report,
        "  {what:<42} {:>10.3} ms {:>10.2} M vectors/s {ratio:>8.2}x",
        secs * 1e3,
        n as f64 / secs / 1e6
    );
}

/// Time the forward model on `n` sun vectors: the scalar f64 loop over [`Sensor::forward`], the
/// CPU twin (rayon), and the GPU kernel when an adapter exists (with upload and readback, and
/// dispatch only). Ratios are against the scalar loop, written into `report`.
pub fn bench_forward(n: usize, report: &mut Report<'_>) {
    let n = n.max(1);
    let sensor = Sensor::ss411();
    let suns = spiral(&sensor, n);
    let _ = writeln!(
        report,
        "forward model, {n} sun vectors (default SS-411, spiral over the {} deg field), best of {REPEATS}",
        sensor.field.fov_half_angle_deg
    );

    let scalar =
        best_of(|| suns.iter().filter_map(|&s| sensor.forward(s).ok()).map(|p| p.physical_count()).sum::<usize>());
    line(report, "cpu f64 scalar loop (1 thread)", n, scalar, scalar);

    let packed = pack_suns(&suns);
    let mut cpu_out = vec![ForwardOut::from_result(&Err(crate::sensor::GeometryError::ZeroVector)); n];
    let threads = rayon::current_num_threads();
    let t = best_of(|| twin(&sensor, &packed, &mut cpu_out));
    line(report, &format!("cpu twin f64 (rayon, {threads} threads)"), n, t, scalar);

    if let Err(e) = bench_gpu(report, &sensor, &packed, &cpu_out, scalar) {
        let _ = writeln!(report, "  gpu: unavailable ({e})");
    }
}

fn bench_gpu(
    report: &mut Report<'_>,
    sensor: &Sensor,
    packed: &[[f32; 4]],
    cpu_out: &[ForwardOut],
    scalar: Duration,
) -> Result<(), crate::gpu::GpuError> {
    let n = packed.len();
    let gpu = Gpu::new()?;
    let t = Instant::now();
    let kernel = gpu.forward_kernel()?;
    let build = t.elapsed();

    let mut gpu_out = Vec::new();
    let mut failure = None;
    let t = best_of(|| match kernel.run(&gpu, sensor, packed) {
        Ok(v) => gpu_out = v,
        Err(e) => failure = Some(e),
    });
    if let Some(e) = failure {
        return Err(e);
    }
    line(report, "gpu f32 upload+dispatch+readback", n, t, scalar);

    let mut job = ForwardJob::new(&gpu, &kernel, sensor, n.min(ForwardKernel::chunk_len(&gpu)))?;
    let m = job.capacity();
    job.upload(&gpu, &packed[..m])?;
    let mut failure = None;
    let t = best_of(|| {
        if let Err(e) = job.dispatch(&gpu, false) {
            failure = Some(e);
        }
    });
    if let Some(e) = failure {
        return Err(e);
    }
    line(report, &format!("gpu f32 dispatch only ({m} resident)"), m, t, scalar.mul_f64(m as f64 / n as f64));

    let mismatches = gpu_out.iter().zip(cpu_out).filter(|(g, c)| g.status != c.status).count();
    let max_dm = gpu_out
        .iter()
        .zip(cpu_out)
        .filter(|(g, c)| g.is_ok() && c.is_ok())
        .flat_map(|(g, c)| (0..4).map(move |k| (g.m[k] - c.m[k]).abs()))
        .fold(0.0f32, f32::max);
    let _ = writeln!(
        report,
        "  gpu: {}; pipeline build {:.1} ms; vs twin: max |dm| {max_dm:.2e} px, {mismatches} status mismatches",
        gpu.describe(),
        build.as_secs_f64() * 1e3
    );
    Ok(())
}

/// Peak resident set size of this process (`VmHWM` in /proc/self/status) in bytes, where the
/// platform reports it.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// `"peak RSS 123.4 MiB"`, or a note that the platform does not report it.
pub fn peak_rss_note() -> String {
    match peak_rss_bytes() {
        Some(b) => format!("peak RSS {:.1} MiB", b as f64 / (1024.0 * 1024.0)),
        None => "peak RSS unavailable (no /proc/self/status)".into(),
    }
}

/// One timing line, with its speed-up over or cost relative to a reference time.
fn frame_line(report: &mut Report<'_>, what: &str, n: usize, t: Duration, ratio: Ratio) {
    let secs = t.as_secs_f64().max(1e-9);
    let ratio = match ratio {
        Ratio::Speed(b) => format!("{:>8.2}x", b.as_secs_f64() / secs),
        Ratio::Cost(b) => format!("{:>8.2}x the x1 cost", secs / b.as_secs_f64().max(1e-12)),
    };
    let _ = writeln!(
        report,
        "  {what:<42} {:>10.3} ms {:>10.1} frames/s {:>9.3} ms/frame {ratio}",
        secs * 1e3,
        n as f64 / secs,
        secs * 1e3 / n as f64
    );
}

/// How a [`frame_line`] compares with a reference time.
enum Ratio {
    /// Speed-up over the reference (same frames).
    Speed(Duration),
    /// Cost relative to the reference (same frames).
    Cost(Duration),
}

/// The simplest honest renderer: one thread, frame after frame, the frame's rays once
/// ([`frame_rays`], as the shader's workgroup does), then pixel after pixel through
/// [`pixel_from_rays`] and [`detector_pixel`]; returns the sum of the counts. (A loop over
/// [`crate::cpu::render::render_pixel`] alone would recompute the rays for every pixel, about 4x
/// slower: a straw man.)
fn render_scalar(r: &Renderer, suns: &[[f32; 4]]) -> u64 {
    let (o, d) = r.params(0, suns.len());
    let mut total = 0u64;
    for (f, &sun) in suns.iter().enumerate() {
        let rays = frame_rays(&o, &r.disc, sun);
        for m in 0..o.pixels {
            let e = rays.as_ref().map_or(0.0, |(s, rays)| pixel_from_rays(&o, s[2], rays, m));
            let (g, dk) = (r.gain[m as usize], r.gain[(o.pixels + m) as usize]);
            total += detector_pixel(&d, g, dk, e, f as u32, m).0 as u64;
        }
    }
    total
}

/// Time the frame renderer (optics + detector, noise on, default quality) on `n` frames spread
/// over the field of view: a single-thread scalar loop over the CPU twin's functions (rays once
/// per frame, then per pixel optics and detector), the CPU twin (rayon), and the GPU end to end
/// (upload, both stages, readback) when an adapter exists; ratios are against the scalar loop.
/// Then the cost per frame as `sample_scale` grows (1, 2, 3: 1x, 4x, 9x disc samples), on the
/// first quarter of the frames. Ends with the process's peak RSS. Written into `report`.
pub fn bench_render(n: usize, report: &mut Report<'_>) {
    let n = n.max(1);
    let sensor = Sensor::ss411();
    let suns = spiral(&sensor, n);
    let packed = pack_render_suns(&suns);
    let r = Renderer::new(&sensor, RenderOptions::default(), 1);
    let _ = writeln!(
        report,
        "frame renderer, {n} frames of {} pixels (default SS-411, noise on, {} disc samples, spiral over the {} deg \
         field), best of {REPEATS}",
        sensor.pixels,
        r.disc.len(),
        sensor.field.fov_half_angle_deg
    );
    let scalar = best_of(|| render_scalar(&r, &packed));
    frame_line(report, "cpu f32 scalar loop (1 thread)", n, scalar, Ratio::Speed(scalar));
    let threads = rayon::current_num_threads();
    let mut cpu = None;
    let t = best_of(|| cpu = Some(r.render_cpu(0, &suns)));
    frame_line(report, &format!("cpu twin f32 (rayon, {threads} threads)"), n, t, Ratio::Speed(scalar));
    let cpu = cpu.unwrap_or_else(|| r.render_cpu(0, &suns));

    let gpu = match Gpu::new() {
        Ok(gpu) => match bench_render_gpu(report, &gpu, &r, &suns, &cpu, scalar) {
            Ok(()) => Some(gpu),
            Err(e) => {
                let _ = writeln!(report, "  gpu: failed ({e})");
                None
            }
        },
        Err(e) => {
            let _ = writeln!(report, "  gpu: unavailable ({e})");
            None
        }
    };

    let m = (n / 4).max(1);
    let _ = writeln!(report, "cost per frame as the disc sampling grows ({m} frames each)");
    let (mut base_cpu, mut base_gpu) = (None, None);
    for scale in 1..=3u32 {
        let rs = Renderer::new(&sensor, RenderOptions { sample_scale: scale, ..RenderOptions::default() }, 1);
        let what = format!("x{scale}: {} disc samples", rs.disc.len());
        let t = best_of(|| rs.render_cpu(0, &suns[..m]));
        let b = *base_cpu.get_or_insert(t);
        frame_line(report, &format!("{what}, cpu twin"), m, t, Ratio::Cost(b));
        if let Some(gpu) = &gpu {
            let mut failure = None;
            let t = best_of(|| {
                if let Err(e) = gpu_render(gpu, &rs, &suns[..m]) {
                    failure = Some(e);
                }
            });
            if let Some(e) = failure {
                let _ = writeln!(report, "  {what}, gpu: failed ({e})");
                continue;
            }
            let b = *base_gpu.get_or_insert(t);
            frame_line(report, &format!("{what}, gpu"), m, t, Ratio::Cost(b));
        }
    }
    let _ = writeln!(report, "  {}", peak_rss_note());
}

/// Both render stages on `gpu` for `suns` (frames `0..`).
fn gpu_render(gpu: &Gpu, r: &Renderer, suns: &[[f64; 3]]) -> Result<Frames, GpuError> {
    gpu.render_kernel()?.run(gpu, &r.setup(), 0, &pack_render_suns(suns))
}

fn bench_render_gpu(
    report: &mut Report<'_>,
    gpu: &Gpu,
    r: &Renderer,
    suns: &[[f64; 3]],
    cpu: &Frames,
    scalar: Duration,
) -> Result<(), GpuError> {
    let n = suns.len();
    let t = Instant::now();
    gpu.render_kernel()?;
    let build = t.elapsed();
    let mut out = None;
    let mut failure = None;
    let t = best_of(|| match gpu_render(gpu, r, suns) {
        Ok(f) => out = Some(f),
        Err(e) => failure = Some(e),
    });
    if let Some(e) = failure {
        return Err(e);
    }
    frame_line(report, "gpu f32 upload+optics+detector+readback", n, t, Ratio::Speed(scalar));
    let Some(g) = out else { return Err(GpuError::Map("no frames came back".into())) };
    let full = ((1u32 << r.sensor.detector.adc_bits) - 1) as f64;
    let max_d = g.ideal.iter().zip(&cpu.ideal).map(|(&a, &b)| (a as f64 - b as f64).abs()).fold(0.0, f64::max);
    let off = g.counts.iter().zip(&cpu.counts).filter(|(a, b)| a != b).count();
    let _ = writeln!(
        report,
        "  gpu: {}; pipeline build {:.1} ms; vs twin: max |d ideal| {:.2e} FS, {off} of {} counts differ ({:.4}%)",
        gpu.describe(),
        build.as_secs_f64() * 1e3,
        max_d / full,
        g.counts.len(),
        100.0 * off as f64 / g.counts.len().max(1) as f64
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::Report;
    use std::fmt::Write as _;

    /// `SUNCAL_BENCH_N=1000000 cargo test --release --lib print_bench -- --ignored --nocapture`
    #[test]
    #[ignore = "benchmark; run by hand in release"]
    #[allow(clippy::print_stderr)]
    fn print_bench() {
        let n = std::env::var("SUNCAL_BENCH_N").ok().and_then(|v| v.parse().ok()).unwrap_or(1_000_000);
        super::bench_forward(n, &mut Report::new(|l| eprintln!("{l}")));
    }

    /// `SUNCAL_BENCH_FRAMES=2000 cargo test --release --lib print_render_bench -- --ignored --nocapture`
    #[test]
    #[ignore = "benchmark; run by hand in release"]
    #[allow(clippy::print_stderr)]
    fn print_render_bench() {
        let n = std::env::var("SUNCAL_BENCH_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(2000);
        super::bench_render(n, &mut Report::new(|l| eprintln!("{l}")));
    }

    #[test]
    fn render_report_has_every_line() {
        let mut r = Report::quiet();
        super::bench_render(4, &mut r);
        let r = r.finish();
        for what in ["scalar loop", "cpu twin", "x1:", "x3:", "peak RSS"] {
            assert!(r.contains(what), "{what} missing from\n{r}");
        }
    }

    #[test]
    fn report_has_the_cpu_lines() {
        let mut r = Report::quiet();
        super::bench_forward(500, &mut r);
        let r = r.finish();
        assert!(r.contains("cpu f64 scalar loop") && r.contains("cpu twin"), "{r}");
    }

    /// Each line reaches the echo once, whole and in order, however the writes split it, and a
    /// last line without a newline on `finish`; the text is what was written.
    #[test]
    fn a_report_echoes_every_line_once_as_it_ends() {
        let mut got = Vec::new();
        let mut r = Report::new(|l| got.push(l.to_string()));
        let _ = write!(r, "first li");
        let _ = writeln!(r, "ne");
        let _ = write!(r, "second\nthird\n\nfif");
        assert_eq!(r.text(), "first line\nsecond\nthird\n\nfif");
        let _ = write!(r, "th");
        let text = r.finish();
        assert_eq!(text, "first line\nsecond\nthird\n\nfifth");
        assert_eq!(got, ["first line", "second", "third", "", "fifth"]);
    }
}
