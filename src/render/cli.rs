//! `suncal render`: field points, sun vectors or platform commands in, a dataset directory out.

use super::dataset::DatasetDir;
use super::run::{render_dataset, FrameSpec, Renderer};
use super::RenderOptions;
use crate::cli::{sensor_or_default, OnOff, RenderArgs};
use crate::fieldpoints::annulus_points;
use crate::io::{num, read_csv, write_csv};
use crate::mounting::PlatformCommand;
use crate::sensor::geometry::angle_between;
use crate::sensor::Sensor;
use anyhow::{bail, Context, Result};
use std::time::Instant;

/// One truth point before repeats: where it came from and the sun the sensor sees.
struct Point {
    source_id: u64,
    s0: [f64; 3],
    command: Option<PlatformCommand>,
}

fn points_of(args: &RenderArgs, sensor: &Sensor) -> Result<Vec<Point>> {
    if let Some(m) = args.points {
        let (annuli, fov) = (args.annuli.unwrap_or(0), args.fov_deg.unwrap_or(f64::NAN));
        if !fov.is_finite() {
            bail!("--fov-deg must be a finite angle in degrees");
        }
        let pts = annulus_points(m, annuli, fov.to_radians())?;
        return Ok(pts.iter().map(|p| Point { source_id: p.id as u64, s0: p.s0, command: None }).collect());
    }
    if let Some(path) = &args.sun {
        let t = read_csv(path)?;
        let ids = t.ids()?;
        let suns = t.f64_columns(["s0x", "s0y", "s0z"])?;
        let mut out = Vec::with_capacity(ids.len());
        for (row, (&id, s)) in ids.iter().zip(suns).enumerate() {
            let n = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
            if n == 0.0 {
                bail!("{}: row {}: sun vector has zero length", t.file, row + 1);
            }
            out.push(Point { source_id: id, s0: s.map(|c| c / n), command: None });
        }
        return Ok(out);
    }
    if let Some(path) = &args.platform {
        let t = read_csv(path)?;
        let ids = t.ids()?;
        let cmds = t.f64_columns(["a1_deg", "a2_deg", "a3_deg"])?;
        return Ok(ids
            .iter()
            .zip(cmds)
            .map(|(&id, a)| {
                let c = PlatformCommand { a1: a[0].to_radians(), a2: a[1].to_radians(), a3: a[2].to_radians() };
                Point { source_id: id, s0: sensor.mounting.sun_vector(c), command: Some(c) }
            })
            .collect());
    }
    bail!("give the field points: --points M --annuli m --fov-deg Z, or --sun CSV, or --platform CSV")
}

/// Run `suncal render`.
pub fn render(args: &RenderArgs) -> Result<()> {
    let t0 = Instant::now();
    let sensor = sensor_or_default(&args.sensor)?;
    if args.repeats == 0 {
        bail!("--repeats must be at least 1");
    }
    if args.sample_scale == 0 || args.sample_scale > 8 {
        bail!("--sample-scale must be in 1..=8");
    }
    let points = points_of(args, &sensor)?;
    if points.is_empty() {
        bail!("no field points to render");
    }
    let n = points.len() * args.repeats;
    if n > u32::MAX as usize {
        bail!("{n} frames exceed the 2^32 frame ids of the noise generator");
    }
    if args.png && n > 65_535 {
        bail!("--png writes one image row per frame: at most 65535 frames ({n} requested)");
    }
    let opts = RenderOptions {
        noise: args.noise == OnOff::On,
        optics_only: args.optics_only,
        sample_scale: args.sample_scale,
    };
    let renderer = Renderer::new(&sensor, opts, args.seed);
    let engine = resolve_engine(args.backend)?;
    let frames: Vec<FrameSpec> =
        (0..n).map(|i| FrameSpec { id: i as u32, s0: sensor_frame_sun(&sensor, &points[i / args.repeats]) }).collect();

    let dir = DatasetDir::create(&args.out, args.force)?;
    let mut png_rows = args.png.then(Vec::new);
    let saturated = render_dataset(&renderer, &engine, &frames, &dir, !opts.noise, png_rows.as_mut())?;
    write_truth(&dir, &sensor, &points, args.repeats)?;
    if let Some(rows) = png_rows {
        let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(sensor.pixels, n as u32, rows)
            .context("frames.png: image buffer size mismatch")?;
        let p = dir.file("frames.png");
        img.save(&p).with_context(|| format!("{}: cannot write", p.display()))?;
    }
    let manifest = serde_json::json!({
        "suncal_version": env!("CARGO_PKG_VERSION"),
        "sensor": sensor,
        "render": {
            "seed": args.seed,
            "noise": opts.noise,
            "optics_only": opts.optics_only,
            "repeats": args.repeats,
            "sample_scale": opts.sample_scale,
            "disc_samples": renderer.disc.len(),
            "source": if args.points.is_some() { "annulus" } else if args.sun.is_some() { "sun" } else { "platform" },
        },
        "backend": engine.name(),
        "counts": { "points": points.len(), "frames": n, "pixels": sensor.pixels, "saturated_pixels": saturated },
        "files": { "frames": if opts.noise { Some("frames.npy") } else { None }, "ideal": "frames_ideal.npy", "truth": "truth.csv" },
        "wall_time_s": t0.elapsed().as_secs_f64(),
    });
    let text = serde_json::to_string_pretty(&manifest)?;
    std::fs::write(dir.file("manifest.json"), text).context("manifest.json: cannot write")?;
    dir.commit()?;
    eprintln!(
        "suncal: rendered {n} frames into {} in {:.2} s ({})",
        args.out.display(),
        t0.elapsed().as_secs_f64(),
        engine.name()
    );
    Ok(())
}

