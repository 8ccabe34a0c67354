//! `suncal fieldpoints`: the annulus calibration set (eq 2.35–2.39), optionally with the
//! platform commands that show each point.

use super::{check_outputs, sensor_or_default};
use crate::fieldpoints::annulus_points;
use crate::io::{num, write_csv};
use crate::mounting::LabMounting;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// Arguments of `suncal fieldpoints`.
// The fields' docs are `--help` text, plain and not markdown: a `[deg]` there is a unit.
#[allow(rustdoc::broken_intra_doc_links)]
#[derive(clap::Args, Debug)]
pub struct FieldpointsArgs {
    /// Total number of points M, the centre sample included.
    #[arg(long)]
    pub points: usize,
    /// Number of annuli m.
    #[arg(long)]
    pub annuli: usize,
    /// Outer edge of the outermost annulus, zeta_max [deg].
    #[arg(long = "fov-deg")]
    pub fov_deg: f64,
    /// Output CSV: id,s0x,s0y,s0z,zeta_deg,azimuth_deg (`-` for stdout).
    #[arg(long)]
    pub out: String,
    /// Also write the platform commands that show each point: id,a1_deg,a2_deg,a3_deg.
    #[arg(long = "platform-out")]
    pub platform_out: Option<String>,
    /// Mounting for the platform commands (the sensor file's [mounting]); ideal when omitted.
    #[arg(long)]
    pub sensor: Option<PathBuf>,
}

/// Run `suncal fieldpoints`.
pub fn run(a: &FieldpointsArgs, force: bool) -> Result<()> {
    let mut outs = vec![("--out", Path::new(&a.out))];
    if let Some(p) = &a.platform_out {
        outs.push(("--platform-out", Path::new(p)));
    }
    check_outputs(&outs, force)?;
    let mounting = sensor_or_default(&a.sensor)?.mounting;
    fieldpoints(a.points, a.annuli, a.fov_deg, &a.out, a.platform_out.as_deref(), &mounting)
}

fn fieldpoints(
    points: usize,
    annuli: usize,
    fov_deg: f64,
    out: &str,
    platform_out: Option<&str>,
    mounting: &LabMounting,
) -> Result<()> {
    if !fov_deg.is_finite() {
        bail!("--fov-deg must be a finite angle in degrees");
    }
    let pts = annulus_points(points, annuli, fov_deg.to_radians())?;
    let rows = pts.iter().map(|p| {
        let mut r = vec![p.id.to_string()];
        r.extend(p.s0.map(num));
        r.extend([num(p.zeta.to_degrees()), num(p.azimuth.to_degrees())]);
        r
    });
    write_csv(out, &["id", "s0x", "s0y", "s0z", "zeta_deg", "azimuth_deg"], rows)?;
    if let Some(path) = platform_out {
        let mut rows = Vec::with_capacity(pts.len());
        for p in &pts {
            let c = mounting
                .command_for(p.s0, 0.0)
                .with_context(|| format!("field point {}: no platform command reaches it", p.id))?;
            rows.push(vec![p.id.to_string(), num(c.a1.to_degrees()), num(c.a2.to_degrees()), num(c.a3.to_degrees())]);
        }
        write_csv(path, &["id", "a1_deg", "a2_deg", "a3_deg"], rows)?;
    }
    Ok(())
}
