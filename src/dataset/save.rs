//! Writing a dataset directory from arrays in memory (the Python bindings' `save_dataset`): the
//! files `suncal render` writes — `frames.npy` (uint16 or float32), `frames_ideal.npy`,
//! `truth.csv`, `manifest.json` — atomically through [`DatasetDir`], readable by
//! [`super::Dataset::load`] and every command.
//!
//! `truth.csv` has the render command's columns `id,s0x,s0y,s0z,zeta_deg,azimuth_deg,m_x1..m_y2,
//! peaks,status` (the forward model of the sun the sensor sees, [`Truth::sensor_sun`]), plus
//! `a1_deg,a2_deg,a3_deg` for a lab set, whose `s0` columns are then the informational sun vector
//! of the sensor's mounting.

use super::manifest::{Counts, Files, Manifest, RenderInfo};
use super::npy::{Dtype, NpyWriter};
use super::{DatasetDir, DatasetError, Truth};
use crate::io::{num, write_csv};
use crate::sensor::geometry::angle_between;
use crate::sensor::Sensor;
use std::path::Path;

/// The measured frames of a dataset (`frames.npy`), row-major `[frame][pixel]` \[ADU\].
#[derive(Debug, Clone, Copy)]
pub enum FrameData<'a> {
    /// Integer counts, as an ADC writes them (`<u2`).
    U16(&'a [u16]),
    /// Float frames (`<f4`): calibrated or pre-processed images.
    F32(&'a [f32]),
}

impl FrameData<'_> {
    fn len(&self) -> usize {
        match self {
            FrameData::U16(v) => v.len(),
            FrameData::F32(v) => v.len(),
        }
    }
}

/// What goes into a dataset directory. At least one of `frames` and `ideal` is required.
#[derive(Debug, Clone)]
pub struct DatasetContents<'a> {
    /// The sensor written into `manifest.json` (the dataset's own sensor).
    pub sensor: &'a Sensor,
    /// `frames.npy`.
    pub frames: Option<FrameData<'a>>,
    /// `frames_ideal.npy` (noise-free frames, float32).
    pub ideal: Option<&'a [f32]>,
    /// `truth.csv`: the truth of every frame, in row order.
    pub truths: Option<&'a [Truth]>,
    /// How the frames were rendered, when they were (recorded in the manifest).
    pub render: Option<RenderInfo>,
    /// The engine that made them (`"gpu"`/`"cpu"`), when known.
    pub backend: Option<String>,
}

fn invalid(msg: String) -> DatasetError {
    DatasetError::Invalid(msg)
}

/// Write `contents` into the dataset directory `dir` (an existing one is an error unless
/// `force`); returns the number of frames. Nothing appears under `dir` unless every file is
/// complete.
pub fn save_dataset(dir: &Path, contents: &DatasetContents<'_>, force: bool) -> Result<usize, DatasetError> {
    let sensor = contents.sensor;
    let px = sensor.pixels as usize;
    let name = dir.display();
    let n = match (contents.frames.map(|f| f.len()), contents.ideal.map(<[f32]>::len)) {
        (None, None) => return Err(invalid(format!("{name}: a dataset needs frames or ideal frames"))),
        (Some(a), Some(b)) if a != b => {
            return Err(invalid(format!(
                "{name}: frames ({} values) and ideal frames ({} values) differ in size",
                a, b
            )))
        }
        (Some(a), _) | (None, Some(a)) => a,
    };
    if px == 0 || n % px != 0 {
        return Err(invalid(format!("{name}: {n} pixel values are not whole frames of {px} pixels (the sensor's)")));
    }
    let rows = n / px;
    if rows == 0 {
        return Err(invalid(format!("{name}: no frames")));
    }
    if let Some(t) = contents.truths {
        if t.len() != rows {
            return Err(invalid(format!("{name}: {} truth rows but {rows} frames", t.len())));
        }
    }
    let out = DatasetDir::create(dir, force)?;
    let full = (1u64 << sensor.detector.adc_bits) - 1;
    let mut saturated = 0u64;
    if let Some(frames) = contents.frames {
        let path = out.file("frames.npy");
        match frames {
            FrameData::U16(v) => {
                saturated = v.iter().filter(|&&c| c as u64 >= full).count() as u64;
                let mut w = NpyWriter::create(&path, Dtype::U16, rows, px)?;
                w.write_u16(v)?;
                w.finish()?;
            }
            FrameData::F32(v) => {
                saturated = v.iter().filter(|&&c| c as f64 >= full as f64).count() as u64;
                let mut w = NpyWriter::create(&path, Dtype::F32, rows, px)?;
                w.write_f32(v)?;
                w.finish()?;
            }
        }
    }
    if let Some(ideal) = contents.ideal {
        let mut w = NpyWriter::create(&out.file("frames_ideal.npy"), Dtype::F32, rows, px)?;
        w.write_f32(ideal)?;
        w.finish()?;
    }
    if let Some(truths) = contents.truths {
        write_truth(&out, sensor, truths)?;
    }
    let files = match (contents.ideal, contents.truths) {
        (Some(_), Some(_)) => Some(Files {
            frames: contents.frames.map(|_| "frames.npy".to_string()),
            ideal: "frames_ideal.npy".into(),
            truth: "truth.csv".into(),
        }),
        _ => None,
    };
    let manifest = Manifest {
        suncal_version: Some(env!("CARGO_PKG_VERSION").to_string()),
        sensor: sensor.clone(),
        render: contents.render.clone(),
        backend: contents.backend.clone(),
        counts: Some(Counts {
            points: rows / contents.render.as_ref().map_or(1, |r| r.repeats.max(1)),
            frames: rows,
            pixels: sensor.pixels,
            saturated_pixels: saturated,
        }),
        files,
        wall_time_s: None,
    };
    let path = out.file("manifest.json");
    std::fs::write(&path, manifest.to_json())
        .map_err(|error| crate::io::IoError::Io { file: dir.join("manifest.json").display().to_string(), error })?;
    out.commit()?;
    Ok(rows)
}

