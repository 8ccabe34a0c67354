//! Dataset directories: `manifest.json` ([`manifest`]), `truth.csv` ([`truth`]), `frames.npy`
//! (uint16 `[N, pixels]`), `frames_ideal.npy` (float32) ([`npy`]), optional `frames.png`.
//! Written atomically through [`DatasetDir`]; read with [`Dataset::load`]. A dataset needs only
//! `frames.npy` (a noise-off render's `frames_ideal.npy` is used when there is no `frames.npy`),
//! optionally `truth.csv` (`id,s0x,s0y,s0z`, one row per frame, ids `0..N-1`) and
//! `manifest.json` (its `"sensor"`).

pub mod manifest;
pub mod npy;
pub mod save;
pub mod truth;

use crate::io::IoError;
use crate::sensor::{load_sensor, ConfigError, Sensor};
use manifest::Manifest;
use npy::{read_npy, Dtype};
use std::path::{Path, PathBuf};
use thiserror::Error;
pub use truth::Truth;

/// Why a dataset cannot be read.
#[derive(Debug, Error)]
pub enum DatasetError {
    /// A file is missing or inconsistent with the others (the message names it).
    #[error("{0}")]
    Invalid(String),
    /// A file could not be read or parsed.
    #[error(transparent)]
    Io(#[from] IoError),
    /// The sensor file is invalid.
    #[error(transparent)]
    Sensor(#[from] ConfigError),
}

fn invalid(msg: String) -> DatasetError {
    DatasetError::Invalid(msg)
}

/// A dataset read for estimation and calibration.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The directory it was read from.
    pub dir: PathBuf,
    /// Row-major `[frame][pixel]` [ADU].
    pub frames: Vec<f32>,
    pub n_frames: usize,
    pub dtype: Dtype,
    /// The file the frames came from.
    pub frames_file: PathBuf,
    pub sensor: Sensor,
    /// Where the sensor came from (for messages).
    pub sensor_from: String,
    /// True when the sensor is the dataset's own (its manifest's): for a synthetic set, the truth.
    pub sensor_is_manifest: bool,
    /// The truth of every frame (row order), when truth.csv exists.
    pub truths: Option<Vec<Truth>>,
    /// Truth sun vector of every frame in the sensor frame (the [`Truth::sensor_sun`] rule).
    pub truth: Option<Vec<[f64; 3]>>,
    /// What the reader decided on the user's behalf (a fallback file, the default sensor).
    pub notes: Vec<String>,
}

impl Dataset {
    /// Read a dataset directory; `sensor` overrides the manifest's sensor. Every failure is one line.
    pub fn load(dir: &Path, sensor: Option<&Path>) -> Result<Dataset, DatasetError> {
        if !dir.is_dir() {
            return Err(invalid(format!("{}: no such dataset directory", dir.display())));
        }
        let mut notes = Vec::new();
        let frames_file = frames_path(dir, &mut notes)?;
        let npy = read_npy(&frames_file)?;
        let (sensor, sensor_from, from_manifest) = dataset_sensor(dir, sensor, &mut notes)?;
        if npy.cols != sensor.pixels as usize {
            return Err(invalid(format!(
                "{}: frames are {} pixels wide but the sensor ({sensor_from}) has {} pixels",
                frames_file.display(),
                npy.cols,
                sensor.pixels
            )));
        }
        if npy.rows == 0 {
            return Err(invalid(format!("{}: no frames", frames_file.display())));
        }
        let truths = truth::read_truths(dir, npy.rows)?;
        let truth = truths.as_ref().map(|t| t.iter().map(|t| t.sensor_sun(&sensor)).collect());
        Ok(Dataset {
            dir: dir.to_path_buf(),
            n_frames: npy.rows,
            dtype: npy.dtype,
            frames: npy.data,
            frames_file,
            sensor,
            sensor_from,
            sensor_is_manifest: from_manifest,
            truths,
            truth,
            notes,
        })
    }

    /// The same frames and truths seen with another sensor (the truth rule applied again).
    pub fn with_sensor(mut self, sensor: Sensor, from: &str) -> Dataset {
        self.truth = self.truths.as_ref().map(|t| t.iter().map(|t| t.sensor_sun(&sensor)).collect());
        self.sensor = sensor;
        self.sensor_from = from.to_string();
        self.sensor_is_manifest = false;
        self
    }

