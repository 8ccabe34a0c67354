//! `suncal render`: field points, sun vectors or platform commands in, a dataset directory out.

use super::args::OnOff;
use super::progress::Reporter;
use super::{check_outputs, sensor_or_default};
use crate::dataset::manifest::{Counts, Files, Manifest, RenderInfo};
use crate::dataset::{DatasetDir, Truth};
use crate::engine::{Backend, Engine};
use crate::fieldpoints::annulus_points;
use crate::io::{push_num, read_csv, write_plain_csv};
use crate::mounting::PlatformCommand;
use crate::render::run::{render_dataset, FrameSpec, Renderer};
use crate::render::RenderOptions;
use crate::sensor::geometry::angle_between;
use crate::sensor::Sensor;
use anyhow::{bail, Context, Result};
use std::path::PathBuf;
use std::time::Instant;

/// Most frames one `render` writes: 50 million (12.8 GB of frames.npy at 256 pixels, 25.6 GB of
/// frames_ideal.npy), made and written a chunk at a time. Far below the 2^32 frame ids of the
/// noise generator.
pub const MAX_FRAMES: usize = 50_000_000;

/// Arguments of `suncal render`.
// The fields' docs are `--help` text, plain and not markdown: a `[deg]` there is a unit.
#[allow(rustdoc::broken_intra_doc_links)]
#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// Sensor file (TOML); the embedded default SS-411 when omitted.
    #[arg(long)]
    pub sensor: Option<PathBuf>,
    /// Annulus field points: total count M (with --annuli and --fov-deg).
    #[arg(long, requires_all = ["annuli", "fov_deg"], conflicts_with_all = ["sun", "platform"])]
    pub points: Option<usize>,
    /// Annulus field points: number of annuli m.
    #[arg(long, requires = "points")]
    pub annuli: Option<usize>,
    /// Annulus field points: zeta_max [deg].
    #[arg(long = "fov-deg", requires = "points")]
    pub fov_deg: Option<f64>,
    /// Sun vectors in the truth frame: CSV id,s0x,s0y,s0z (seen through the sensor's [boresight]).
    #[arg(long, conflicts_with = "platform")]
    pub sun: Option<String>,
    /// Lab platform commands: CSV id,a1_deg,a2_deg,a3_deg, seen through the sensor's [mounting].
    #[arg(long)]
    pub platform: Option<String>,
    /// Frames per field point, each with independent noise.
    #[arg(long, default_value_t = 1)]
    pub repeats: usize,
    /// Seed of the noise draws.
    #[arg(long)]
    pub seed: u64,
    /// Noise id of the first frame (default 0): frame i's noise is keyed by (seed, first_id + i),
    /// so renders of consecutive pieces of a sun list, each given the row its piece starts at,
    /// have the frames of one render of the whole list, row for row (truth.csv ids stay the
    /// dataset's row numbers; manifest.json records the first id).
    #[arg(long = "first-id", default_value_t = 0)]
    pub first_id: u32,
    /// Random draws on or off (off writes only frames_ideal.npy).
    #[arg(long, value_enum, default_value = "on")]
    pub noise: OnOff,
    /// Direct light only: no stray light, ghost, gain pattern, dark charge or bias.
    #[arg(long = "optics-only")]
    pub optics_only: bool,
    /// Multiply the disc sample counts (convergence checks).
    #[arg(long = "sample-scale", default_value_t = 1)]
    pub sample_scale: u32,
    /// Engine: a hardware GPU, else the CPU twins (auto); `gpu` also takes a software adapter.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: Backend,
    /// Output dataset directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write frames.png (16-bit greyscale, one row per frame).
    #[arg(long)]
    pub png: bool,
}

/// One truth point before repeats: where it came from and what the sensor is shown.
struct Point {
    source_id: u64,
    s0: [f64; 3],
    command: Option<PlatformCommand>,
}

