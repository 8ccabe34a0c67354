//! Files in and out: CSV tables with named columns and row-precise errors, and atomic outputs
//! (temporary name in the same directory, then rename; `-` is stdin/stdout).

use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Why an input or output file failed; every message is one line naming the file (and row).
#[derive(Debug, Error)]
pub enum IoError {
    /// The file could not be opened, read or written.
    #[error("{file}: {error}")]
    Io { file: String, error: std::io::Error },
    /// The CSV is malformed (ragged row, bad quoting, no header).
    #[error("{file}: {message}")]
    Csv { file: String, message: String },
    /// A required column is absent.
    #[error("{file}: missing column `{column}` (header has: {header})")]
    MissingColumn { file: String, column: String, header: String },
    /// A cell could not be used.
    #[error("{file}: row {row} (line {line}), column `{column}`: {message}")]
    Cell { file: String, row: usize, line: u64, column: String, message: String },
}

/// A CSV file read whole, with its header.
pub struct CsvTable {
    /// The name used in messages.
    pub file: String,
    header: Vec<String>,
    rows: Vec<csv::StringRecord>,
}

/// Read a CSV file, or stdin for `-`.
pub fn read_csv(path: &str) -> Result<CsvTable, IoError> {
    let file = if path == "-" { "<stdin>".to_string() } else { path.to_string() };
    let mut text = String::new();
    let io = |source| IoError::Io { file: file.clone(), error: source };
    if path == "-" {
        std::io::stdin().read_to_string(&mut text).map_err(io)?;
    } else {
        File::open(path).and_then(|mut f| f.read_to_string(&mut text)).map_err(io)?;
    }
    let mut rd = csv::ReaderBuilder::new().trim(csv::Trim::All).from_reader(text.as_bytes());
    let csv_err = |e: csv::Error| IoError::Csv { file: file.clone(), message: e.to_string() };
    let header: Vec<String> = rd.headers().map_err(csv_err)?.iter().map(str::to_string).collect();
    if header.iter().all(|h| h.is_empty()) {
        return Err(IoError::Csv { file, message: "empty file: no header row".into() });
    }
    // A duplicated column would let one of two different values win silently.
    for (k, h) in header.iter().enumerate() {
        if !h.is_empty() && header[..k].contains(h) {
            return Err(IoError::Csv { file, message: format!("duplicate column `{h}` in the header") });
        }
    }
    let rows = rd.records().collect::<Result<Vec<_>, _>>().map_err(csv_err)?;
    Ok(CsvTable { file, header, rows })
}

impl CsvTable {
    /// Number of data rows.
    pub fn len(&self) -> usize {
        self.rows.len()
    }
    /// Whether there are no data rows.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
    /// Index of a required column.
    pub fn column(&self, name: &str) -> Result<usize, IoError> {
        self.header.iter().position(|h| h == name).ok_or_else(|| IoError::MissingColumn {
            file: self.file.clone(),
            column: name.to_string(),
            // Escaped: a quoted header cell may hold a newline, and an error is one line.
            header: self.header.iter().map(|h| h.escape_debug().to_string()).collect::<Vec<_>>().join(","),
        })
    }
    /// Whether a column is present.
    pub fn has_column(&self, name: &str) -> bool {
        self.header.iter().any(|h| h == name)
    }

    fn cell_error(&self, row: usize, col: usize, message: String) -> IoError {
        let line = self.rows[row].position().map(|p| p.line()).unwrap_or(0);
        IoError::Cell { file: self.file.clone(), row: row + 1, line, column: self.header[col].clone(), message }
    }

    /// The raw text of a cell.
    pub fn text(&self, row: usize, col: usize) -> &str {
        self.rows[row].get(col).unwrap_or("")
    }

