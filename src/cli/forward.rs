//! `suncal forward`: sun vectors in, the four logical peak positions out (f64 model).

use super::{check_outputs, sensor_or_default};
use crate::io::{num, read_csv, write_csv};
use crate::sensor::{GeometryError, Sensor};
use anyhow::Result;
use std::path::{Path, PathBuf};

/// Arguments of `suncal forward`.
#[derive(clap::Args, Debug)]
pub struct ForwardArgs {
    /// Sensor file (TOML); the embedded default SS-411 when omitted.
    #[arg(long)]
    pub sensor: Option<PathBuf>,
    /// Input CSV with columns id,s0x,s0y,s0z (`-` for stdin).
    #[arg(long)]
    pub sun: String,
    /// Output CSV: id,m_x1,m_x2,m_y1,m_y2,peaks,status (`-` for stdout).
    #[arg(long)]
    pub out: String,
}

/// Run `suncal forward`.
pub fn run(args: &ForwardArgs, force: bool) -> Result<()> {
    check_outputs(&[("--out", Path::new(&args.out))], force)?;
    forward(&sensor_or_default(&args.sensor)?, &args.sun, &args.out)
}

fn forward(sensor: &Sensor, sun: &str, out: &str) -> Result<()> {
    let t = read_csv(sun)?;
    let ids = t.ids()?;
    let suns = t.f64_columns(["s0x", "s0y", "s0z"])?;
    // Any finite non-zero length is a direction; zero and non-finite rows keep their status.
    let unit = |s: [f64; 3]| crate::sensor::geometry::unit(s).unwrap_or(s);
    let rows = ids.iter().zip(&suns).map(|(id, &s)| forward_row(*id, sensor.forward(unit(s))));
    write_csv(out, &["id", "m_x1", "m_x2", "m_y1", "m_y2", "peaks", "status"], rows)?;
    Ok(())
}

pub fn forward_row(id: u64, r: Result<crate::sensor::PeakSet, GeometryError>) -> Vec<String> {
    let mut row = vec![id.to_string()];
    match r {
        Ok(p) => {
            row.extend(p.positions().map(num));
            row.extend([p.physical_count().to_string(), "ok".into()]);
        }
        Err(e) => {
            row.extend(std::iter::repeat_n(String::new(), 4));
            row.extend(["0".into(), e.status().into()]);
        }
    }
    row
}
