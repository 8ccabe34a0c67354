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
    rows: Rows,
}

/// The data rows: a file without quotes is kept as its text and one span per row, split in
/// parallel and cut into cells on access (a truth table of 1e6 rows has 13e6 cells, and most
/// callers read four columns); a file with quotes goes through the `csv` crate's records.
enum Rows {
    Plain { text: String, spans: Vec<RowSpan> },
    Quoted(Vec<csv::StringRecord>),
}

/// One data row of a plain file: its bytes `start..end` (no line terminator) and its line number.
#[derive(Clone, Copy)]
struct RowSpan {
    start: usize,
    end: usize,
    line: u64,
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
    parse_csv(file, text)
}

/// Parse CSV `text` read from `file`: the plain splitter when there is no quote character, the
/// `csv` crate otherwise; both trim cells, skip blank lines and refuse ragged rows.
fn parse_csv(file: String, text: String) -> Result<CsvTable, IoError> {
    let (header, rows) = if memchr::memchr(b'"', text.as_bytes()).is_none() {
        plain_rows(&file, text)?
    } else {
        quoted_rows(&file, &text)?
    };
    checked(file, header, rows)
}

/// The table, if its header is usable.
fn checked(file: String, header: Vec<String>, rows: Rows) -> Result<CsvTable, IoError> {
    if header.iter().all(|h| h.is_empty()) {
        return Err(IoError::Csv { file, message: "empty file: no header row".into() });
    }
    // A duplicated column would let one of two different values win silently.
    for (k, h) in header.iter().enumerate() {
        if !h.is_empty() && header[..k].contains(h) {
            return Err(IoError::Csv { file, message: format!("duplicate column `{h}` in the header") });
        }
    }
    Ok(CsvTable { file, header, rows })
}

fn quoted_rows(file: &str, text: &str) -> Result<(Vec<String>, Rows), IoError> {
    let mut rd = csv::ReaderBuilder::new().trim(csv::Trim::All).from_reader(text.as_bytes());
    let csv_err = |e: csv::Error| IoError::Csv { file: file.to_string(), message: e.to_string() };
    let header: Vec<String> = rd.headers().map_err(csv_err)?.iter().map(str::to_string).collect();
    let rows = rd.records().collect::<Result<Vec<_>, _>>().map_err(csv_err)?;
    Ok((header, Rows::Quoted(rows)))
}

/// Lines of `text[from..to]` (which starts at a line start), numbered from `line`: the
/// non-empty ones as spans (the `csv` crate skips empty lines too, but reads a line of spaces as
/// a row), and how many lines there were.
fn line_spans(text: &[u8], from: usize, to: usize, line: u64) -> (Vec<RowSpan>, u64) {
    let mut spans = Vec::with_capacity((to - from) / 64 + 1);
    let mut n = 0;
    for s in lines(text, from, to, line) {
        if s.end > s.start {
            spans.push(s);
        }
        n += 1;
    }
    (spans, n)
}

/// Every line of `text[from..to]`, empty ones included, as a span without its terminator
/// (`\n` or `\r\n`), numbered from `line`.
fn lines(text: &[u8], from: usize, to: usize, line: u64) -> impl Iterator<Item = RowSpan> + '_ {
    let mut start = from;
    let mut n = 0;
    std::iter::from_fn(move || {
        if start >= to {
            return None;
        }
        let end = memchr::memchr(b'\n', &text[start..to]).map_or(to, |k| start + k);
        let body = if end > start && text[end - 1] == b'\r' { end - 1 } else { end };
        let span = RowSpan { start, end: body, line: line + n };
        n += 1;
        start = end + 1;
        Some(span)
    })
}