    /// A finite number; empty, non-numeric, NaN and infinite cells are errors naming the row.
    pub fn f64(&self, row: usize, col: usize) -> Result<f64, IoError> {
        let t = self.text(row, col);
        match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(v) => Err(self.cell_error(row, col, format!("{v} is not a finite number"))),
            Err(_) if t.is_empty() => Err(self.cell_error(row, col, "empty cell".into())),
            Err(_) => Err(self.cell_error(row, col, format!("'{}' is not a number", t.escape_debug()))),
        }
    }

    /// A non-negative integer id.
    pub fn id(&self, row: usize, col: usize) -> Result<u64, IoError> {
        let t = self.text(row, col);
        t.parse::<u64>().map_err(|_| self.cell_error(row, col, format!("'{t}' is not a non-negative integer id")))
    }

    /// Several named f64 columns at once for every row.
    pub fn f64_columns<const N: usize>(&self, names: [&str; N]) -> Result<Vec<[f64; N]>, IoError> {
        let cols = names.map(|n| self.column(n));
        let mut idx = [0usize; N];
        for (i, c) in cols.into_iter().enumerate() {
            idx[i] = c?;
        }
        (0..self.len())
            .map(|r| {
                let mut v = [0.0; N];
                for (k, &c) in idx.iter().enumerate() {
                    v[k] = self.f64(r, c)?;
                }
                Ok(v)
            })
            .collect()
    }

    /// The `id` column, checked for duplicates.
    pub fn ids(&self) -> Result<Vec<u64>, IoError> {
        let c = self.column("id")?;
        let mut seen = std::collections::HashSet::new();
        (0..self.len())
            .map(|r| {
                let id = self.id(r, c)?;
                if !seen.insert(id) {
                    return Err(self.cell_error(r, c, format!("duplicate id {id}")));
                }
                Ok(id)
            })
            .collect()
    }
}

/// An output that appears under its final name only when complete: written to a hidden
/// temporary file in the same directory and renamed by [`AtomicFile::commit`]. Dropping it
/// uncommitted removes the temporary file. `-` writes straight to stdout.
pub struct AtomicFile {
    target: Option<(PathBuf, PathBuf)>,
    out: Option<Box<dyn Write>>,
    name: String,
}

impl AtomicFile {
    /// Open `path` (or stdout for `-`) for writing.
    pub fn create(path: &str) -> Result<AtomicFile, IoError> {
        if path == "-" {
            let out: Box<dyn Write> = Box::new(BufWriter::new(std::io::stdout()));
            return Ok(AtomicFile { target: None, out: Some(out), name: "<stdout>".into() });
        }
        let final_path = PathBuf::from(path);
        let tmp = temp_name(&final_path);
        let f = File::create(&tmp).map_err(|source| IoError::Io { file: path.to_string(), error: source })?;
        temps::track(&tmp);
        let out: Box<dyn Write> = Box::new(BufWriter::new(f));
        Ok(AtomicFile { target: Some((tmp, final_path)), out: Some(out), name: path.to_string() })
    }

    /// The name used in messages.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Flush, sync and move into place.
    pub fn commit(mut self) -> Result<(), IoError> {
        let io = |source| IoError::Io { file: self.name.clone(), error: source };
        let mut out = self.out.take().expect("not yet committed");
        out.flush().map_err(io)?;
        drop(out);
        if let Some((tmp, fin)) = self.target.take() {
            File::open(&tmp).and_then(|f| f.sync_all()).map_err(io)?;
            std::fs::rename(&tmp, &fin).map_err(io)?;
            temps::untrack(&tmp);
        }
        Ok(())
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.out.as_mut().expect("open").write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.out.as_mut().expect("open").flush()
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if let Some((tmp, _)) = self.target.take() {
            self.out.take();
            let _ = std::fs::remove_file(&tmp);
            temps::untrack(&tmp);
        }
    }
}

/// The temporaries of this process that are not yet renamed into place, so that a signal handler
/// (the command line's) can remove them before the process exits.
pub mod temps {
    use std::path::{Path, PathBuf};
    use std::sync::Mutex;

    static TEMPS: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

    /// Remember `p` (a file or a directory) as a temporary of this process.
    pub fn track(p: &Path) {
        TEMPS.lock().unwrap_or_else(|e| e.into_inner()).push(p.to_path_buf());
    }

    /// Forget `p` (renamed into place or removed).
    pub fn untrack(p: &Path) {
        TEMPS.lock().unwrap_or_else(|e| e.into_inner()).retain(|q| q != p);
    }

