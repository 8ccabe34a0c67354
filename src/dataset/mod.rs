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
use npy::{open_npy, Dtype, FrameSource};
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
    /// Row-major `[frame][pixel]` \[ADU\].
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
    /// `manifest.json`, when the directory has one (checked against the files).
    pub manifest: Option<Manifest>,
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
        let (mut ds, source) = Dataset::open(dir, sensor, false)?;
        ds.frames = source.read_all()?.data;
        Ok(ds)
    }

    /// [`Dataset::load`] without the frames: every check, the sensor and the truth, and the
    /// frames as a [`FrameSource`] (streamed from disk with `stream`, for the common layouts).
    pub fn open(dir: &Path, sensor: Option<&Path>, stream: bool) -> Result<(Dataset, FrameSource), DatasetError> {
        let (mut ds, source) = Dataset::open_without_truth(dir, sensor, stream)?;
        (ds.truths, ds.truth) = ds.read_truth()?;
        Ok((ds, source))
    }

    /// The dataset's truth (`truth.csv`, when there is one), as [`Dataset::truths`] and
    /// [`Dataset::truth`] hold it; apart from [`Dataset::open_without_truth`] so that a caller
    /// can parse it while it starts on the frames.
    #[allow(clippy::type_complexity)]
    pub fn read_truth(&self) -> Result<(Option<Vec<Truth>>, Option<Vec<[f64; 3]>>), DatasetError> {
        let truths = truth::read_truths(&self.dir, self.n_frames)?;
        let truth = truths.as_ref().map(|t| truth::sensor_suns(t, &self.sensor));
        Ok((truths, truth))
    }

    /// [`Dataset::open`] with the truth left unread (`truths` and `truth` are `None`; see
    /// [`Dataset::read_truth`]).
    pub fn open_without_truth(
        dir: &Path,
        sensor: Option<&Path>,
        stream: bool,
    ) -> Result<(Dataset, FrameSource), DatasetError> {
        if !dir.is_dir() {
            let what = if dir.is_file() {
                // `frames.npy` alone names the working directory's set.
                let set = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
                format!("a file, not a dataset directory (the set is {})", set.display())
            } else {
                "no such dataset directory".to_string()
            };
            return Err(invalid(format!("{}: {what}", dir.display())));
        }
        let mut notes = Vec::new();
        let frames_file = frames_path(dir, &mut notes)?;
        let npy = open_npy(&frames_file, stream)?;
        let (rows, cols) = npy.shape();
        // Read once: the sensor may come from it, and it must agree with the files.
        let manifest = read_manifest(dir)?;
        let (sensor, sensor_from, from_manifest) = dataset_sensor(dir, manifest.as_ref(), sensor, &mut notes)?;
        if cols != sensor.pixels as usize {
            return Err(invalid(format!(
                "{}: frames are {} pixels wide but the sensor ({sensor_from}) has {} pixels",
                frames_file.display(),
                cols,
                sensor.pixels
            )));
        }
        if rows == 0 {
            return Err(invalid(format!("{}: no frames", frames_file.display())));
        }
        if let Some(m) = &manifest {
            check_manifest(dir, m, &frames_file, rows, cols, &mut notes)?;
        }
        let ds = Dataset {
            dir: dir.to_path_buf(),
            n_frames: rows,
            dtype: npy.dtype(),
            frames: Vec::new(),
            frames_file,
            sensor,
            sensor_from,
            sensor_is_manifest: from_manifest,
            manifest,
            truths: None,
            truth: None,
            notes,
        };
        Ok((ds, npy))
    }

    /// The same frames and truths seen with another sensor (the truth rule applied again).
    pub fn with_sensor(mut self, sensor: Sensor, from: &str) -> Dataset {
        self.truth = self.truths.as_ref().map(|t| truth::sensor_suns(t, &sensor));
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

/// A manifest must agree with the files it describes: frame and pixel counts, and which frame
/// file a noisy or a noise-off render wrote. A named file that this run does not read (a noisy
/// set's `frames_ideal.npy`, often deleted to save space) may be missing: a note says so.
fn check_manifest(
    dir: &Path,
    m: &Manifest,
    frames_file: &Path,
    rows: usize,
    cols: usize,
    notes: &mut Vec<String>,
) -> Result<(), DatasetError> {
    let name = dir.join("manifest.json").display().to_string();
    let used = frames_file.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    if let Some(c) = &m.counts {
        if c.frames != rows {
            return Err(invalid(format!("{name}: says {} frames but {used} holds {rows}", c.frames)));
        }
        if c.pixels as usize != cols {
            return Err(invalid(format!("{name}: says {} pixels a frame but {used} has {cols}", c.pixels)));
        }
    }
    if let Some(f) = &m.files {
        let named = f.frames.as_deref().unwrap_or(&f.ideal);
        if named != used {
            return Err(invalid(format!("{name}: names {named} as the frames but the directory's frames are {used}")));
        }
        // The frames in use exist (they were just opened); any other file is only noted.
        for file in [Some(&f.ideal), f.frames.as_ref()].into_iter().flatten().filter(|f| **f != used) {
            if !dir.join(file).exists() {
                notes.push(format!("{name}: names {file}, which is not in {} (not read here)", dir.display()));
            }
        }
    }
    if let (Some(r), Some(f)) = (&m.render, &m.files) {
        if r.noise != f.frames.is_some() {
            return Err(invalid(format!(
                "{name}: the noise flag ({}) disagrees with the frame files ({})",
                r.noise,
                if f.frames.is_some() { "frames.npy" } else { "ideal frames only" }
            )));
        }
    }
    Ok(())
}

/// The sensor: `--sensor`, else the manifest's `"sensor"`, else the embedded default.
fn dataset_sensor(
    dir: &Path,
    manifest: Option<&Manifest>,
    file: Option<&Path>,
    notes: &mut Vec<String>,
) -> Result<(Sensor, String, bool), DatasetError> {
    if let Some(p) = file {
        return Ok((load_sensor(p)?, p.display().to_string(), false));
    }
    match manifest {
        Some(m) => Ok((m.sensor.clone(), dir.join("manifest.json").display().to_string(), true)),
        None => {
            notes.push(format!("{} has no manifest.json; using the embedded default sensor", dir.display()));
            Ok((Sensor::ss411(), "embedded default".into(), false))
        }
    }
}

/// A dataset directory under construction: files go into a hidden sibling directory that is
/// renamed to the target by [`DatasetDir::commit`]; dropped uncommitted, it is removed.
///
/// What it will and will not do to the target:
/// - an existing target is replaced only with `force`, and only if it is a suncal dataset (a
///   directory with `manifest.json`), never `/`, `.`, `..` or an ancestor of the working
///   directory, never through a symbolic link;
/// - the replacement is crash-safe: on Linux the new and the old directory swap names in one
///   atomic step (`renameat2(RENAME_EXCHANGE)`), then the old one is deleted, so a kill at any
///   moment leaves a complete dataset under the final name (the old one, until the swap, is
///   complete too; after it, a stale `.NAME.tmp-PID`); elsewhere the old dataset is renamed
///   aside, the new one renamed in, then the old one deleted (between the two renames the old
///   one is complete under `.NAME.old-PID`);
/// - a second writer to the same target is refused while the first runs (`.NAME.lock`, created
///   exclusively, holding the writer's pid; a lock whose process is gone is taken over).
pub struct DatasetDir {
    tmp: PathBuf,
    target: PathBuf,
    lock: PathBuf,
    done: bool,
    /// Temporaries of earlier runs that were killed (their process is gone), for the caller to report.
    pub stale: Vec<PathBuf>,
}

fn io_err(target: &Path, error: std::io::Error) -> IoError {
    IoError::Io { file: target.display().to_string(), error }
}

fn refuse(target: &Path, why: &str) -> IoError {
    io_err(target, std::io::Error::other(why.to_string()))
}

/// True when a process with this pid runs on this machine (Linux `/proc`; elsewhere assumed alive).
pub fn pid_alive(pid: u32) -> bool {
    if !Path::new("/proc/self").exists() {
        return true;
    }
    Path::new("/proc").join(pid.to_string()).exists()
}

/// Temporaries of killed runs beside `target` (`.NAME.tmp-PID` files or directories and
/// `.NAME.old-PID` datasets whose process is gone): what a `kill -9` leaves behind.
pub fn stale_temporaries(target: &Path) -> Vec<PathBuf> {
    let parent = match target.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    DatasetDir::stale_temporaries(&parent, &name)
}

/// The pid in a `.NAME.tmp-PID` / `.NAME.old-PID` name.
fn pid_of(name: &str) -> Option<u32> {
    name.rsplit('-').next()?.parse().ok()
}

impl DatasetDir {
    /// Start building `target`; an existing target is an error unless `force` (see the type's rules).
    pub fn create(target: &Path, force: bool) -> Result<DatasetDir, IoError> {
        if let Ok(meta) = std::fs::symlink_metadata(target) {
            if meta.file_type().is_symlink() {
                return Err(refuse(target, "is a symbolic link: give the real directory"));
            }
            if !force {
                return Err(io_err(
                    target,
                    std::io::Error::new(
                        std::io::ErrorKind::AlreadyExists,
                        "already exists (use --force to replace it)",
                    ),
                ));
            }
            Self::check_replaceable(target, &meta)?;
        }
        let parent = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let name = target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let lock = parent.join(format!(".{name}.lock"));
        Self::take_lock(target, &lock)?;
        let stale = Self::stale_temporaries(&parent, &name);
        let tmp = crate::io::temp_name(target);
        let _ = std::fs::remove_dir_all(&tmp);
        if let Err(e) = crate::io::temps::create_tracked(&tmp, || std::fs::create_dir_all(&tmp)) {
            let _ = std::fs::remove_file(&lock);
            crate::io::temps::untrack(&lock);
            return Err(io_err(target, e));
        }
        Ok(DatasetDir { tmp, target: target.to_path_buf(), lock, done: false, stale })
    }

    /// `--force` replaces only a dataset, and never a directory the user stands in.
    fn check_replaceable(target: &Path, meta: &std::fs::Metadata) -> Result<(), IoError> {
        let name = target.file_name().map(|n| n.to_string_lossy().into_owned());
        if name.is_none() || matches!(name.as_deref(), Some(".") | Some("..")) {
            return Err(refuse(target, "is not a directory --force may replace (., .. or /)"));
        }
        if let (Ok(t), Ok(cwd)) = (std::fs::canonicalize(target), std::env::current_dir()) {
            if cwd.starts_with(&t) {
                return Err(refuse(target, "contains the working directory: refusing to replace it"));
            }
        }
        if !meta.is_dir() || !target.join("manifest.json").is_file() {
            return Err(refuse(target, "is not a suncal dataset (no manifest.json): --force replaces only datasets"));
        }
        Ok(())
    }

    /// Create the lock exclusively, tracked as a temporary of this run (`io::temps`); take over
    /// a lock whose writer is gone. `target` names the locked output in the refusal.
    pub fn take_lock(target: &Path, lock: &Path) -> Result<(), IoError> {
        use std::io::Write as _;
        for _ in 0..2 {
            // Tracked as it is made: a signal's clean-up never finds it made and unknown.
            let made = crate::io::temps::create_tracked(lock, || {
                std::fs::OpenOptions::new().write(true).create_new(true).open(lock)
            });
            match made {
                Ok(mut f) => {
                    let _ = write!(f, "{}", std::process::id());
                    return Ok(());
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let holder = std::fs::read_to_string(lock).ok().and_then(|t| t.trim().parse::<u32>().ok());
                    match holder {
                        Some(pid) if pid_alive(pid) && pid != std::process::id() => {
                            let why =
                                format!("is being written by another suncal (pid {pid}, lock {})", lock.display());
                            return Err(refuse(target, &why));
                        }
                        _ => {
                            let _ = std::fs::remove_file(lock);
                        }
                    }
                }
                Err(e) => return Err(io_err(target, e)),
            }
        }
        Err(refuse(target, "cannot take the write lock"))
    }

    /// `.NAME.tmp-PID` / `.NAME.old-PID` beside the target whose process is gone.
    pub fn stale_temporaries(parent: &Path, name: &str) -> Vec<PathBuf> {
        let (tmp, old) = (format!(".{name}.tmp-"), format!(".{name}.old-"));
        let Ok(rd) = std::fs::read_dir(parent) else { return Vec::new() };
        rd.filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| {
                let n = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                (n.starts_with(&tmp) || n.starts_with(&old)) && pid_of(&n).is_some_and(|pid| !pid_alive(pid))
            })
            .collect()
    }

    /// Path of a file inside the directory being built.
    pub fn file(&self, name: &str) -> PathBuf {
        self.tmp.join(name)
    }

    /// Move the finished directory into place, crash-safe (see the type's rules).
    pub fn commit(mut self) -> Result<(), IoError> {
        let target = self.target.clone();
        // Where the system can swap two names atomically, there is no moment without a dataset
        // under the final name: the new one takes it, the old one takes the temporary's name
        // and is deleted (a kill before that leaves it as a stale temporary).
        if std::fs::symlink_metadata(&target).is_ok() && exchange(&self.tmp, &target) {
            crate::io::temps::untrack(&self.tmp);
            self.done = true;
            let _ = std::fs::remove_dir_all(&self.tmp);
            return Ok(());
        }
        let aside = {
            let name = target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            target.with_file_name(format!(".{name}.old-{}", std::process::id()))
        };
        let had_old = std::fs::symlink_metadata(&target).is_ok();
        if had_old {
            std::fs::rename(&target, &aside).map_err(|e| io_err(&target, e))?;
        }
        if let Err(e) = std::fs::rename(&self.tmp, &target) {
            if had_old {
                let _ = std::fs::rename(&aside, &target);
            }
            return Err(io_err(&target, e));
        }
        crate::io::temps::untrack(&self.tmp);
        self.done = true;
        if had_old {
            let _ = std::fs::remove_dir_all(&aside);
        }
        Ok(())
    }
}