/// The sun the sensor sees for a truth point: platform commands already went through the lab
/// mounting; truth-frame sun vectors go through the sensor's boresight alignment.
fn sensor_frame_sun(sensor: &Sensor, p: &Point) -> [f64; 3] {
    if p.command.is_some() {
        p.s0
    } else {
        sensor.boresight.apply(p.s0)
    }
}

fn write_truth(dir: &DatasetDir, sensor: &Sensor, points: &[Point], repeats: usize) -> Result<()> {
    let lab = points.iter().any(|p| p.command.is_some());
    let mut header = vec![
        "id",
        "s0x",
        "s0y",
        "s0z",
        "zeta_deg",
        "azimuth_deg",
        "m_x1",
        "m_x2",
        "m_y1",
        "m_y2",
        "peaks",
        "status",
        "point",
    ];
    if lab {
        header.extend(["a1_deg", "a2_deg", "a3_deg"]);
    }
    // Rows are produced lazily: a million-frame dataset never holds its truth table in memory.
    let rows = points.iter().enumerate().flat_map(|(k, p)| {
        let zeta = angle_between(p.s0, [0.0, 0.0, 1.0]).to_degrees();
        let az = p.s0[1].atan2(p.s0[0]).to_degrees();
        let seen = sensor_frame_sun(sensor, p);
        let mut tail = Vec::with_capacity(8);
        match sensor.forward(seen) {
            Ok(ps) => {
                tail.extend(ps.positions().map(num));
                tail.extend([ps.physical_count().to_string(), "ok".into()]);
            }
            Err(e) => {
                tail.extend(std::iter::repeat_n(String::new(), 4));
                tail.extend(["0".into(), e.status().into()]);
            }
        }
        tail.push(p.source_id.to_string());
        if let Some(c) = p.command {
            tail.extend([c.a1, c.a2, c.a3].map(|a| num(a.to_degrees())));
        }
        let head: Vec<String> = p.s0.map(num).into_iter().chain([num(zeta), num(az)]).collect();
        (0..repeats).map(move |r| {
            let mut row = vec![(k * repeats + r).to_string()];
            row.extend(head.iter().cloned());
            row.extend(tail.iter().cloned());
            row
        })
    });
    let path = dir.file("truth.csv");
    write_csv(&path.display().to_string(), &header, rows)?;
    Ok(())
}

/// `auto`: a hardware GPU, else a software adapter (lavapipe), else the CPU twins; says which.
pub fn resolve_engine(backend: crate::gpu::Backend) -> Result<crate::gpu::Engine> {
    use crate::gpu::{Backend, Engine, Gpu};
    if backend != Backend::Auto {
        return Ok(backend.resolve()?);
    }
    match Gpu::new() {
        Ok(gpu) => {
            eprintln!("suncal: backend gpu (auto): {}", gpu.describe());
            Ok(Engine::Gpu(gpu))
        }
        Err(e) => {
            eprintln!("suncal: backend cpu (auto: {e})");
            Ok(Engine::Cpu)
        }
    }
}
