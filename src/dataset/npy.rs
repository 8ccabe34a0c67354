//! `.npy` files: the streaming writer of `frames.npy` / `frames_ideal.npy` and the reader.

use crate::io::IoError;
use std::fs::File;
use std::io::{BufWriter, Read, Write};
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
    fn size(self) -> usize {
        match self {
            Dtype::U16 => 2,
            Dtype::F32 => 4,
        }
    }
}

/// The NPY v1.0 header for a C-ordered 2-D array, padded to a multiple of 64 bytes.
pub fn npy_header(dtype: Dtype, rows: usize, cols: usize) -> Vec<u8> {
    let dict = format!("{{'descr': '{}', 'fortran_order': False, 'shape': ({rows}, {cols}), }}", dtype.descr());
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
    out: BufWriter<File>,
    path: PathBuf,
    dtype: Dtype,
    remaining: usize,
}

impl NpyWriter {
    /// Create `path` for `rows × cols` elements of `dtype`.
    pub fn create(path: &Path, dtype: Dtype, rows: usize, cols: usize) -> Result<NpyWriter, IoError> {
        let err = |source| IoError::Io { file: path.display().to_string(), error: source };
        let mut out = BufWriter::new(File::create(path).map_err(err)?);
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
        self.out.flush().map_err(|source| IoError::Io { file: file.clone(), error: source })?;
        self.out.get_ref().sync_all().map_err(|source| IoError::Io { file, error: source })
    }
}

/// A 2-D array read from `.npy`, converted to f32 (uint16 counts are exact in f32).
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub dtype: Dtype,
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f32>,
}

/// Read a C-ordered 2-D uint16 or float32 `.npy`; truncated, foreign or non-npy files are errors.
pub fn read_npy(path: &Path) -> Result<NpyArray, IoError> {
    let file = path.display().to_string();
    let bad = |m: &str| IoError::Csv { file: file.clone(), message: m.to_string() };
    let mut bytes = Vec::new();
    File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|source| IoError::Io { file: file.clone(), error: source })?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("not an .npy file (bad magic)"));
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        _ => return Err(bad("unsupported .npy version")),
    };
    let header = bytes.get(start..start + hlen).ok_or_else(|| bad("truncated .npy header"))?;
    let header = String::from_utf8_lossy(header);
    let dtype = if header.contains("'<u2'") || header.contains("'|u2'") {
        Dtype::U16
    } else if header.contains("'<f4'") {
        Dtype::F32
    } else {
        return Err(bad("unsupported dtype: expected uint16 ('<u2') or float32 ('<f4')"));
    };
    if header.contains("'fortran_order': True") {
        return Err(bad("Fortran-ordered arrays are not supported"));
    }
    let (rows, cols) = parse_shape(&header).ok_or_else(|| bad("expected a 2-D shape [N, pixels]"))?;
    let body = &bytes[start + hlen..];
    let need = rows * cols * dtype.size();
    if body.len() < need {
        return Err(bad(&format!("truncated: {} data bytes, the shape needs {need}", body.len())));
    }
    let body = &body[..need];
    let data = match dtype {
        Dtype::U16 => body.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]]) as f32).collect(),
        Dtype::F32 => body.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
    };
    Ok(NpyArray { dtype, rows, cols, data })
}

fn parse_shape(header: &str) -> Option<(usize, usize)> {
    let s = &header[header.find("'shape':")? + 8..];
    let inner = &s[s.find('(')? + 1..s.find(')')?];
    let dims: Vec<usize> =
        inner.split(',').map(str::trim).filter(|t| !t.is_empty()).map(|t| t.parse().ok()).collect::<Option<_>>()?;
    match dims[..] {
        [r, c] => Some((r, c)),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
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
}
