//! `.npy` files: the streaming writer of `frames.npy` / `frames_ideal.npy` and the reader.

use crate::io::IoError;
use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// Element types of the `.npy` files suncal reads and writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    U16,
    F32,
}

impl Dtype {
    fn descr(self) -> &'static str {
        match self {
            Dtype::U16 => "<u2",
            Dtype::F32 => "<f4",
        }
    }
}

/// The NPY v1.0 header for a C-ordered 2-D array, padded to a multiple of 64 bytes.
pub fn npy_header(dtype: Dtype, rows: usize, cols: usize) -> Vec<u8> {
    let dict = format!("{{'descr': '{}', 'fortran_order': False, 'shape': ({rows}, {cols}), }}", dtype.descr());
    header_from_dict(&dict)
}

/// Magic, version 1.0, length and the header dictionary padded with spaces to a 64-byte boundary.
fn header_from_dict(dict: &str) -> Vec<u8> {
    let unpadded = 10 + dict.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    let mut h = b"\x93NUMPY\x01\x00".to_vec();
    h.extend_from_slice(&((dict.len() + pad + 1) as u16).to_le_bytes());
    h.extend_from_slice(dict.as_bytes());
    h.extend(std::iter::repeat_n(b' ', pad));
    h.push(b'\n');
    h
}

/// A streaming `.npy` writer: header first (the shape is known), then rows in chunks.
pub struct NpyWriter {
    out: crate::io::WriteBack,
    path: PathBuf,
    dtype: Dtype,
    remaining: usize,
}

impl NpyWriter {
    /// Create `path` for `rows × cols` elements of `dtype`.
    pub fn create(path: &Path, dtype: Dtype, rows: usize, cols: usize) -> Result<NpyWriter, IoError> {
        let err = |source| IoError::Io { file: path.display().to_string(), error: source };
        let mut out = crate::io::WriteBack::new(File::create(path).map_err(err)?);
        out.write_all(&npy_header(dtype, rows, cols)).map_err(err)?;
        Ok(NpyWriter { out, path: path.to_path_buf(), dtype, remaining: rows * cols })
    }

    fn put(&mut self, bytes: &[u8], n: usize) -> Result<(), IoError> {
        if n > self.remaining {
            let msg = format!("more elements than the header's shape ({} too many)", n - self.remaining);
            return Err(IoError::Csv { file: self.path.display().to_string(), message: msg });
        }
        self.remaining -= n;
        self.out.write_all(bytes).map_err(|source| IoError::Io { file: self.path.display().to_string(), error: source })
    }

    /// Append uint16 elements.
    pub fn write_u16(&mut self, v: &[u16]) -> Result<(), IoError> {
        assert_eq!(self.dtype, Dtype::U16);
        self.put(bytemuck::cast_slice(v), v.len())
    }

    /// Append float32 elements.
    pub fn write_f32(&mut self, v: &[f32]) -> Result<(), IoError> {
        assert_eq!(self.dtype, Dtype::F32);
        self.put(bytemuck::cast_slice(v), v.len())
    }

    /// Flush; fails if fewer elements than the shape were written.
    pub fn finish(mut self) -> Result<(), IoError> {
        let file = self.path.display().to_string();
        if self.remaining != 0 {
            return Err(IoError::Csv {
                file,
                message: format!("{} elements short of the header's shape", self.remaining),
            });
        }
        self.out.sync().map_err(|source| IoError::Io { file, error: source })
    }
}

/// A 2-D array read from `.npy`, converted to f32 (integer counts up to 2^24 are exact in f32).
/// `dtype` says what the file held: [`Dtype::U16`] for any integer type (integer counts: the
/// estimators add quantisation noise), [`Dtype::F32`] for any float type.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub dtype: Dtype,
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f32>,
}

/// Largest integer every value up to which f32 holds exactly.
const F32_EXACT: f64 = 16_777_216.0;

/// Read a 2-D (or 1-D: one frame) `.npy` of any integer, boolean or float dtype, in either byte
/// order and in C or Fortran order (returned row-major); truncated, foreign or non-npy files and
/// values that do not fit f32 (integers beyond 2^24, floats beyond f32's range) are errors that
/// name the file and, for a value, its row and column.
pub fn read_npy(path: &Path) -> Result<NpyArray, IoError> {
    open_npy(path, false)?.read_all()
}