/// Swap the names `a` and `b` in one step (Linux `renameat2(RENAME_EXCHANGE)`); false where the
/// system or file system cannot, and the caller falls back to two renames.
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let (Ok(ca), Ok(cb)) =
        (std::ffi::CString::new(a.as_os_str().as_bytes()), std::ffi::CString::new(b.as_os_str().as_bytes()))
    else {
        return false;
    };
    // SAFETY: both paths are valid NUL-terminated strings that outlive the call; the syscall
    // reads them and touches no memory of ours.
    let r = unsafe {
        libc::syscall(
            libc::SYS_renameat2,
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    r == 0
}

#[cfg(not(target_os = "linux"))]
fn exchange(_: &Path, _: &Path) -> bool {
    false
}

impl Drop for DatasetDir {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.tmp);
            crate::io::temps::untrack(&self.tmp);
        }
        let _ = std::fs::remove_file(&self.lock);
        crate::io::temps::untrack(&self.lock);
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
        // Not a dataset (no manifest.json): even --force leaves it alone.
        let e = DatasetDir::create(&target, true).err().unwrap().to_string();
        assert!(e.contains("not a suncal dataset"), "{e}");
        assert!(target.join("x").exists());
        // A dataset is replaced, and the old one is gone only after the new one is in place.
        std::fs::write(target.join("manifest.json"), "{}").unwrap();
        let d = DatasetDir::create(&target, true).unwrap();
        std::fs::write(d.file("y"), "2").unwrap();
        d.commit().unwrap();
        assert!(target.join("y").exists() && !target.join("x").exists());
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left.len(), 1, "nothing but the dataset: {left:?}");
    }

    #[test]
    fn dot_dotdot_and_links_are_never_replaced() {
        let dir = tempfile::tempdir().unwrap();
        for bad in [Path::new("."), Path::new("..")] {
            let e = DatasetDir::create(bad, true).err().unwrap().to_string();
            assert!(e.contains("--force") || e.contains("working directory"), "{e}");
        }
        let link = dir.path().join("link");
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(dir.path(), &link).unwrap();
            let e = DatasetDir::create(&link, true).err().unwrap().to_string();
            assert!(e.contains("symbolic link"), "{e}");
        }
    }

    #[test]
    fn a_lock_held_by_a_live_process_is_respected() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("set");
        // pid 1 is always alive on Linux.
        std::fs::write(dir.path().join(".set.lock"), "1").unwrap();
        if Path::new("/proc/1").exists() {
            let e = DatasetDir::create(&target, false).err().unwrap().to_string();
            assert!(e.contains("another suncal (pid 1"), "{e}");
        }
        // A lock of a process that is gone is taken over.
        std::fs::write(dir.path().join(".set.lock"), "4294967").unwrap();
        assert!(DatasetDir::create(&target, false).is_ok());
    }
}
