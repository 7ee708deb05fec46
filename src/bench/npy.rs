//! Writing NumPy `.npy` arrays (format version 1.0) and reading raw
//! little-endian arrays back, for the peer baseline.
//!
//! Why `.npy`: `numpy.load` maps it without any parsing code on the
//! Python side, so the baseline script stays what a user would write. The
//! format is a magic string, a version, a Python-literal header padded so
//! the data starts on a 64-byte boundary, then the C-order data
//! (<https://numpy.org/doc/stable/reference/generated/numpy.lib.format.html>).

use super::{BenchError, io_err};
use std::io::Write;
use std::path::Path;

/// The header of a C-order little-endian array of `descr` (e.g. `<f4`).
pub fn npy_header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims = match shape {
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {dims}, }}");
    // magic (6) + version (2) + length (2) + dict + '\n' ≡ 0 mod 64.
    let unpadded = 10 + dict.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    dict.push_str(&" ".repeat(pad));
    dict.push('\n');
    let mut out = Vec::with_capacity(10 + dict.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out
}

/// Write `data` (`shape` in C order) as a `<f4` array.
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), BenchError> {
    let n: usize = shape.iter().product();
    if n != data.len() {
        return Err(BenchError::Other {
            what: path.display().to_string(),
            message: format!("{} values for shape {shape:?}", data.len()),
        });
    }
    let f = std::fs::File::create(path).map_err(io_err(path))?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
    w.write_all(&npy_header("<f4", shape))
        .and_then(|_| w.write_all(bytemuck::cast_slice(data)))
        .and_then(|_| w.flush())
        .map_err(io_err(path))
}

/// Read a raw little-endian f32 file.
pub fn read_raw_f32(path: &Path) -> Result<Vec<f32>, BenchError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    if bytes.len() % 4 != 0 {
        return Err(BenchError::Other {
            what: path.display().to_string(),
            message: format!("{} bytes is not a whole number of f32", bytes.len()),
        });
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// Read a raw little-endian u32 file.
pub fn read_raw_u32(path: &Path) -> Result<Vec<u32>, BenchError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    if bytes.len() % 4 != 0 {
        return Err(BenchError::Other {
            what: path.display().to_string(),
            message: format!("{} bytes is not a whole number of u32", bytes.len()),
        });
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_is_aligned_and_parsable() {
        for shape in [&[3usize][..], &[80, 128, 128, 1], &[1, 1]] {
            let h = npy_header("<f4", shape);
            assert_eq!(h.len() % 64, 0, "{shape:?}");
            assert_eq!(&h[..8], b"\x93NUMPY\x01\x00");
            let len = u16::from_le_bytes([h[8], h[9]]) as usize;
            assert_eq!(len + 10, h.len());
            let text = std::str::from_utf8(&h[10..]).unwrap();
            assert!(text.ends_with('\n'));
            assert!(text.contains("'fortran_order': False"), "{text}");
        }
        assert!(String::from_utf8_lossy(&npy_header("<f4", &[3])).contains("'shape': (3,)"));
    }
}
