//! The sweep directory: one record per finished point (`points/NNNNNNN.json`, written to a
//! temporary name and renamed, so a kill at any moment leaves whole records or none), the
//! manifest, and the tables assembled from the records. Resume skips the points that have a
//! record; merge checks that the shards are one spec's complete, disjoint cover.

use super::run::PointStatus;
use super::SweepError;
use crate::dataset::{pid_alive, DatasetDir};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// `K/N`: this run evaluates the points `i` with `i mod N = K - 1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub k: usize,
    pub n: usize,
}

impl Shard {
    /// The whole sweep.
    pub const ALL: Shard = Shard { k: 1, n: 1 };

    /// Parse `K/N` (1 ≤ K ≤ N).
    pub fn parse(text: &str) -> Result<Shard, SweepError> {
        let bad = || SweepError::Input(format!("--shard {text}: must be K/N with 1 <= K <= N (e.g. 2/8)"));
        let (k, n) = text.split_once('/').ok_or_else(bad)?;
        let (k, n) = (k.trim().parse::<usize>().map_err(|_| bad())?, n.trim().parse::<usize>().map_err(|_| bad())?);
        if k == 0 || n == 0 || k > n {
            return Err(bad());
        }
        Ok(Shard { k, n })
    }

    /// True when point `i` belongs to this shard (strided: neighbouring grid points, which cost
    /// alike, spread over the shards).
    pub fn contains(&self, i: usize) -> bool {
        i % self.n == self.k - 1
    }

    /// How many of `total` points this shard holds.
    pub fn size(&self, total: usize) -> usize {
        (0..total).filter(|&i| self.contains(i)).count()
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.k, self.n)
    }
}

/// One finished point, as committed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    pub point: usize,
    pub spec_hash: String,
    pub status: PointStatus,
    /// The varied keys' values, as written in `results.csv`.
    pub values: Vec<String>,
    /// The metric cells, as written in `results.csv`.
    pub cells: Vec<String>,
    pub message: String,
}

impl Record {
    /// Its row of `results.csv`.
    pub fn row(&self) -> Vec<String> {
        let mut r = vec![self.point.to_string()];
        r.extend(self.values.iter().cloned());
        r.extend(self.cells.iter().cloned());
        r.push(self.status.as_str().to_string());
        r.push(self.message.clone());
        r
    }
}

/// Counts of a run's points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Counts {
    /// Points of the whole design.
    pub design: usize,
    /// Points of this shard (of the merged shards).
    pub here: usize,
    pub done: usize,
    pub ok: usize,
    pub non_physical: usize,
    pub failed: usize,
}

/// `manifest.json` of a sweep directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Always `"suncal-sweep"`: what `--force` and `merge` recognise.
    pub kind: String,
    pub suncal_version: String,
    pub spec_hash: String,
    pub seed: u64,
    pub design: String,
    /// Varied keys, in column order.
    pub keys: Vec<String>,
    /// Header of `results.csv`.
    pub columns: Vec<String>,
    pub shard: Shard,
    pub backend: String,
    pub complete: bool,
    pub counts: Counts,
    /// Points rejected as non-physical or failed, with the reason.
    pub rejected: Vec<(usize, String)>,
    pub failed: Vec<(usize, String)>,
    /// The shard directories a merge was made from.
    #[serde(default)]
    pub merged_from: Vec<String>,
    pub wall_time_s: f64,
    /// The whole resolved spec (base sensor included).
    pub spec: serde_json::Value,
}

/// What marks a directory as a sweep.
pub const KIND: &str = "suncal-sweep";

/// Files and directories a sweep owns inside its directory (`--force` removes only these).
const OWNED: [&str; 6] = ["manifest.json", "points", "results.csv", "sensitivity.csv", "plots", "summary.txt"];

/// An open sweep directory, locked for this process.
pub struct SweepDir {
    pub dir: PathBuf,
    lock: PathBuf,
}

fn io(path: &Path, e: std::io::Error) -> SweepError {
    SweepError::Io(format!("{}: {e}", path.display()))
}

/// Read a directory's manifest, `None` when it has none.
pub fn read_manifest(dir: &Path) -> Result<Option<Manifest>, SweepError> {
    let p = dir.join("manifest.json");
    if !p.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
    let m: Manifest = serde_json::from_str(&text)
        .map_err(|e| SweepError::Input(format!("{}: not a sweep manifest: {e}", p.display())))?;
    if m.kind != KIND {
        return Err(SweepError::Input(format!("{}: not a sweep manifest (kind `{}`)", p.display(), m.kind)));
    }
    Ok(Some(m))
}