/// The frames of an `.npy`, either streamed from the file (little-endian uint16 / float32 in
/// C order, when asked) or read whole (every other layout, and whenever streaming is not asked).
pub enum FrameSource {
    Stream(NpyStream),
    Whole(NpyArray, usize),
}

/// A C-order uint16 / float32 `.npy` body read a block of rows at a time.
pub struct NpyStream {
    f: File,
    kind: Fast,
    file: String,
    pub rows: usize,
    pub cols: usize,
    next: usize,
    /// The raw bytes of the chunk being converted (kept: a fresh one per block would be fresh pages).
    raw: Vec<u8>,
}

impl FrameSource {
    /// Frames and pixels per frame.
    pub fn shape(&self) -> (usize, usize) {
        match self {
            FrameSource::Stream(s) => (s.rows, s.cols),
            FrameSource::Whole(a, _) => (a.rows, a.cols),
        }
    }

    /// The element type of the file (integer or float frames).
    pub fn dtype(&self) -> Dtype {
        match self {
            FrameSource::Stream(s) => s.kind.dtype(),
            FrameSource::Whole(a, _) => a.dtype,
        }
    }

    /// The next up to `max_rows` frames, row-major; `None` after the last.
    pub fn next_rows(&mut self, max_rows: usize) -> Result<Option<Vec<f32>>, IoError> {
        let mut v = Vec::new();
        Ok(self.next_rows_into(max_rows, &mut v)?.then_some(v))
    }

    /// [`FrameSource::next_rows`] into `out` (cleared; its allocation reused, so a streamed run
    /// that hands its blocks back touches no fresh pages); `false` after the last.
    pub fn next_rows_into(&mut self, max_rows: usize, out: &mut Vec<f32>) -> Result<bool, IoError> {
        out.clear();
        match self {
            FrameSource::Stream(s) => {
                let n = max_rows.min(s.rows - s.next);
                if n == 0 {
                    return Ok(false);
                }
                read_fast(&mut s.f, s.kind, n * s.cols, out, &mut s.raw)
                    .map_err(|error| IoError::Io { file: s.file.clone(), error })?;
                s.next += n;
                Ok(true)
            }
            FrameSource::Whole(a, next) => {
                let n = max_rows.min(a.rows - *next);
                if n == 0 {
                    return Ok(false);
                }
                out.extend_from_slice(&a.data[*next * a.cols..(*next + n) * a.cols]);
                *next += n;
                Ok(true)
            }
        }
    }

    /// Every remaining frame at once.
    pub fn read_all(self) -> Result<NpyArray, IoError> {
        match self {
            FrameSource::Whole(a, 0) => Ok(a),
            mut other => {
                let (rows, cols, dtype) = (other.shape().0, other.shape().1, other.dtype());
                let data = other.next_rows(usize::MAX)?.unwrap_or_default();
                Ok(NpyArray { dtype, rows, cols, data })
            }
        }
    }
}

