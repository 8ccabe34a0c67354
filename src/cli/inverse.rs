//! `suncal inverse`: peak positions in, sun vectors out (f64 model).

use super::{check_outputs, sensor_or_default};
use crate::io::{num, read_csv, write_csv};
use crate::sensor::{Sensor, PEAK_NAMES};
use anyhow::Result;
use std::path::{Path, PathBuf};

/// Arguments of `suncal inverse`.
#[derive(clap::Args, Debug)]
pub struct InverseArgs {
    /// Sensor file (TOML); the embedded default SS-411 when omitted.
    #[arg(long)]
    pub sensor: Option<PathBuf>,
    /// Input CSV with columns id,m_x1,m_x2,m_y1,m_y2 (`-` for stdin).
    #[arg(long)]
    pub peaks: String,
    /// Output CSV: id,s0x,s0y,s0z,status (`-` for stdout).
    #[arg(long)]
    pub out: String,
}

/// Run `suncal inverse`.
pub fn run(args: &InverseArgs, force: bool) -> Result<()> {
    check_outputs(&[("--out", Path::new(&args.out))], force)?;
    inverse(&sensor_or_default(&args.sensor)?, &args.peaks, &args.out)
}

fn inverse(sensor: &Sensor, peaks: &str, out: &str) -> Result<()> {
    let t = read_csv(peaks)?;
    let ids = t.ids()?;
    let m = t.f64_columns(PEAK_NAMES)?;
    let rows = ids.iter().zip(&m).map(|(id, &m)| {
        let mut row = vec![id.to_string()];
        match sensor.inverse(m) {
            Ok(s) => row.extend(s.map(num).into_iter().chain(["ok".to_string()])),
            Err(e) => row.extend(["", "", ""].map(String::from).into_iter().chain([e.status().to_string()])),
        }
        row
    });
    write_csv(out, &["id", "s0x", "s0y", "s0z", "status"], rows)?;
    Ok(())
}
