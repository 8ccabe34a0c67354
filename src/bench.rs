//! Throughput benchmarks behind `suncal bench`.

use crate::cpu::forward::forward as twin;
use crate::gpu::forward::{pack_suns, ForwardJob, ForwardKernel, ForwardOut};
use crate::gpu::Gpu;
use crate::sensor::geometry::sun_from_angles;
use crate::Sensor;
use std::fmt::Write;
use std::hint::black_box;
use std::time::{Duration, Instant};

/// Timed repetitions per case; the best one is reported.
const REPEATS: usize = 3;

/// Best wall time of `REPEATS` runs of `f`, after one untimed warm-up run.
fn best_of<T>(mut f: impl FnMut() -> T) -> Duration {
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
fn spiral(sensor: &Sensor, n: usize) -> Vec<[f64; 3]> {
    let cos_fov = sensor.fov_half_angle().cos();
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let cz = 1.0 - (1.0 - cos_fov) * (i as f64 + 0.5) / n as f64;
            sun_from_angles(cz.clamp(-1.0, 1.0).acos(), i as f64 * golden)
        })
        .collect()
}

fn line(report: &mut String, what: &str, n: usize, t: Duration, base: Duration) {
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
/// dispatch only). Ratios are against the scalar loop. Returns the report text.
pub fn bench_forward(n: usize) -> String {
    let n = n.max(1);
    let sensor = Sensor::ss411();
    let suns = spiral(&sensor, n);
    let mut report = String::new();
    let _ = writeln!(
        report,
        "forward model, {n} sun vectors (default SS-411, spiral over the {} deg field), best of {REPEATS}",
        sensor.field.fov_half_angle_deg
    );

    let scalar =
        best_of(|| suns.iter().filter_map(|&s| sensor.forward(s).ok()).map(|p| p.physical_count()).sum::<usize>());
    line(&mut report, "cpu f64 scalar loop (1 thread)", n, scalar, scalar);

    let packed = pack_suns(&suns);
    let mut cpu_out = vec![ForwardOut::from_result(&Err(crate::sensor::GeometryError::ZeroVector)); n];
    let threads = rayon::current_num_threads();
    let t = best_of(|| twin(&sensor, &packed, &mut cpu_out));
    line(&mut report, &format!("cpu twin f64 (rayon, {threads} threads)"), n, t, scalar);

    if let Err(e) = bench_gpu(&mut report, &sensor, &packed, &cpu_out, scalar) {
        let _ = writeln!(report, "  gpu: unavailable ({e})");
    }
    report
}

fn bench_gpu(
    report: &mut String,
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

#[cfg(test)]
mod tests {
    /// `SUNCAL_BENCH_N=1000000 cargo test --release --lib print_bench -- --ignored --nocapture`
    #[test]
    #[ignore = "benchmark; run by hand in release"]
    fn print_bench() {
        let n = std::env::var("SUNCAL_BENCH_N").ok().and_then(|v| v.parse().ok()).unwrap_or(1_000_000);
        eprintln!("{}", super::bench_forward(n));
    }

    #[test]
    fn report_has_the_cpu_lines() {
        let r = super::bench_forward(500);
        assert!(r.contains("cpu f64 scalar loop") && r.contains("cpu twin"), "{r}");
    }
}