fn plain_rows(file: &str, text: String) -> Result<(Vec<String>, Rows), IoError> {
    use rayon::prelude::*;
    let bytes = text.as_bytes();
    // The header is the first non-empty line (only that far is read here).
    let Some(head) = lines(bytes, 0, bytes.len(), 1).find(|s| s.end > s.start) else {
        return Ok((vec![String::new()], Rows::Plain { text, spans: Vec::new() }));
    };
    let header: Vec<String> = text[head.start..head.end].split(',').map(|h| h.trim().to_string()).collect();
    // The body cut at newlines into one piece per ~1 MiB, split in parallel, numbered after.
    let body = bytes[head.start..].iter().position(|&b| b == b'\n').map_or(bytes.len(), |k| head.start + k + 1);
    let mut cuts = vec![body];
    while let Some(&last) = cuts.last() {
        let probe = last + (1 << 20);
        if probe >= bytes.len() {
            break;
        }
        let next = memchr::memchr(b'\n', &bytes[probe..]).map_or(bytes.len(), |k| probe + k + 1);
        cuts.push(next);
    }
    cuts.push(bytes.len());
    cuts.dedup();
    let pieces: Vec<(Vec<RowSpan>, u64)> = cuts.par_windows(2).map(|w| line_spans(bytes, w[0], w[1], 0)).collect();
    let mut line = head.line + 1;
    let mut spans = Vec::with_capacity(pieces.iter().map(|p| p.0.len()).sum());
    for (piece, lines) in pieces {
        spans.extend(piece.into_iter().map(|s| RowSpan { line: s.line + line, ..s }));
        line += lines;
    }
    let want = header.len() - 1;
    let ragged = spans.par_iter().find_first(|s| memchr::memchr_iter(b',', &bytes[s.start..s.end]).count() != want);
    if let Some(s) = ragged {
        let got = memchr::memchr_iter(b',', &bytes[s.start..s.end]).count() + 1;
        return Err(IoError::Csv {
            file: file.to_string(),
            message: format!("line {}: {got} fields, but the header has {}", s.line, header.len()),
        });
    }
    Ok((header, Rows::Plain { text, spans }))
}

impl CsvTable {
    /// Number of data rows.
    pub fn len(&self) -> usize {
        match &self.rows {
            Rows::Plain { spans, .. } => spans.len(),
            Rows::Quoted(r) => r.len(),
        }
    }
    /// Whether there are no data rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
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
        let line = match &self.rows {
            Rows::Plain { spans, .. } => spans[row].line,
            Rows::Quoted(r) => r[row].position().map(|p| p.line()).unwrap_or(0),
        };
        IoError::Cell { file: self.file.clone(), row: row + 1, line, column: self.header[col].clone(), message }
    }

    /// The raw text of a cell.
    pub fn text(&self, row: usize, col: usize) -> &str {
        match &self.rows {
            Rows::Plain { .. } => self.texts(row, [col])[0],
            Rows::Quoted(r) => r[row].get(col).unwrap_or(""),
        }
    }

    /// The raw text of several cells of one row, the row split once.
    fn texts<const N: usize>(&self, row: usize, cols: [usize; N]) -> [&str; N] {
        let Rows::Plain { text, spans } = &self.rows else {
            return cols.map(|c| self.text(row, c));
        };
        // (`text` of a plain row comes here: one rule for cutting a row into cells.)
        let s = spans[row];
        let line = &text[s.start..s.end];
        let mut out = [""; N];
        let mut from = 0;
        let commas = memchr::memchr_iter(b',', line.as_bytes()).chain(std::iter::once(line.len()));
        for (c, to) in commas.enumerate() {
            for (k, &want) in cols.iter().enumerate() {
                if want == c {
                    out[k] = line[from..to].trim();
                }
            }
            from = to + 1;
        }
        out
    }

    /// A finite number; empty, non-numeric, NaN and infinite cells are errors naming the row.
    pub fn f64(&self, row: usize, col: usize) -> Result<f64, IoError> {
        self.f64_of(self.text(row, col), row, col)
    }

    /// [`Self::f64`] of a cell's text `t` (at `row`, `col` for the error).
    fn f64_of(&self, t: &str, row: usize, col: usize) -> Result<f64, IoError> {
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

    /// Several named f64 columns at once for every row (rows parsed in parallel; the error is
    /// the first bad row's).
    pub fn f64_columns<const N: usize>(&self, names: [&str; N]) -> Result<Vec<[f64; N]>, IoError> {
        let cols = names.map(|n| self.column(n));
        let mut idx = [0usize; N];
        for (i, c) in cols.into_iter().enumerate() {
            idx[i] = c?;
        }
        by_row(self.len(), |r| {
            let cells = self.texts(r, idx);
            let mut v = [0.0; N];
            for (k, &c) in idx.iter().enumerate() {
                v[k] = self.f64_of(cells[k], r, c)?;
            }
            Ok(v)
        })
    }

    /// The `id` column, checked for duplicates (the error names the later row of a pair).
    pub fn ids(&self) -> Result<Vec<u64>, IoError> {
        use rayon::prelude::*;
        let c = self.column("id")?;
        let ids = by_row(self.len(), |r| self.id(r, c))?;
        let top = ids.iter().copied().max().unwrap_or(0);
        let dup = if top < 4 * ids.len() as u64 + 1024 {
            // Dense ids (the usual 0..N-1): one pass with a seen-bit per id; the first repeat in
            // row order is the smallest later row of a pair.
            let mut seen = vec![0u64; (top / 64 + 1) as usize];
            ids.iter().position(|&id| {
                let (w, b) = ((id / 64) as usize, 1u64 << (id % 64));
                let again = seen[w] & b != 0;
                seen[w] |= b;
                again
            })
        } else {
            let mut order: Vec<usize> = (0..ids.len()).collect();
            order.par_sort_unstable_by_key(|&r| (ids[r], r));
            order.windows(2).filter(|w| ids[w[0]] == ids[w[1]]).map(|w| w[1]).min()
        };
        if let Some(r) = dup {
            return Err(self.cell_error(r, c, format!("duplicate id {}", ids[r])));
        }
        Ok(ids)
    }
}

