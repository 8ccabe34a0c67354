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

/// [`Truth::sensor_sun`] of every truth, the boresight rotation built once (its three `sin_cos`
/// per row were a tenth of a dataset's truth work): the same bits.
pub fn sensor_suns(truths: &[Truth], sensor: &Sensor) -> Vec<[f64; 3]> {
    let rotation = sensor.boresight.rotation();
    truths
        .iter()
        .map(|t| match t {
            Truth::Sun(s) => (rotation * glam::DVec3::from_array(*s)).to_array(),
            Truth::Platform(c) => sensor.mounting.sun_vector(*c),
        })
        .collect()
}

/// The truths of `truth.csv` in frame order: ids must be exactly `0..n` (the frame rows).
/// `Ok(None)` when the file does not exist. The common file (what `render` writes: plain cells,
/// ids in row order) is read by [`plain_truths`] in one streamed pass; anything else, and every
/// file with an error, by the general CSV reader, which names the row and column.
pub fn read_truths(dir: &Path, n: usize) -> Result<Option<Vec<Truth>>, DatasetError> {
    let path = dir.join("truth.csv");
    if !path.exists() {
        return Ok(None);
    }
    if let Some(t) = plain_truths(&path, n) {
        return Ok(Some(t));
    }
    general_truths(&path, n).map(Some)
}

/// [`read_truths`] by the general CSV reader (quoted cells, ids in any order, every error).
fn general_truths(path: &Path, n: usize) -> Result<Vec<Truth>, DatasetError> {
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
    Ok(out)
}

/// `cell.trim()`, without the scan for Unicode white space where the cell starts and ends with
/// a visible ASCII character (every number a writer of truth.csv prints).
fn trimmed(cell: &str) -> &str {
    match (cell.as_bytes().first(), cell.as_bytes().last()) {
        (Some(a), Some(b)) if a.is_ascii_graphic() && b.is_ascii_graphic() => cell,
        _ => cell.trim(),
    }
}

/// Bytes of truth.csv read per step of [`plain_truths`] (a reused buffer: no whole-file copy).
const TRUTH_CHUNK: usize = 1 << 18;

/// The columns [`plain_truths`] reads, by index in the header.
struct TruthColumns {
    /// Cells per row.
    width: usize,
    id: usize,
    /// `s0x, s0y, s0z`, or `a1_deg, a2_deg, a3_deg` when `platform`.
    values: [usize; 3],
    platform: bool,
}

impl TruthColumns {
    /// The header's columns, as the general reader names them (cells trimmed); `None` where it
    /// would refuse the header (duplicates, a missing column) or there is nothing to read.
    fn of(header: &str) -> Option<TruthColumns> {
        let names: Vec<&str> = header.split(',').map(str::trim).collect();
        let dup = names.iter().enumerate().any(|(k, h)| !h.is_empty() && names[..k].contains(h));
        let at = |name: &str| names.iter().position(|&h| h == name);
        let platform = at("a1_deg").is_some();
        let want = if platform { ["a1_deg", "a2_deg", "a3_deg"] } else { ["s0x", "s0y", "s0z"] };
        let values = [at(want[0])?, at(want[1])?, at(want[2])?];
        (!dup).then_some(TruthColumns { width: names.len(), id: at("id")?, values, platform })
    }

    /// Row `row`'s truth when its id is `row` and its cells parse as the general reader parses
    /// them (trimmed; finite numbers; a sun vector of non-zero length); `None` otherwise.
    fn truth(&self, line: &str, row: usize) -> Option<Truth> {
        let (mut id, mut v) = (None, [None; 3]);
        let last = self.values.iter().fold(self.id, |m, &c| m.max(c));
        let mut commas = memchr::memchr_iter(b',', line.as_bytes());
        let mut from = 0;
        for c in 0..=last {
            let to = commas.next().unwrap_or(line.len());
            let cell = trimmed(line.get(from..to)?);
            from = to + 1;
            if c == self.id {
                id = cell.parse::<u64>().ok();
            }
            for (k, &want) in self.values.iter().enumerate() {
                if c == want {
                    v[k] = cell.parse::<f64>().ok().filter(|x| x.is_finite());
                }
            }
        }
        // The cells past the last one read are only counted (a ragged row is the general reader's).
        let cells = if from > line.len() { last + 1 } else { last + 2 + commas.count() };
        if cells != self.width || id != Some(row as u64) {
            return None;
        }
        let v = [v[0]?, v[1]?, v[2]?];
        if self.platform {
            let [a1, a2, a3] = v.map(f64::to_radians);
            return Some(Truth::Platform(PlatformCommand { a1, a2, a3 }));
        }
        crate::sensor::geometry::unit(v).map(Truth::Sun)
    }
}