/// Open an `.npy` of frames with every check of [`read_npy`]; `stream` keeps the common layouts
/// on disk (memory flat in the number of frames), else the whole array is read now.
pub fn open_npy(path: &Path, stream: bool) -> Result<FrameSource, IoError> {
    let file = path.display().to_string();
    let bad = |m: &str| IoError::Csv { file: file.clone(), message: m.to_string() };
    let len = std::fs::metadata(path).map_err(|source| IoError::Io { file: file.clone(), error: source })?.len();
    if let Some(a) = crate::io::available_memory().filter(|&a| len > a && !stream) {
        return Err(bad(&format!(
            "its {} do not fit in the {} of memory available: split the dataset (render --sun pieces with --first-id)",
            crate::io::gigabytes(len),
            crate::io::gigabytes(a)
        )));
    }
    // The magic, version and header first; the body is streamed into f32 for the common
    // little-endian uint16 / float32 C-order files, read whole for every other layout.
    let io = |source| IoError::Io { file: file.clone(), error: source };
    let mut f = File::open(path).map_err(io)?;
    let mut bytes = vec![0u8; (len as usize).min(12)];
    f.read_exact(&mut bytes).map_err(io)?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("not an .npy file (bad magic)"));
    }
    let (hlen, start): (usize, usize) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        _ => return Err(bad("unsupported .npy version")),
    };
    let head_end = start.saturating_add(hlen);
    if (head_end as u64) > len {
        return Err(bad("truncated .npy header"));
    }
    bytes.resize(head_end.max(bytes.len()), 0);
    let have = 12.min(len as usize);
    if head_end > have {
        f.read_exact(&mut bytes[have..head_end]).map_err(io)?;
    }
    let header = &bytes[start..head_end];
    let header = String::from_utf8_lossy(header);
    // The shape is checked here, before any size is computed from it: a shape whose product
    // wraps must be an error, not an allocation.
    let (rows, cols) = parse_shape(&header).ok_or_else(|| bad("expected a 2-D shape [N, pixels]"))?;
    if rows.checked_mul(cols).is_none() {
        return Err(bad(&format!("shape ({rows}, {cols}) is too large for memory")));
    }
    let fortran = header.contains("'fortran_order': True");
    let parsed = npyz::NpyHeader::from_reader(&bytes[..head_end]).map_err(|e| {
        // npyz reports a parse error over several lines (with a caret); one line is the rule.
        let msg = e.to_string().split_whitespace().collect::<Vec<_>>().join(" ");
        bad(&format!("bad .npy header: {msg}"))
    })?;
    let npyz::DType::Plain(ts) = parsed.dtype() else {
        return Err(bad("structured or nested dtype: expected a plain numeric array"));
    };
    let item = ts.num_bytes().unwrap_or(0);
    let need = rows.checked_mul(cols).and_then(|n| n.checked_mul(item.max(1)));
    let Some(need) = need else {
        return Err(bad(&format!("shape ({rows}, {cols}) is too large for memory")));
    };
    let body = (len - head_end as u64) as usize;
    if body < need {
        return Err(bad(&format!("truncated: {body} data bytes, the shape needs {need}")));
    }
    if let (true, Some(kind)) = (stream, Fast::of(&ts).filter(|_| !fortran)) {
        return Ok(FrameSource::Stream(NpyStream { f, kind, file, rows, cols, next: 0, raw: Vec::new() }));
    }
    let frames_bytes = (rows * cols) as u64 * 4;
    if let Some(a) = crate::io::available_memory().filter(|&a| frames_bytes > a) {
        return Err(bad(&format!(
            "{rows} frames of {cols} pixels need {} as f32 beyond the {} of memory available: split the dataset",
            crate::io::gigabytes(frames_bytes),
            crate::io::gigabytes(a)
        )));
    }
    if let Some(kind) = Fast::of(&ts).filter(|_| !fortran) {
        let mut data = Vec::new();
        read_fast(&mut f, kind, rows * cols, &mut data, &mut Vec::new()).map_err(io)?;
        return Ok(FrameSource::Whole(NpyArray { dtype: kind.dtype(), rows, cols, data }, 0));
    }
    bytes.truncate(head_end);
    f.read_to_end(&mut bytes).map_err(io)?;
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| {
        let msg = e.to_string().split_whitespace().collect::<Vec<_>>().join(" ");
        bad(&format!("bad .npy header: {msg}"))
    })?;
    let mut data = vec![0.0f32; rows * cols];
    let integer = read_values(npy, &ts, &mut data, (rows, cols, fortran)).map_err(|m| bad(&m))?;
    let dtype = if integer { Dtype::U16 } else { Dtype::F32 };
    Ok(FrameSource::Whole(NpyArray { dtype, rows, cols, data }, 0))
}

/// The layouts `render` writes, read without a whole-file buffer: little-endian uint16 and
/// float32 in C order.
#[derive(Debug, Clone, Copy)]
enum Fast {
    U16,
    F32,
}

impl Fast {
    fn of(ts: &npyz::TypeStr) -> Option<Fast> {
        use npyz::{Endianness as E, TypeChar as T};
        let little = matches!(ts.endianness(), E::Little) || (cfg!(target_endian = "little") && ts.size_field() == 1);
        match (ts.type_char(), ts.size_field(), little && cfg!(target_endian = "little")) {
            (T::Uint, 2, true) => Some(Fast::U16),
            (T::Float, 4, true) => Some(Fast::F32),
            _ => None,
        }
    }

    fn dtype(self) -> Dtype {
        match self {
            Fast::U16 => Dtype::U16,
            Fast::F32 => Dtype::F32,
        }
    }
}