impl SweepDir {
    /// Open `dir` for a run of spec `hash` on `shard`: create it, or resume it (`resume`: the
    /// same spec and shard), or replace a sweep there (`force`). Anything else is refused.
    pub fn open(dir: &Path, hash: &str, shard: Shard, resume: bool, force: bool) -> Result<SweepDir, SweepError> {
        if let Ok(meta) = std::fs::symlink_metadata(dir) {
            if meta.file_type().is_symlink() {
                return Err(SweepError::Input(format!(
                    "{}: --out is a symbolic link: give the real path",
                    dir.display()
                )));
            }
            if !meta.is_dir() {
                return Err(SweepError::Input(format!("{}: --out exists and is not a directory", dir.display())));
            }
        }
        let existing = if dir.is_dir() { read_manifest(dir)? } else { None };
        let nonempty = dir.is_dir() && std::fs::read_dir(dir).map_err(|e| io(dir, e))?.next().is_some();
        match (&existing, resume, force) {
            (Some(m), true, _) => {
                if m.spec_hash != hash {
                    return Err(SweepError::Input(format!(
                        "{}: made from another spec (hash {} here, {hash} now): --resume needs the same spec",
                        dir.display(),
                        m.spec_hash
                    )));
                }
                if m.shard != shard {
                    return Err(SweepError::Input(format!(
                        "{}: holds shard {}, not {shard}: resume it with --shard {}",
                        dir.display(),
                        m.shard,
                        m.shard
                    )));
                }
            }
            (Some(_), false, true) => Self::remove_owned(dir)?,
            (Some(_), false, false) => {
                return Err(SweepError::Input(format!(
                    "{}: a sweep is already there (--resume finishes it, --force replaces it)",
                    dir.display()
                )))
            }
            (None, _, _) if nonempty && !resume => {
                return Err(SweepError::Input(format!(
                    "{}: exists and is not a sweep directory (no sweep manifest.json): give a new or empty --out",
                    dir.display()
                )))
            }
            (None, _, _) => {}
        }
        std::fs::create_dir_all(dir.join("points")).map_err(|e| io(dir, e))?;
        let lock = dir.join(".sweep.lock");
        DatasetDir::take_lock(dir, &lock).map_err(|e| SweepError::Input(e.to_string()))?;
        let me = SweepDir { dir: dir.to_path_buf(), lock };
        me.remove_stale_temporaries();
        Ok(me)
    }

    fn remove_owned(dir: &Path) -> Result<(), SweepError> {
        for name in OWNED {
            let p = dir.join(name);
            let r = if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
            match r {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io(&p, e)),
                _ => {}
            }
        }
        Ok(())
    }

    /// Temporaries of killed runs (`.NAME.tmp-PID` whose process is gone): never records.
    fn remove_stale_temporaries(&self) {
        for sub in [self.dir.join("points"), self.dir.clone()] {
            let Ok(rd) = std::fs::read_dir(&sub) else { continue };
            for e in rd.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                let pid = name.rsplit_once(".tmp-").and_then(|(_, p)| p.parse::<u32>().ok());
                if name.starts_with('.') && pid.is_some_and(|p| !pid_alive(p)) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }

    fn record_path(&self, point: usize) -> PathBuf {
        self.dir.join("points").join(format!("{point:07}.json"))
    }

    /// The records already committed for spec `hash` (others are ignored and rewritten).
    pub fn records(&self, hash: &str) -> Result<BTreeMap<usize, Record>, SweepError> {
        read_records(&self.dir, hash)
    }

    /// Commit one point's record atomically.
    pub fn commit(&self, rec: &Record) -> Result<(), SweepError> {
        let p = self.record_path(rec.point);
        let text = serde_json::to_string(rec).map_err(|e| SweepError::Io(e.to_string()))?;
        write_atomic(&p, text.as_bytes())
    }
}

impl Drop for SweepDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.lock);
        crate::io::temps::untrack(&self.lock);
    }
}