/// The truths of a plain truth.csv whose ids are `0..n` in row order, read a chunk at a time
/// and parsed as they arrive; `None` for anything the general reader must handle (a quote
/// character, ids out of order, a ragged row, a bad cell, a read error), which then reads the
/// file again and reports exactly what is wrong. Equal to the general reader wherever it returns.
pub fn plain_truths(path: &Path, n: usize) -> Option<Vec<Truth>> {
    use std::io::Read as _;
    let mut f = std::fs::File::open(path).ok()?;
    // Room for the rows grows as they are read: `n` comes from a file header, not from this file.
    let (mut buf, mut out) = (Vec::with_capacity(2 * TRUTH_CHUNK), Vec::with_capacity(n.min(1 << 20)));
    let mut cols: Option<TruthColumns> = None;
    loop {
        let have = buf.len();
        buf.resize(have + TRUTH_CHUNK, 0);
        let got = f.read(&mut buf[have..]).ok()?;
        buf.truncate(have + got);
        let eof = got == 0;
        // Whole lines only; a line longer than a chunk waits for the next read.
        let Some(whole) = (if eof { Some(buf.len()) } else { memchr::memrchr(b'\n', &buf).map(|k| k + 1) }) else {
            continue;
        };
        let text = std::str::from_utf8(&buf[..whole]).ok()?;
        if memchr::memchr(b'"', text.as_bytes()).is_some() {
            return None;
        }
        let mut from = 0;
        let ends =
            memchr::memchr_iter(b'\n', text.as_bytes()).chain((whole > 0 && !text.ends_with('\n')).then_some(whole));
        for end in ends {
            let line = &text[from..end];
            from = end + 1;
            let line = line.strip_suffix('\r').unwrap_or(line);
            if line.is_empty() {
                continue; // blank lines are skipped, as the general reader skips them
            }
            match &cols {
                None => cols = Some(TruthColumns::of(line)?),
                Some(c) if out.len() < n => out.push(c.truth(line, out.len())?),
                Some(_) => return None,
            }
        }
        buf.drain(..whole);
        if eof {
            break;
        }
    }
    (cols.is_some() && out.len() == n).then_some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The streamed reader against the general one on the files it must read and those it must
    /// leave to it (where the general reader's answer, value or error, stands).
    /// The batch rule against the one-at-a-time rule, bit for bit, on a tilted boresight.
    #[test]
    fn sensor_suns_are_each_truths_sensor_sun() {
        let mut sensor = Sensor::ss411();
        sensor.boresight = BoresightMounting { rx: 0.01, ry: -0.02, rz: 0.3 };
        let truths: Vec<Truth> = (0..50)
            .map(|i| {
                let a = i as f64 * 0.37;
                if i % 7 == 3 {
                    Truth::Platform(PlatformCommand { a1: 0.1 * a, a2: -0.05 * a, a3: 0.2 * a })
                } else {
                    Truth::Sun([0.1 * a.sin(), -0.2 * a.cos(), 1.0])
                }
            })
            .collect();
        let batch = sensor_suns(&truths, &sensor);
        for (t, b) in truths.iter().zip(&batch) {
            assert_eq!(t.sensor_sun(&sensor).map(f64::to_bits), b.map(f64::to_bits), "{t:?}");
        }
    }

    #[test]
    fn plain_truths_equal_the_general_reader_or_defer_to_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("truth.csv");
        let head = "id,s0x,s0y,s0z,zeta_deg,status\n";
        let row = |id: usize, x: f64| format!("{id},{x},0.25,0.9,{},ok\n", x * 3.0);
        // Long enough that rows straddle the chunk boundary, with a CRLF row and blank lines.
        let mut big = String::from(head);
        for id in 0..20_000 {
            big += &row(id, id as f64 * 1e-5);
        }
        big = big.replacen("\n7,", "\r\n7,", 1) + "\n\n";
        let cases: Vec<(String, bool)> = vec![
            (big, true),
            ("id,a3_deg,a1_deg,a2_deg\n0,1.5,-2,3\n1,0,0,0\n".into(), true),
            (" id , s0x ,s0y,s0z\n\n0, 0.1 ,0,1\n1,0,0.2,1\n".into(), true),
            // Unicode white space (an em space, a no-break space) is trimmed as the general reader trims it.
            ("id,s0x,s0y,s0z\n0,\u{2003}0.1\u{a0},0,1\n1,0,0.2 ,\u{2003}1\n".into(), true),
            // Ids in another order: the general reader's job.
            ("id,s0x,s0y,s0z\n1,0,0,1\n0,0.1,0,1\n".into(), false),
            ("id,s0x,s0y,s0z\n0,\"0.1\",0,1\n1,0,0,1\n".into(), false),
            ("id,s0x,s0y,s0z\n0,0.1,0,1\n1,0,0\n".into(), false),
            ("id,s0x,s0y,s0z\n0,nan,0,1\n1,0,0,1\n".into(), false),
            ("id,s0x,s0y,s0z\n0,0,0,0\n1,0,0,1\n".into(), false),
            ("id,s0x,s0y,s0z,s0x\n0,0,0,1,0\n1,0,0,1,0\n".into(), false),
            ("id,s0x,s0y\n0,0,0\n1,0,0\n".into(), false),
            ("id,s0x,s0y,s0z\n0,0.1,0,1\n".into(), false),
            ("id,s0x,s0y,s0z\n0,0.1,0,1\n1,0,0,1\n2,0,0,1\n".into(), false),
        ];
        for (text, plain) in cases {
            std::fs::write(&path, &text).unwrap();
            let n = if text.len() > 1000 { 20_000 } else { 2 };
            let fast = plain_truths(&path, n);
            let general = general_truths(&path, n);
            assert_eq!(fast.is_some(), plain, "{text:.60}");
            match (fast, general) {
                (Some(f), Ok(g)) => assert_eq!(f, g, "{text:.60}"),
                (Some(_), Err(e)) => panic!("read what the general reader refuses ({e}): {text:.60}"),
                (None, _) => {}
            }
        }
    }
}
