//! COLMAP's dense array files (`stereo/depth_maps/*.bin`, `stereo/normal_maps/*.bin`),
//! the format of its `mvs::Mat<float>::Read`/`Write` (checked against COLMAP's
//! `src/colmap/mvs/mat.h` and `mat.cc`):
//!
//! ```text
//! {width}&{height}&{channels}&        ASCII decimal header, no spaces or newline
//! f32 little-endian × width·height·channels
//! ```
//!
//! The values are planar: channel by channel, each channel row by row (element
//! `(row, col, channel)` at `channel·width·height + row·width + col`). That is what
//! COLMAP's Python `read_array` undoes with `reshape((width, height, channels), order="F")`
//! — row-major per channel, not column-major.

use std::path::Path;

use crate::error::{Error, Result};

/// A `width × height × channels` array, planar (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapArray {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

impl ColmapArray {
    /// Element at `(row, col, channel)`.
    pub fn get(&self, row: usize, col: usize, channel: usize) -> f32 {
        self.data[channel * self.width * self.height + row * self.width + col]
    }
}

/// The file's bytes for a planar `w × h × c` array.
pub fn encode_array(w: usize, h: usize, c: usize, data: &[f32]) -> Result<Vec<u8>> {
    let n = w.checked_mul(h).and_then(|n| n.checked_mul(c));
    if w == 0 || h == 0 || c == 0 || n != Some(data.len()) {
        return Err(Error::Invalid(format!(
            "a {w}x{h}x{c} array needs {} values, got {}",
            n.map(|n| n.to_string()).unwrap_or("too many".into()),
            data.len()
        )));
    }
    let mut b = format!("{w}&{h}&{c}&").into_bytes();
    b.reserve(4 * data.len());
    for v in data {
        b.extend(v.to_le_bytes());
    }
    Ok(b)
}

/// Writes an array file atomically.
pub fn write_array(path: &Path, w: usize, h: usize, c: usize, data: &[f32]) -> Result<()> {
    let bytes = encode_array(w, h, c, data).map_err(|e| Error::format(path, None, e.to_string()))?;
    crate::io::atomic::write_atomic(path, &bytes)
}

/// Reads an array file.
pub fn read_array(path: &Path) -> Result<ColmapArray> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_array(&bytes, path)
}

/// Parses an array file's bytes; the data must be exactly `width·height·channels` floats.
pub fn parse_array(bytes: &[u8], path: &Path) -> Result<ColmapArray> {
    let bad = |m: String| Error::format(path, None, m);
    let mut dims = [0usize; 3];
    let mut pos = 0;
    for (k, what) in ["width", "height", "channels"].iter().enumerate() {
        let start = pos;
        while pos < bytes.len() && pos - start <= 12 && bytes[pos].is_ascii_digit() {
            pos += 1;
        }
        if pos == start || pos >= bytes.len() || bytes[pos] != b'&' {
            return Err(bad(format!(
                "header: expected the {what} as decimal digits followed by `&` at byte {start}"
            )));
        }
        let v: usize = std::str::from_utf8(&bytes[start..pos])
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(0);
        if v == 0 {
            return Err(bad(format!("header: {what} must be a positive integer")));
        }
        dims[k] = v;
        pos += 1;
    }
    let [w, h, c] = dims;
    let left = bytes.len() - pos;
    let need = w.checked_mul(h).and_then(|n| n.checked_mul(c)).and_then(|n| n.checked_mul(4));
    if need != Some(left) {
        return Err(bad(format!(
            "a {w}x{h}x{c} array needs {} data bytes after the header, the file has {left}",
            need.map(|n| n.to_string()).unwrap_or("too many".into())
        )));
    }
    let data = bytes[pos..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(ColmapArray {
        width: w,
        height: h,
        channels: c,
        data,
    })
}