/// `truth.csv` with the render command's columns (see the module documentation).
fn write_truth(dir: &DatasetDir, sensor: &Sensor, truths: &[Truth]) -> Result<(), DatasetError> {
    let lab = truths.iter().any(|t| matches!(t, Truth::Platform(_)));
    let mut header =
        vec!["id", "s0x", "s0y", "s0z", "zeta_deg", "azimuth_deg", "m_x1", "m_x2", "m_y1", "m_y2", "peaks", "status"];
    if lab {
        header.extend(["a1_deg", "a2_deg", "a3_deg"]);
    }
    let rows = truths.iter().enumerate().map(|(i, t)| {
        let s0 = match t {
            Truth::Sun(s) => *s,
            Truth::Platform(c) => sensor.mounting.sun_vector(*c),
        };
        let zeta = angle_between(s0, [0.0, 0.0, 1.0]).to_degrees();
        let az = s0[1].atan2(s0[0]).to_degrees();
        let mut row = vec![i.to_string()];
        row.extend(s0.map(num));
        row.extend([num(zeta), num(az)]);
        match sensor.forward(t.sensor_sun(sensor)) {
            Ok(ps) => {
                row.extend(ps.positions().map(num));
                row.extend([ps.physical_count().to_string(), "ok".into()]);
            }
            Err(e) => {
                row.extend(std::iter::repeat_n(String::new(), 4));
                row.extend(["0".into(), e.status().into()]);
            }
        }
        match t {
            Truth::Platform(c) => row.extend([c.a1, c.a2, c.a3].map(|a| num(a.to_degrees()))),
            Truth::Sun(_) if lab => row.extend(std::iter::repeat_n(String::new(), 3)),
            Truth::Sun(_) => {}
        }
        row
    });
    write_csv(&dir.file("truth.csv").display().to_string(), &header, rows)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Dataset;
    use crate::mounting::PlatformCommand;

    #[test]
    fn saved_sets_load_back() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("set");
        let sensor = Sensor::ss411();
        let px = sensor.pixels as usize;
        let frames: Vec<u16> = (0..3 * px).map(|i| (i % 4096) as u16).collect();
        // Unit vectors: a truth row of any other length is normalised on loading.
        let u = |s: [f64; 3]| crate::sensor::geometry::unit(s).unwrap();
        let truths = [Truth::Sun([0.0, 0.0, 1.0]), Truth::Sun(u([0.1, 0.0, 1.0])), Truth::Sun(u([0.0, 0.2, 1.0]))];
        let c = DatasetContents {
            sensor: &sensor,
            frames: Some(FrameData::U16(&frames)),
            ideal: None,
            truths: Some(&truths),
            render: None,
            backend: None,
        };
        assert_eq!(save_dataset(&target, &c, false).unwrap(), 3);
        let ds = Dataset::load(&target, None).unwrap();
        assert_eq!(ds.n_frames, 3);
        assert_eq!(ds.frames, frames.iter().map(|&c| c as f32).collect::<Vec<_>>());
        assert_eq!(ds.truths.unwrap(), truths);
        assert!(save_dataset(&target, &c, false).is_err(), "an existing set is replaced only with force");
        let cmds = [PlatformCommand { a1: 0.1, a2: 0.2, a3: 0.0 }; 3];
        let lab: Vec<Truth> = cmds.iter().map(|&c| Truth::Platform(c)).collect();
        let c = DatasetContents { truths: Some(&lab), ..c };
        save_dataset(&target, &c, true).unwrap();
        let ds = Dataset::load(&target, None).unwrap();
        let Truth::Platform(p) = ds.truths.unwrap()[1] else { panic!("a lab set") };
        assert!((p.a1 - 0.1).abs() < 1e-15 && (p.a2 - 0.2).abs() < 1e-15);
        let short = DatasetContents { frames: Some(FrameData::U16(&frames[..px + 1])), ..c };
        assert!(save_dataset(&target, &short, true).unwrap_err().to_string().contains("whole frames"));
    }
}