impl Point {
    fn truth(&self) -> Truth {
        match self.command {
            Some(c) => Truth::Platform(c),
            None => Truth::Sun(self.s0),
        }
    }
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
            let Some(u) = crate::sensor::geometry::unit(s) else {
                bail!("{}: row {}: sun vector has zero length", t.file, row + 1);
            };
            out.push(Point { source_id: id, s0: u, command: None });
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
pub fn run(args: &RenderArgs, force: bool) -> Result<()> {
    check_outputs(&[("--out", &args.out)], force)?;
    render(args, force, None)?;
    Ok(())
}

/// Render the dataset of `args` on `engine` (resolved from `--backend` after the arguments are
/// checked when `None`; an existing `--out` is replaced when `force`); returns its frame count.
pub fn render(args: &RenderArgs, force: bool, engine: Option<&Engine>) -> Result<usize> {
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
    let n = points.len().saturating_mul(args.repeats);
    if n > MAX_FRAMES {
        bail!(
            "--repeats {} x {} points is {n} frames; one dataset holds at most {MAX_FRAMES} (split it with --sun files)",
            args.repeats,
            points.len()
        );
    }
    if args.first_id as u64 + n as u64 > 1u64 << 32 {
        bail!("--first-id {} + {n} frames runs past the 2^32 frame ids of the noise generator", args.first_id);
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
    let resolved;
    let engine = match engine {
        Some(e) => e,
        None => {
            resolved = super::engine(args.backend)?;
            &resolved
        }
    };
    let frame =
        |i: usize| FrameSpec { id: args.first_id + i as u32, s0: points[i / args.repeats].truth().sensor_sun(&sensor) };

    // Stale temporaries beside --out were reported (or removed) by check_outputs.
    let dir = DatasetDir::create(&args.out, force)?;
    let mut png_rows = args.png.then(Vec::new);
    let progress = Reporter::new();
    // truth.csv is formatted beside the frames: its work fills the pool between their chunks.
    let (saturated, truth) = std::thread::scope(|s| {
        let truth = s.spawn(|| write_truth(&dir, &sensor, &points, args.repeats));
        let saturated = render_dataset(&renderer, engine, n, &frame, &dir, !opts.noise, png_rows.as_mut(), &progress);
        (saturated, truth.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)))
    });
    let saturated = saturated?;
    truth?;
    if let Some(rows) = png_rows {
        let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(sensor.pixels, n as u32, rows)
            .context("frames.png: image buffer size mismatch")?;
        let p = dir.file("frames.png");
        img.save(&p).with_context(|| format!("{}: cannot write", p.display()))?;
    }
    let source = if args.points.is_some() {
        "annulus"
    } else if args.sun.is_some() {
        "sun"
    } else {
        "platform"
    };
    let manifest = Manifest {
        suncal_version: Some(env!("CARGO_PKG_VERSION").to_string()),
        sensor: sensor.clone(),
        render: Some(RenderInfo {
            seed: args.seed,
            noise: opts.noise,
            optics_only: opts.optics_only,
            repeats: args.repeats,
            sample_scale: opts.sample_scale,
            disc_samples: renderer.disc.len(),
            source: source.to_string(),
            first_id: args.first_id,
        }),
        backend: Some(engine.name().to_string()),
        counts: Some(Counts { points: points.len(), frames: n, pixels: sensor.pixels, saturated_pixels: saturated }),
        files: Some(Files {
            frames: opts.noise.then(|| "frames.npy".to_string()),
            ideal: "frames_ideal.npy".into(),
            truth: "truth.csv".into(),
        }),
        wall_time_s: Some(t0.elapsed().as_secs_f64()),
    };
    std::fs::write(dir.file("manifest.json"), manifest.to_json()).context("manifest.json: cannot write")?;
    dir.commit()?;
    eprintln!(
        "suncal: rendered {n} frames into {} in {:.2} s ({})",
        args.out.display(),
        t0.elapsed().as_secs_f64(),
        engine.name()
    );
    Ok(n)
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
    // Formatted in parallel blocks (a million-frame dataset never holds its truth table in
    // memory); each frame's row from its point alone, so the bytes do not depend on the blocks.
    let row = |buf: &mut Vec<u8>, i: usize| {
        let p = &points[i / repeats];
        let mut int = itoa::Buffer::new();
        let sep = |buf: &mut Vec<u8>| buf.push(b',');
        buf.extend_from_slice(int.format(i).as_bytes());
        let zeta = angle_between(p.s0, [0.0, 0.0, 1.0]).to_degrees();
        let az = p.s0[1].atan2(p.s0[0]).to_degrees();
        for v in p.s0.into_iter().chain([zeta, az]) {
            sep(buf);
            push_num(buf, v);
        }
        match sensor.forward(p.truth().sensor_sun(sensor)) {
            Ok(ps) => {
                for m in ps.positions() {
                    sep(buf);
                    push_num(buf, m);
                }
                sep(buf);
                buf.extend_from_slice(int.format(ps.physical_count()).as_bytes());
                buf.extend_from_slice(b",ok");
            }
            Err(e) => {
                buf.extend_from_slice(b",,,,,0,");
                buf.extend_from_slice(e.status().as_bytes());
            }
        }
        sep(buf);
        buf.extend_from_slice(int.format(p.source_id).as_bytes());
        if let Some(c) = p.command {
            for a in [c.a1, c.a2, c.a3] {
                sep(buf);
                push_num(buf, a.to_degrees());
            }
        }
        buf.push(b'\n');
    };
    let n = points.len().saturating_mul(repeats);
    write_plain_csv(&dir.file("truth.csv").display().to_string(), &header, n, row)?;
    Ok(())
}