    /// Frame `i`'s pixels.
    pub fn frame(&self, i: usize) -> &[f32] {
        let px = self.sensor.pixels as usize;
        &self.frames[i * px..(i + 1) * px]
    }
}

/// `frames.npy`, else `frames_ideal.npy` (a noise-off render), else an error.
fn frames_path(dir: &Path, notes: &mut Vec<String>) -> Result<PathBuf, DatasetError> {
    let noisy = dir.join("frames.npy");
    if noisy.exists() {
        return Ok(noisy);
    }
    let ideal = dir.join("frames_ideal.npy");
    if ideal.exists() {
        notes.push(format!("{} has no frames.npy; using frames_ideal.npy (noise-free frames)", dir.display()));
        return Ok(ideal);
    }
    Err(invalid(format!("{}: no frames.npy in the dataset directory", dir.display())))
}

/// Read `manifest.json` of `dir` (`None` when absent).
pub fn read_manifest(dir: &Path) -> Result<Option<Manifest>, DatasetError> {
    let path = dir.join("manifest.json");
    if !path.exists() {
        return Ok(None);
    }
    let name = path.display().to_string();
    let text = std::fs::read_to_string(&path).map_err(|error| IoError::Io { file: name.clone(), error })?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| invalid(format!("{name}: not valid JSON: {e}")))?;
    let Some(value) = json.get("sensor") else {
        return Err(invalid(format!("{name}: no \"sensor\" entry (give --sensor FILE)")));
    };
    let sensor: Sensor =
        serde_json::from_value(value.clone()).map_err(|e| invalid(format!("{name}: \"sensor\": {e}")))?;
    crate::sensor::config::validate(&sensor)
        .map_err(|(k, m)| invalid(format!("{name}: \"sensor\": key `{k}`: {m}")))?;
    let mut m: Manifest = serde_json::from_value(json).map_err(|e| invalid(format!("{name}: {e}")))?;
    m.sensor = sensor;
    Ok(Some(m))
}

/// The sensor: `--sensor`, else the manifest's `"sensor"`, else the embedded default.
fn dataset_sensor(
    dir: &Path,
    file: Option<&Path>,
    notes: &mut Vec<String>,
) -> Result<(Sensor, String, bool), DatasetError> {
    if let Some(p) = file {
        return Ok((load_sensor(p)?, p.display().to_string(), false));
    }
    match read_manifest(dir)? {
        Some(m) => Ok((m.sensor, dir.join("manifest.json").display().to_string(), true)),
        None => {
            notes.push(format!("{} has no manifest.json; using the embedded default sensor", dir.display()));
            Ok((Sensor::ss411(), "embedded default".into(), false))
        }
    }
}

/// A dataset directory under construction: files go into a hidden sibling directory that is
/// renamed to the target by [`DatasetDir::commit`]; dropped uncommitted, it is removed.
pub struct DatasetDir {
    tmp: PathBuf,
    target: PathBuf,
    done: bool,
}

impl DatasetDir {
    /// Start building `target`; an existing target is an error unless `force`.
    pub fn create(target: &Path, force: bool) -> Result<DatasetDir, IoError> {
        let name = target.display().to_string();
        if target.exists() && !force {
            let e =
                std::io::Error::new(std::io::ErrorKind::AlreadyExists, "already exists (use --force to replace it)");
            return Err(IoError::Io { file: name, error: e });
        }
        let tmp = crate::io::temp_name(target);
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|source| IoError::Io { file: name, error: source })?;
        Ok(DatasetDir { tmp, target: target.to_path_buf(), done: false })
    }

    /// Path of a file inside the directory being built.
    pub fn file(&self, name: &str) -> PathBuf {
        self.tmp.join(name)
    }

    /// Move the finished directory into place (replacing an old one when forced).
    pub fn commit(mut self) -> Result<(), IoError> {
        let err = |source| IoError::Io { file: self.target.display().to_string(), error: source };
        if self.target.exists() {
            std::fs::remove_dir_all(&self.target).map_err(err)?;
        }
        std::fs::rename(&self.tmp, &self.target).map_err(err)?;
        self.done = true;
        Ok(())
    }
}

impl Drop for DatasetDir {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dataset_dir_is_atomic() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("set");
        {
            let d = DatasetDir::create(&target, false).unwrap();
            std::fs::write(d.file("x"), "1").unwrap();
        }
        assert!(!target.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        let d = DatasetDir::create(&target, false).unwrap();
        std::fs::write(d.file("x"), "1").unwrap();
        d.commit().unwrap();
        assert!(target.join("x").exists());
        assert!(DatasetDir::create(&target, false).is_err());
    }
}