/// Write `bytes` to `path` through a temporary name, synced, then renamed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SweepError> {
    use std::io::Write as _;
    let mut f =
        crate::io::AtomicFile::create(&path.display().to_string()).map_err(|e| SweepError::Io(e.to_string()))?;
    f.write_all(bytes).map_err(|e| io(path, e))?;
    f.commit().map_err(|e| SweepError::Io(e.to_string()))
}

/// Every record of `dir` made by spec `hash`; unreadable or foreign records are an error naming
/// the file (a half-written record cannot exist: records are renamed into place whole).
pub fn read_records(dir: &Path, hash: &str) -> Result<BTreeMap<usize, Record>, SweepError> {
    let mut out = BTreeMap::new();
    let pdir = dir.join("points");
    let Ok(rd) = std::fs::read_dir(&pdir) else { return Ok(out) };
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') || !name.ends_with(".json") {
            continue;
        }
        let p = e.path();
        let text = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
        let r: Record = serde_json::from_str(&text)
            .map_err(|e| SweepError::Input(format!("{}: not a sweep point record: {e}", p.display())))?;
        if r.spec_hash != hash {
            return Err(SweepError::Input(format!(
                "{}: made by another spec (hash {}, expected {hash})",
                p.display(),
                r.spec_hash
            )));
        }
        out.insert(r.point, r);
    }
    Ok(out)
}

/// Check that `shards` (their manifests) are the complete, disjoint shards of one spec; returns
/// the records of all of them in point order.
pub fn gather(shards: &[PathBuf]) -> Result<(Manifest, BTreeMap<usize, Record>), SweepError> {
    if shards.is_empty() {
        return Err(SweepError::Input("sweep merge: name the shard directories to merge".into()));
    }
    let mut manifests = Vec::new();
    for d in shards {
        let m = read_manifest(d)?
            .ok_or_else(|| SweepError::Input(format!("{}: not a sweep directory (no manifest.json)", d.display())))?;
        manifests.push(m);
    }
    let first = &manifests[0];
    let mut seen: BTreeMap<usize, &Path> = BTreeMap::new();
    for (d, m) in shards.iter().zip(&manifests) {
        if m.spec_hash != first.spec_hash {
            return Err(SweepError::Input(format!(
                "{}: made from another spec than {} (hash {} vs {}): shards must come from one spec",
                d.display(),
                shards[0].display(),
                m.spec_hash,
                first.spec_hash
            )));
        }
        if m.shard.n != first.shard.n {
            return Err(SweepError::Input(format!(
                "{}: is shard {} but {} is shard {}: shards must split the sweep the same way",
                d.display(),
                m.shard,
                shards[0].display(),
                first.shard
            )));
        }
        if let Some(other) = seen.insert(m.shard.k, d) {
            return Err(SweepError::Input(format!(
                "{} and {} are both shard {}: overlapping shards",
                other.display(),
                d.display(),
                m.shard
            )));
        }
    }
    let missing: Vec<String> =
        (1..=first.shard.n).filter(|k| !seen.contains_key(k)).map(|k| format!("{k}/{}", first.shard.n)).collect();
    if !missing.is_empty() {
        return Err(SweepError::Input(format!("sweep merge: missing shard(s) {}", missing.join(", "))));
    }
    let mut all = BTreeMap::new();
    for (d, m) in shards.iter().zip(&manifests) {
        let recs = read_records(d, &m.spec_hash)?;
        let want = m.shard.size(m.counts.design);
        let have = recs.keys().filter(|&&i| m.shard.contains(i) && i < m.counts.design).count();
        if have != want || recs.len() != want {
            return Err(SweepError::Input(format!(
                "{}: shard {} is incomplete ({have} of {want} points): finish it with --resume",
                d.display(),
                m.shard
            )));
        }
        all.extend(recs);
    }
    Ok((first.clone(), all))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_and_partition() {
        assert!(Shard::parse("0/3").is_err());
        assert!(Shard::parse("4/3").is_err());
        assert!(Shard::parse("2").is_err());
        assert!(Shard::parse("a/3").unwrap_err().to_string().contains("--shard a/3"));
        let shards: Vec<Shard> = (1..=3).map(|k| Shard::parse(&format!("{k}/3")).unwrap()).collect();
        for i in 0..100 {
            assert_eq!(shards.iter().filter(|s| s.contains(i)).count(), 1, "point {i}");
        }
        assert_eq!(shards.iter().map(|s| s.size(100)).sum::<usize>(), 100);
    }
}