/// Bytes read and converted per step of [`read_fast`]: small enough that the kernel's copy is
/// still in the first-level cache when it is converted.
const FAST_CHUNK: usize = 1 << 15;

/// `n` values of a [`Fast`] layout from `f` (positioned at the body) appended to `data` as f32,
/// a chunk at a time through `raw` (a float32 file's values are f32 already and always fit).
fn read_fast(f: &mut File, kind: Fast, n: usize, data: &mut Vec<f32>, raw: &mut Vec<u8>) -> std::io::Result<()> {
    let item = match kind {
        Fast::U16 => 2,
        Fast::F32 => 4,
    };
    data.reserve(n);
    raw.resize(FAST_CHUNK, 0);
    let buf = raw;
    let mut left = n * item;
    while left > 0 {
        let take = left.min(FAST_CHUNK);
        f.read_exact(&mut buf[..take])?;
        match kind {
            Fast::U16 => data.extend(buf[..take].chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]]) as f32)),
            Fast::F32 => data.extend(buf[..take].chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))),
        }
        left -= take;
    }
    Ok(())
}

/// Read every element into `data` (row-major `rows × cols`), converting to f32 with a check
/// that the value fits; returns whether the dtype is an integer one.
fn read_values(
    npy: npyz::NpyFile<&[u8]>,
    ts: &npyz::TypeStr,
    data: &mut [f32],
    (rows, cols, fortran): (usize, usize, bool),
) -> Result<bool, String> {
    use npyz::TypeChar as T;
    let place =
        |k: usize| if fortran { (k % rows.max(1), k / rows.max(1)) } else { (k / cols.max(1), k % cols.max(1)) };
    let mut fill = |integer: bool, values: &mut dyn Iterator<Item = std::io::Result<f64>>| -> Result<bool, String> {
        for (k, v) in values.enumerate().take(rows * cols) {
            let v = v.map_err(|e| format!("cannot read the data: {e}"))?;
            let (r, c) = place(k);
            let fits = if integer { v.abs() <= F32_EXACT } else { !v.is_finite() || v.abs() <= f32::MAX as f64 };
            if !fits {
                let what = if integer { "is not exact in float32 (beyond 2^24)" } else { "is beyond float32's range" };
                return Err(format!("row {r}, column {c}: value {v} {what}"));
            }
            data[r * cols + c] = v as f32;
        }
        Ok(integer)
    };
    fn each<'a, X: npyz::Deserialize + 'a>(
        npy: npyz::NpyFile<&'a [u8]>,
        f: impl Fn(X) -> f64 + 'a,
    ) -> Result<Box<dyn Iterator<Item = std::io::Result<f64>> + 'a>, String> {
        let r = npy.data::<X>().map_err(|e| format!("cannot read the data: {e}"))?;
        Ok(Box::new(r.map(move |x| x.map(&f))))
    }
    match (ts.type_char(), ts.size_field()) {
        (T::Uint, 1) => fill(true, &mut each::<u8>(npy, f64::from)?),
        (T::Uint, 2) => fill(true, &mut each::<u16>(npy, f64::from)?),
        (T::Uint, 4) => fill(true, &mut each::<u32>(npy, f64::from)?),
        (T::Uint, 8) => fill(true, &mut each::<u64>(npy, |x| x as f64)?),
        (T::Int, 1) => fill(true, &mut each::<i8>(npy, f64::from)?),
        (T::Int, 2) => fill(true, &mut each::<i16>(npy, f64::from)?),
        (T::Int, 4) => fill(true, &mut each::<i32>(npy, f64::from)?),
        (T::Int, 8) => fill(true, &mut each::<i64>(npy, |x| x as f64)?),
        (T::Bool, 1) => fill(true, &mut each::<bool>(npy, |x| if x { 1.0 } else { 0.0 })?),
        (T::Float, 4) => fill(false, &mut each::<f32>(npy, f64::from)?),
        (T::Float, 8) => fill(false, &mut each::<f64>(npy, |x| x)?),
        _ => Err(format!("unsupported dtype '{ts}': expected an integer, boolean or float32/float64 array")),
    }
}

