//! `truth.csv`: what each frame of a dataset shows, and the one rule that turns it into the sun
//! vector in the sensor frame.
//!
//! A lab set (platform columns `a1_deg, a2_deg, a3_deg`) holds platform commands: the sensor sees
//! the sun through its lab mounting (eq 2.42). A sun-vector set holds truth-frame vectors: the
//! sensor sees them through its `[boresight]` alignment (zero by default: the frames coincide).
//! The mounting and the alignment are those of the sensor being evaluated, so calibrating them
//! moves the truth with them; the `s0x..s0z` columns of a lab set are informational.

use super::DatasetError;
use crate::io::read_csv;
use crate::mounting::{BoresightMounting, LabMounting, PlatformCommand};
use crate::sensor::Sensor;
use std::path::Path;

/// The truth of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Truth {
    /// A sun vector in the truth frame.
    Sun([f64; 3]),
    /// A lab platform command.
    Platform(PlatformCommand),
}

impl Truth {
    /// The sun vector the sensor sees, through `boresight` (sun-vector sets) or `mounting` (lab sets).
    pub fn seen_through(&self, boresight: &BoresightMounting, mounting: &LabMounting) -> [f64; 3] {
        match self {
            Truth::Sun(s) => boresight.apply(*s),
            Truth::Platform(c) => mounting.sun_vector(*c),
        }
    }

    /// The sun vector `sensor` sees for this truth (its boresight alignment or its lab mounting).
    pub fn sensor_sun(&self, sensor: &Sensor) -> [f64; 3] {
        self.seen_through(&sensor.boresight, &sensor.mounting)
    }
}

/// The truths of `truth.csv` in frame order: ids must be exactly `0..n` (the frame rows).
/// `Ok(None)` when the file does not exist.
pub fn read_truths(dir: &Path, n: usize) -> Result<Option<Vec<Truth>>, DatasetError> {
    let path = dir.join("truth.csv");
    if !path.exists() {
        return Ok(None);
    }
    let t = read_csv(&path.display().to_string())?;
    let ids = t.ids()?;
    if let Some((row, &id)) = ids.iter().enumerate().find(|(_, &id)| id as usize >= n) {
        return Err(DatasetError::Invalid(format!(
            "{}: row {}: id {id} has no frame (frames.npy has {n} frames, ids 0..{})",
            t.file,
            row + 1,
            n.saturating_sub(1)
        )));
    }
    if ids.len() != n {
        return Err(DatasetError::Invalid(format!(
            "{}: {} rows but frames.npy has {n} frames: the ids do not match the frames",
            t.file,
            ids.len()
        )));
    }
    let truths: Vec<Truth> = if t.has_column("a1_deg") {
        let c = t.f64_columns(["a1_deg", "a2_deg", "a3_deg"])?;
        c.iter()
            .map(|a| {
                Truth::Platform(PlatformCommand { a1: a[0].to_radians(), a2: a[1].to_radians(), a3: a[2].to_radians() })
            })
            .collect()
    } else {
        let suns = t.f64_columns(["s0x", "s0y", "s0z"])?;
        let mut v = Vec::with_capacity(suns.len());
        for (row, s) in suns.into_iter().enumerate() {
            let Some(u) = crate::sensor::geometry::unit(s) else {
                return Err(DatasetError::Invalid(format!(
                    "{}: row {}: the truth sun vector has zero length",
                    t.file,
                    row + 1
                )));
            };
            v.push(Truth::Sun(u));
        }
        v
    };
    let mut out = vec![Truth::Sun([0.0; 3]); n];
    for (&id, tr) in ids.iter().zip(truths) {
        out[id as usize] = tr;
    }
    Ok(Some(out))
}