/// `f` of rows `0..n` in parallel; on failure the first bad row's error, as a serial read gives.
fn by_row<T: Send>(n: usize, f: impl Fn(usize) -> Result<T, IoError> + Sync) -> Result<Vec<T>, IoError> {
    use rayon::prelude::*;
    match (0..n).into_par_iter().with_min_len(4096).map(&f).collect() {
        Ok(v) => Ok(v),
        Err(_) => (0..n).map(f).collect(),
    }
}

/// Bytes after which [`WriteBack`] asks its syncer to make what it has written durable.
const WRITE_BACK_BYTES: u64 = 4 << 20;

/// A buffered file writer that makes its file durable while it is being written: every
/// `WRITE_BACK_BYTES` a background thread runs `fdatasync` on it, so the writeback and the
/// disk's cache flush (on this VM ≈1.3 ms a MB, and `sync_file_range` hints did not shorten the final
/// `fsync`) overlap the work that produces the bytes, and [`WriteBack::sync`] waits for the tail
/// only. The syncer's first error is kept and returned by [`WriteBack::sync`]: an `fsync` error is
/// reported once per open file, so it would otherwise be lost to the final sync.
pub struct WriteBack {
    out: BufWriter<File>,
    written: u64,
    started: u64,
    syncer: Option<Syncer>,
    /// No syncer could be started: do not try again for every chunk.
    no_syncer: bool,
}

/// The background `fdatasync` of a [`WriteBack`]: a request channel and the thread's first error.
struct Syncer {
    ask: std::sync::mpsc::Sender<()>,
    done: std::thread::JoinHandle<std::io::Result<()>>,
}

impl Syncer {
    /// The syncer of a clone of `f`; `None` if no thread can be had (the final sync then does
    /// all the work, as it would without a syncer).
    fn start(f: &File) -> Option<Syncer> {
        let f = f.try_clone().ok()?;
        let (ask, asked) = std::sync::mpsc::channel::<()>();
        let done = std::thread::Builder::new()
            .name("suncal-sync".into())
            .spawn(move || -> std::io::Result<()> {
                while asked.recv().is_ok() {
                    while asked.try_recv().is_ok() {} // one sync covers every request made so far
                    f.sync_data()?;
                }
                Ok(())
            })
            .ok()?;
        Some(Syncer { ask, done })
    }

    /// Stop after the sync in progress; its first error.
    fn finish(self) -> std::io::Result<()> {
        drop(self.ask);
        self.done.join().unwrap_or_else(|_| Err(std::io::Error::other("the file syncer panicked")))
    }
}

impl WriteBack {
    /// Buffered writes to `f`.
    pub fn new(f: File) -> WriteBack {
        WriteBack { out: BufWriter::with_capacity(1 << 16, f), written: 0, started: 0, syncer: None, no_syncer: false }
    }

    /// Have the syncer make bytes up to `written` durable (in the background).
    fn start_write_back(&mut self) -> std::io::Result<()> {
        self.out.flush()?;
        if self.syncer.is_none() && !self.no_syncer {
            self.syncer = Syncer::start(self.out.get_ref());
            self.no_syncer = self.syncer.is_none();
        }
        if let Some(s) = &self.syncer {
            // A syncer that stopped on an error has it waiting for `sync`.
            let _ = s.ask.send(());
        }
        self.started = self.written;
        Ok(())
    }