fn parse_shape(header: &str) -> Option<(usize, usize)> {
    let s = &header[header.find("'shape':")? + 8..];
    // The tuple right after the key: '(' first, then the first ')' after it (a garbled header
    // may hold a ')' before its '(').
    let open = s.find('(')? + 1;
    let inner = &s[open..open + s[open..].find(')')?];
    let dims: Vec<usize> =
        inner.split(',').map(str::trim).filter(|t| !t.is_empty()).map(|t| t.parse().ok()).collect::<Option<_>>()?;
    match dims[..] {
        [r, c] => Some((r, c)),
        [n] => Some((1, n)),
        _ => None,
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn streamed_rows_equal_the_whole_read() {
        // A C-order uint16 file streams; a Fortran-order one is read whole and handed out in the
        // same blocks; both equal read_npy's array, block after block.
        let dir = tempfile::tempdir().unwrap();
        let (rows, cols) = (23usize, 5usize);
        let vals: Vec<u16> = (0..rows * cols).map(|k| (k * 37 % 4001) as u16).collect();
        for (name, fortran) in [("c.npy", false), ("f.npy", true)] {
            let p = dir.path().join(name);
            let data: Vec<u16> = if fortran {
                (0..rows * cols).map(|k| vals[(k % rows) * cols + k / rows]).collect()
            } else {
                vals.clone()
            };
            let order = if fortran { "True" } else { "False" };
            let mut dict = format!("{{'descr': '<u2', 'fortran_order': {order}, 'shape': ({rows}, {cols}), }}");
            while (10 + dict.len() + 1) % 64 != 0 {
                dict.push(' ');
            }
            dict.push('\n');
            let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
            bytes.extend((dict.len() as u16).to_le_bytes());
            bytes.extend(dict.as_bytes());
            bytes.extend(data.iter().flat_map(|v| v.to_le_bytes()));
            std::fs::write(&p, bytes).unwrap();
            let whole = read_npy(&p).unwrap();
            let mut src = open_npy(&p, true).unwrap();
            assert_eq!(matches!(src, FrameSource::Stream(_)), !fortran, "{name}");
            assert_eq!((src.shape(), src.dtype()), ((rows, cols), Dtype::U16));
            let mut got = Vec::new();
            while let Some(b) = src.next_rows(4).unwrap() {
                assert!(b.len() <= 4 * cols && b.len() % cols == 0);
                got.extend(b);
            }
            assert_eq!(got, whole.data, "{name}");
        }
    }

    use super::*;

    #[test]
    fn header_is_aligned_and_parses_back() {
        for (r, c) in [(0, 256), (3, 256), (1_000_000, 256)] {
            let h = npy_header(Dtype::U16, r, c);
            assert_eq!(h.len() % 64, 0);
            assert_eq!(*h.last().unwrap(), b'\n');
            let text = String::from_utf8_lossy(&h[10..]);
            assert_eq!(parse_shape(&text), Some((r, c)));
        }
    }

    #[test]
    fn round_trip_and_truncation() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        let mut w = NpyWriter::create(&p, Dtype::U16, 2, 3).unwrap();
        w.write_u16(&[1, 2, 3]).unwrap();
        w.write_u16(&[4, 5, 65535]).unwrap();
        w.finish().unwrap();
        let a = read_npy(&p).unwrap();
        assert_eq!((a.rows, a.cols, a.data), (2, 3, vec![1.0, 2.0, 3.0, 4.0, 5.0, 65535.0]));
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 1]).unwrap();
        assert!(read_npy(&p).unwrap_err().to_string().contains("truncated"));
        std::fs::write(&p, b"id,s0x\n").unwrap();
        assert!(read_npy(&p).unwrap_err().to_string().contains("not an .npy"));
        let mut w = NpyWriter::create(&p, Dtype::F32, 2, 2).unwrap();
        w.write_f32(&[1.0, 2.0]).unwrap();
        assert!(w.finish().is_err(), "a short array must not pass as complete");
    }

    /// An `.npy` file with an arbitrary header dictionary and body, as numpy writes it.
    fn npy_file(dict: &str, body: &[u8]) -> Vec<u8> {
        let mut h = header_from_dict(dict);
        h.extend_from_slice(body);
        h
    }

    fn read_bytes(bytes: &[u8]) -> Result<NpyArray, IoError> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        std::fs::write(&p, bytes).unwrap();
        read_npy(&p)
    }

    #[test]
    fn every_numeric_dtype_byte_order_and_layout_reads_the_same_matrix() {
        // The matrix [[1, 2, 3], [4, 5, 6]] as numpy would store it.
        let want = vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0];
        let c_order = [1u64, 2, 3, 4, 5, 6];
        let f_order = [1u64, 4, 2, 5, 3, 6];
        type Encode = Box<dyn Fn(u64) -> Vec<u8>>;
        let cases: Vec<(&str, Encode, bool)> = vec![
            ("|u1", Box::new(|v| vec![v as u8]), true),
            ("<u2", Box::new(|v| (v as u16).to_le_bytes().to_vec()), true),
            (">u2", Box::new(|v| (v as u16).to_be_bytes().to_vec()), true),
            ("<i4", Box::new(|v| (v as i32).to_le_bytes().to_vec()), true),
            (">i8", Box::new(|v| (v as i64).to_be_bytes().to_vec()), true),
            ("<u8", Box::new(|v| v.to_le_bytes().to_vec()), true),
            ("<f4", Box::new(|v| (v as f32).to_le_bytes().to_vec()), false),
            (">f4", Box::new(|v| (v as f32).to_be_bytes().to_vec()), false),
            ("<f8", Box::new(|v| (v as f64).to_le_bytes().to_vec()), false),
            (">f8", Box::new(|v| (v as f64).to_be_bytes().to_vec()), false),
        ];
        for (descr, enc, integer) in &cases {
            for (fortran, order) in [(false, &c_order), (true, &f_order)] {
                let body: Vec<u8> = order.iter().flat_map(|&v| enc(v)).collect();
                let f = if fortran { "True" } else { "False" };
                let dict = format!("{{'descr': '{descr}', 'fortran_order': {f}, 'shape': (2, 3), }}");
                let a = read_bytes(&npy_file(&dict, &body)).unwrap_or_else(|e| panic!("{descr} {f}: {e}"));
                assert_eq!((a.rows, a.cols), (2, 3), "{descr}");
                assert_eq!(a.data, want, "{descr} fortran={f}");
                assert_eq!(a.dtype == Dtype::U16, *integer, "{descr}");
            }
        }
    }

    #[test]
    fn values_that_do_not_fit_float32_are_named() {
        let body: Vec<u8> = [1u32, 20_000_000].iter().flat_map(|v| v.to_le_bytes()).collect();
        let e = read_bytes(&npy_file("{'descr': '<u4', 'fortran_order': False, 'shape': (1, 2), }", &body));
        let e = e.unwrap_err().to_string();
        assert!(e.contains("row 0, column 1") && e.contains("2^24"), "{e}");
        let body: Vec<u8> = [1.0f64, 1e300].iter().flat_map(|v| v.to_le_bytes()).collect();
        let e = read_bytes(&npy_file("{'descr': '<f8', 'fortran_order': False, 'shape': (2, 1), }", &body));
        assert!(e.unwrap_err().to_string().contains("row 1, column 0"));
    }

    #[test]
    fn hostile_headers_are_errors_not_allocations() {
        let wraps = "{'descr': '<u2', 'fortran_order': False, 'shape': (9223372036854775807, 4), }";
        assert!(read_bytes(&npy_file(wraps, &[0; 16])).unwrap_err().to_string().contains("too large"));
        let huge = "{'descr': '<u2', 'fortran_order': False, 'shape': (1000000000, 256), }";
        assert!(read_bytes(&npy_file(huge, &[0; 16])).unwrap_err().to_string().contains("truncated"));
        let three_d = "{'descr': '<u2', 'fortran_order': False, 'shape': (1, 2, 3), }";
        assert!(read_bytes(&npy_file(three_d, &[0; 12])).unwrap_err().to_string().contains("2-D"));
        // Found by tests/fuzz.rs: a ')' before the shape's '(' once sliced backwards.
        let garbled = "{'descr': '<u2', 'fortran_order': False, 'shape': \u{1}2, 4), }  hape': (2, 4), }";
        assert!(read_bytes(&npy_file(garbled, &[0; 16])).is_err());
        let text = "{'descr': '<U3', 'fortran_order': False, 'shape': (1, 1), }";
        assert!(read_bytes(&npy_file(text, &[0; 12])).unwrap_err().to_string().contains("unsupported dtype"));
    }
}