    /// Remove every tracked temporary (best effort); returns how many were removed.
    pub fn remove_all() -> usize {
        let list = std::mem::take(&mut *TEMPS.lock().unwrap_or_else(|e| e.into_inner()));
        list.iter().filter(|p| std::fs::remove_dir_all(p).or_else(|_| std::fs::remove_file(p)).is_ok()).count()
    }
}

/// `.NAME.tmp-PID` beside the target, so the rename never crosses a file system.
pub fn temp_name(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Write a CSV file atomically: `header` then every row from `rows`.
pub fn write_csv<I>(path: &str, header: &[&str], rows: I) -> Result<(), IoError>
where
    I: IntoIterator<Item = Vec<String>>,
{
    let file = AtomicFile::create(path)?;
    let name = file.name().to_string();
    let mut w = csv::Writer::from_writer(file);
    // An I/O failure stays an I/O error (a closed pipe must be recognisable as one).
    let err = |e: csv::Error| {
        if e.is_io_error() {
            if let csv::ErrorKind::Io(error) = e.into_kind() {
                return IoError::Io { file: name.clone(), error };
            }
            unreachable!("is_io_error guarantees ErrorKind::Io");
        }
        IoError::Csv { file: name.clone(), message: e.to_string() }
    };
    w.write_record(header).map_err(err)?;
    for r in rows {
        w.write_record(&r).map_err(err)?;
    }
    let file = w.into_inner().map_err(|e| IoError::Io { file: name.clone(), error: e.into_error() })?;
    file.commit()
}

/// Memory the system can still give this process without swapping [bytes] (Linux
/// `MemAvailable`), `None` where unknown: a guard that turns an allocation the machine cannot
/// hold into an error before it is attempted (the kernel would kill the process instead).
pub fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb.saturating_mul(1024))
}

/// `12.8 GB`-style sizes for messages.
pub fn gigabytes(bytes: u64) -> String {
    format!("{:.1} GB", bytes as f64 / 1e9)
}

/// Format a float so it reads back exactly (shortest round trip; exponent form when tiny or huge).
pub fn num(v: f64) -> String {
    format!("{v:?}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(text: &str) -> CsvTable {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.csv");
        std::fs::write(&p, text).unwrap();
        read_csv(p.to_str().unwrap()).unwrap()
    }

    #[test]
    fn duplicate_columns_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.csv");
        std::fs::write(&p, "id,s0x,s0y,s0z,s0x\n0,1,0,0,0\n").unwrap();
        let e = read_csv(p.to_str().unwrap()).err().unwrap().to_string();
        assert!(e.contains("duplicate column `s0x`"), "{e}");
    }

    #[test]
    fn cells_parse_and_fail_with_row_and_column() {
        let t = table("id,a,b\n0,1.5,2\n1,x,3\n2,NaN,4\n3,,5\n");
        assert_eq!(t.f64(0, 1).unwrap(), 1.5);
        let e = t.f64(1, 1).unwrap_err().to_string();
        assert!(e.contains("row 2 (line 3)") && e.contains("`a`") && e.contains("'x'"), "{e}");
        assert!(t.f64(2, 1).unwrap_err().to_string().contains("not a finite number"));
        assert!(t.f64(3, 1).unwrap_err().to_string().contains("empty cell"));
        let e = t.column("c").err().unwrap().to_string();
        assert!(e.contains("missing column `c`"), "{e}");
    }

    #[test]
    fn duplicate_ids_are_rejected() {
        let t = table("id,a\n0,1\n0,2\n");
        assert!(t.ids().unwrap_err().to_string().contains("duplicate id 0"));
    }

    #[test]
    fn atomic_file_appears_only_on_commit() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.csv");
        let ps = p.to_str().unwrap();
        {
            let mut f = AtomicFile::create(ps).unwrap();
            f.write_all(b"partial").unwrap();
        } // dropped: interrupted
        assert!(!p.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "temporary file left behind");
        write_csv(ps, &["a"], vec![vec!["1".to_string()]]).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "a\n1\n");
    }
}