    /// Flush, wait for the syncer (its error, if any), and `fsync`.
    pub fn sync(&mut self) -> std::io::Result<()> {
        self.out.flush()?;
        if let Some(s) = self.syncer.take() {
            s.finish()?;
        }
        self.out.get_ref().sync_all()
    }
}

impl Write for WriteBack {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.out.write(buf)?;
        self.written += n as u64;
        if self.written - self.started >= WRITE_BACK_BYTES {
            self.start_write_back()?;
        }
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

/// A writer that can be made durable: [`WriteBack`], and stdout (where syncing is flushing).
pub trait SyncWrite: Write + Send {
    /// Flush and make what was written durable.
    fn sync(&mut self) -> std::io::Result<()>;
}

impl SyncWrite for WriteBack {
    fn sync(&mut self) -> std::io::Result<()> {
        WriteBack::sync(self)
    }
}

impl SyncWrite for BufWriter<std::io::Stdout> {
    fn sync(&mut self) -> std::io::Result<()> {
        self.flush()
    }
}

/// An output that appears under its final name only when complete: written to a hidden
/// temporary file in the same directory and renamed by [`AtomicFile::commit`]. Dropping it
/// uncommitted removes the temporary file. `-` writes straight to stdout.
pub struct AtomicFile {
    target: Option<(PathBuf, PathBuf)>,
    out: Option<Box<dyn SyncWrite>>,
    name: String,
}

impl AtomicFile {
    /// Open `path` (or stdout for `-`) for writing.
    pub fn create(path: &str) -> Result<AtomicFile, IoError> {
        if path == "-" {
            let out: Box<dyn SyncWrite> = Box::new(BufWriter::new(std::io::stdout()));
            return Ok(AtomicFile { target: None, out: Some(out), name: "<stdout>".into() });
        }
        let final_path = PathBuf::from(path);
        let tmp = temp_name(&final_path);
        // As a dataset's or a report's directory: the folders an output names are made, so that
        // a long run does not fail only at its end, when it writes this file. Made inside the
        // tracked step: once a signal has removed the run's temporaries, a file meant for a
        // removed dataset directory must not make that directory again.
        let parent = final_path.parent().filter(|p| !p.as_os_str().is_empty());
        let f = temps::create_tracked(&tmp, || {
            parent.map_or(Ok(()), std::fs::create_dir_all)?;
            File::create(&tmp)
        })
        .map_err(|source| IoError::Io { file: path.to_string(), error: source })?;
        let out: Box<dyn SyncWrite> = Box::new(WriteBack::new(f));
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
        out.sync().map_err(io)?;
        drop(out);
        if let Some((tmp, fin)) = self.target.take() {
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

    /// The temporaries of this process, `None` once [`remove_all`] has run (the process is
    /// exiting: nothing more may be created).
    static TEMPS: Mutex<Option<Vec<PathBuf>>> = Mutex::new(Some(Vec::new()));

    fn temps() -> std::sync::MutexGuard<'static, Option<Vec<PathBuf>>> {
        TEMPS.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Create the temporary `p` by `create` and remember it, as one step against [`remove_all`]:
    /// a signal's clean-up either finds `p` tracked or stops it being made (an `Interrupted`
    /// error), never runs between the two.
    pub fn create_tracked<T>(p: &Path, create: impl FnOnce() -> std::io::Result<T>) -> std::io::Result<T> {
        let mut guard = temps();
        let Some(list) = guard.as_mut() else {
            return Err(std::io::Error::new(std::io::ErrorKind::Interrupted, "the run is being interrupted"));
        };
        let made = create()?;
        list.push(p.to_path_buf());
        Ok(made)
    }

    /// Forget `p` (renamed into place or removed).
    pub fn untrack(p: &Path) {
        if let Some(list) = temps().as_mut() {
            list.retain(|q| q != p);
        }
    }

    /// Remove every tracked temporary (best effort) and refuse new ones; returns how many were
    /// removed.
    pub fn remove_all() -> usize {
        let mut guard = temps();
        let list = guard.take().unwrap_or_default();
        list.iter().filter(|p| remove(p)).count()
    }

    /// Remove `p`, trying again while it is still there: the run's other threads go on until
    /// the process exits, and a file one of them creates or renames inside a temporary
    /// directory while it is being removed makes the last `rmdir` fail (not empty).
    fn remove(p: &Path) -> bool {
        for _ in 0..200 {
            if std::fs::remove_dir_all(p).or_else(|_| std::fs::remove_file(p)).is_ok() {
                return true;
            }
            if std::fs::symlink_metadata(p).is_err() {
                return false;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        false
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

/// Rows formatted per parallel task of [`write_plain_csv`].
const PLAIN_CHUNK: usize = 1024;

/// A CSV of `n` rows whose fields need no quoting (numbers, status words, empty cells), as
/// [`write_csv`] writes it byte for byte, with the rows formatted in parallel: `row(buf, i)`
/// appends row `i` and its newline (numbers by [`push_num`]); blocks of rows are formatted by
/// the pool and written in order, so only a block is ever held. Atomic, as [`write_csv`].
pub fn write_plain_csv<F>(path: &str, header: &[&str], n: usize, row: F) -> Result<(), IoError>
where
    F: Fn(&mut Vec<u8>, usize) + Sync,
{
    use rayon::prelude::*;
    let mut file = AtomicFile::create(path)?;
    let name = file.name().to_string();
    let io = |error| IoError::Io { file: name.clone(), error };
    file.write_all(format!("{}\n", header.join(",")).as_bytes()).map_err(io)?;
    let step = PLAIN_CHUNK * rayon::current_num_threads().max(1);
    for start in (0..n).step_by(step) {
        let end = (start + step).min(n);
        let bufs: Vec<Vec<u8>> = (start..end)
            .into_par_iter()
            .step_by(PLAIN_CHUNK)
            .map(|first| {
                let mut buf = Vec::with_capacity(PLAIN_CHUNK * 160);
                for i in first..(first + PLAIN_CHUNK).min(end) {
                    row(&mut buf, i);
                }
                buf
            })
            .collect();
        for b in &bufs {
            file.write_all(b).map_err(io)?;
        }
    }
    file.commit()
}

/// [`num`] appended to `buf`, without a `String` or the formatting machinery.
#[inline]
pub fn push_num(buf: &mut Vec<u8>, v: f64) {
    // zmij writes ryu's digits several times faster than `{v:?}`, but spells the exponents
    // from 1e16 `1e+16`; ryu there (and for NaN and the infinities: `NaN`, `inf`, `-inf`).
    if v.abs() < 1e16 {
        buf.extend_from_slice(zmij::Buffer::new().format(v).as_bytes());
    } else {
        buf.extend_from_slice(ryu::Buffer::new().format(v).as_bytes());
    }
}

/// Memory the system can still give this process without swapping \[bytes\] (Linux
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

/// Format a float so it reads back exactly: the shortest digits that do, as ryu spells them
/// (plain decimals from 1e-5 to below 1e16, exponent form beyond: `1e-7`, `1e16`).
pub fn num(v: f64) -> String {
    let mut buf = Vec::with_capacity(24);
    push_num(&mut buf, v);
    // Both formatters write ASCII only.
    String::from_utf8(buf).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The parallel writer against the csv crate's, byte for byte: rows across several blocks,
    /// numbers of every magnitude and sign, empty cells and words.
    #[test]
    fn plain_csv_is_the_csv_writers_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.csv"), dir.path().join("b.csv"));
        let n = 3 * PLAIN_CHUNK * rayon::current_num_threads().max(1) + 17;
        let value = |i: usize| {
            let x = ((i as f64) * 0.618_033_988_7).fract();
            [-0.0, 1e-7 * x, 1e16, 1.5e17 * x, -x, 1e-300, 123456.0, x * 1e4][i % 8]
        };
        let cells = |i: usize| -> Vec<String> {
            let empty = i % 5 == 0;
            vec![
                i.to_string(),
                num(value(i)),
                if empty { String::new() } else { num(value(i + 3)) },
                if empty { "out_of_fov".into() } else { "ok".into() },
            ]
        };
        write_csv(a.to_str().unwrap(), &["id", "x", "y", "status"], (0..n).map(cells)).unwrap();
        write_plain_csv(b.to_str().unwrap(), &["id", "x", "y", "status"], n, |buf, i| {
            buf.extend_from_slice(cells(i).join(",").as_bytes());
            buf.push(b'\n');
        })
        .unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        let mut buf = Vec::new();
        for i in 0..64 {
            buf.clear();
            push_num(&mut buf, value(i));
            assert_eq!(buf, num(value(i)).into_bytes());
        }
    }

    /// Numbers are ryu's shortest round trip on both sides of the formatters' 1e16 switch, of
    /// every exponent and sign, and the words of NaN and the infinities: each reads back to its
    /// own bits.
    #[test]
    fn numbers_are_ryus_shortest_round_trip() {
        let mut x = 0x2545_f491_4f6c_dd1du64;
        for case in 0..50_000 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let v = match case % 4 {
                0 => f64::from_bits(x >> 1),
                1 => -f64::from_bits(x >> 2),
                2 => ((x >> 11) as f64 / 9.007_199_254_740_992e15) * 10f64.powi((x % 44) as i32 - 22),
                _ => [1e16, -1e16, 9_999_999_999_999_998.0, 1e-5, 9.9e-6, 0.0, -0.0, 5e-324][(x % 8) as usize],
            };
            if !v.is_finite() {
                continue;
            }
            let text = num(v);
            assert_eq!(text, ryu::Buffer::new().format(v), "case {case}");
            assert_eq!(text.parse::<f64>().unwrap().to_bits(), v.to_bits(), "case {case}: {text}");
        }
        assert_eq!([f64::NAN, f64::INFINITY, f64::NEG_INFINITY].map(num), ["NaN", "inf", "-inf"]);
    }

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

    fn blank_line(text: &str) -> bool {
        text.split('\n').rev().skip(1).any(|l| l.trim().is_empty())
    }

    #[test]
    fn plain_rows_are_numbered_by_their_real_line() {
        let t = table("a,b\n1,2\n\n3,4\n");
        assert!(t.f64(1, 0).is_ok());
        let e = t.cell_error(1, 0, "x".into()).to_string();
        assert!(e.contains("row 2 (line 4)"), "{e}");
        let t = table("a,b\r\n1,2\r\n3,x\r\n");
        let e = t.f64(1, 1).unwrap_err().to_string();
        assert!(e.contains("row 2 (line 3)") && e.contains("'x'"), "{e}");
    }

    /// The plain splitter against the `csv` crate on the same text: same header, cells and line
    /// numbers, or both refuse it (blank and whitespace lines, CRLF, spaces, ragged rows, no
    /// final newline, pieces longer than the 1 MiB cut).
    #[test]
    fn plain_splitter_matches_the_csv_crate() {
        use rand::{Rng as _, SeedableRng as _};
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let mut cases = vec![
            "a,b\n1,2\n\n3,4\n".to_string(),
            "a,b\r\n1,2\r\n3,4".to_string(),
            " a , b \n 1 ,2\n".to_string(),
            "a,b\n1,2,3\n".to_string(),
            "a,b\n1\n".to_string(),
            "\n\na,b\n1,2\n".to_string(),
            "a,b\n1,2\n   \n".to_string(),
            "a\n\n\n1\n".to_string(),
            "a,b\n".to_string(),
            "".to_string(),
        ];
        for _ in 0..200 {
            let cols = 1 + (rng.random::<u32>() % 4) as usize;
            let mut t = String::new();
            // Case 0 is longer than three of the splitter's 1 MiB pieces.
            let rows = if cases.len() == 10 { 300_000 } else { rng.random::<u32>() % 20 };
            for r in 0..=rows {
                let n = if rng.random::<u32>() % 40 == 0 { cols + 1 } else { cols };
                let cells: Vec<String> = (0..n)
                    .map(|c| match rng.random::<u32>() % 8 {
                        0 => String::new(),
                        1 => format!(" {r}.{c} "),
                        _ => format!("{}", rng.random::<u32>() % 1000),
                    })
                    .collect();
                t += &cells.join(",");
                t += match rng.random::<u32>() % 12 {
                    0 => "\r\n",
                    1 => "\n\n",
                    _ => "\n",
                };
            }
            cases.push(t);
        }
        assert!(cases.iter().any(|c| c.len() > 3 << 20), "no case spans several pieces");
        for text in cases {
            let plain = parse_csv("t".into(), text.clone());
            let quoted = quoted_rows("t", &text).and_then(|(h, rows)| checked("t".into(), h, rows));
            match (plain, quoted) {
                (Ok(p), Ok(q)) => {
                    assert_eq!(p.header, q.header, "{text:?}");
                    assert_eq!(p.len(), q.len(), "{text:?}");
                    for r in 0..p.len() {
                        for c in 0..p.header.len() {
                            assert_eq!(p.text(r, c), q.text(r, c), "row {r} col {c} of {text:?}");
                        }
                        // The csv crate does not count skipped blank lines, nor lines ended by
                        // CRLF, in its record positions; the splitter does.
                        if !blank_line(&text) && !text.contains('\r') {
                            let (pe, qe) = (p.cell_error(r, 0, String::new()), q.cell_error(r, 0, String::new()));
                            assert_eq!(pe.to_string(), qe.to_string(), "{text:?}");
                        }
                    }
                }
                (Err(_), Err(_)) => {}
                (p, q) => panic!(
                    "{text:?}: plain {:?}, csv crate {:?}",
                    p.err().map(|e| e.to_string()),
                    q.err().map(|e| e.to_string())
                ),
            }
        }
    }

    #[test]
    fn duplicate_ids_are_rejected() {
        let t = table("id,a\n0,1\n0,2\n");
        assert!(t.ids().unwrap_err().to_string().contains("duplicate id 0"));
        // The dense (seen-bits) and sparse (sorted) checks name the same row: the smallest
        // later row of a pair (row 4 repeats id 3 before row 5 repeats id 5).
        for scale in [1u64, 1_000_000_000_007] {
            let ids = [5, 3, 7, 3, 5, 9].map(|i| i * scale);
            let text = ids.iter().fold("id\n".to_string(), |t, i| format!("{t}{i}\n"));
            let e = table(&text).ids().unwrap_err().to_string();
            assert!(e.contains(&format!("duplicate id {}", 3 * scale)) && e.contains("row 4"), "{e}");
        }
    }

    #[test]
    fn one_split_of_a_row_gives_each_cell() {
        let t = table("a,b,c,d\n 1 ,, 3,4\nx,y,z,w \n");
        for r in 0..2 {
            let cols = [3, 0, 2, 1, 0];
            assert_eq!(t.texts(r, cols), cols.map(|c| t.text(r, c)), "row {r}");
        }
    }

    #[test]
    fn write_back_keeps_every_byte_across_its_hand_offs() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("big.bin");
        let mut f = AtomicFile::create(p.to_str().unwrap()).unwrap();
        // Pieces of odd sizes, so the hand-offs fall inside pieces; 2.5 thresholds in all.
        let total = (WRITE_BACK_BYTES * 5 / 2) as usize;
        let data: Vec<u8> = (0..total).map(|i| (i * 7 + i / 251) as u8).collect();
        for piece in data.chunks(1_000_003) {
            f.write_all(piece).unwrap();
        }
        f.commit().unwrap();
        assert!(std::fs::read(&p).unwrap() == data, "bytes differ after write-back");
        // The background syncer starts at the first threshold and is joined by `sync`.
        let mut w = WriteBack::new(File::create(dir.path().join("w.bin")).unwrap());
        w.write_all(&data[..WRITE_BACK_BYTES as usize - 1]).unwrap();
        assert!(w.syncer.is_none());
        w.write_all(&data[..2]).unwrap();
        assert!(w.syncer.is_some(), "no syncer past the threshold");
        w.sync().unwrap();
        assert!(w.syncer.is_none());
        assert_eq!(std::fs::metadata(dir.path().join("w.bin")).unwrap().len(), WRITE_BACK_BYTES + 1);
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

    #[test]
    fn atomic_file_makes_the_folders_it_names_and_names_a_blocked_one() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("runs/a/out.csv");
        write_csv(p.to_str().unwrap(), &["a"], vec![vec!["1".to_string()]]).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "a\n1\n");
        // A file where a folder must be: an error naming the output, nothing made.
        std::fs::write(dir.path().join("plain"), b"x").unwrap();
        let q = dir.path().join("plain/out.csv");
        let err = AtomicFile::create(q.to_str().unwrap()).err().expect("a file is not a folder");
        assert!(err.to_string().contains("plain/out.csv"), "{err}");
    }
}
