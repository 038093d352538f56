//! Single-channel PFM (`Pf`) depth / confidence maps (SPEC §1.1).
//!
//! Header: `Pf\n`, `W H\n`, scale line (negative = little-endian, positive = big-endian),
//! then `H·W` float32 with rows stored bottom-to-top. In memory rows are top-to-bottom.

use std::path::Path;

use crate::error::{Error, Result};
use crate::io::atomic::write_atomic;

/// Split off one header line (up to `\n`) starting at `*pos`.
fn header_line<'a>(path: &Path, bytes: &'a [u8], pos: &mut usize, line: usize, what: &str) -> Result<&'a str> {
    let rest = bytes.get(*pos..).unwrap_or(&[]);
    let limit = rest.len().min(256);
    let end = rest[..limit]
        .iter()
        .position(|&b| b == b'\n')
        .ok_or_else(|| Error::format(path, Some(line), format!("PFM header: missing or over-long {what} line")))?;
    let s =
        std::str::from_utf8(&rest[..end]).map_err(|_| Error::format(path, Some(line), format!("PFM header: {what} line is not text")))?;
    *pos += end + 1;
    Ok(s.trim())
}

/// Read a `Pf` file: `(width, height, data)` with `data` row-major, top row first.
pub fn read_pfm(path: &Path) -> Result<(usize, usize, Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_pfm(&bytes, path)
}

/// Parse PFM bytes; `path` is only used in error messages.
pub fn parse_pfm(bytes: &[u8], path: &Path) -> Result<(usize, usize, Vec<f32>)> {
    let mut pos = 0;
    let magic = header_line(path, bytes, &mut pos, 1, "`Pf`")?;
    match magic {
        "Pf" => {}
        "PF" => {
            return Err(Error::format(path, Some(1), "3-channel PFM (`PF`) is not supported; expected `Pf`"));
        }
        other => {
            let shown: String = other.chars().take(16).collect();
            return Err(Error::format(
                path,
                Some(1),
                format!("not a PFM file: expected `Pf`, found `{shown}`"),
            ));
        }
    }
    let dims = header_line(path, bytes, &mut pos, 2, "`width height`")?;
    let toks: Vec<&str> = dims.split_whitespace().collect();
    let parse_dim = |t: &str, what: &str| -> Result<usize> {
        match t.parse::<usize>() {
            Ok(v) if v > 0 => Ok(v),
            _ => Err(Error::format(path, Some(2), format!("PFM {what} `{t}` is not a positive integer"))),
        }
    };
    if toks.len() != 2 {
        return Err(Error::format(
            path,
            Some(2),
            format!("PFM: expected `width height`, found `{dims}`"),
        ));
    }
    let w = parse_dim(toks[0], "width")?;
    let h = parse_dim(toks[1], "height")?;
    let scale_s = header_line(path, bytes, &mut pos, 3, "scale")?;
    let scale: f64 = scale_s
        .parse()
        .ok()
        .filter(|s: &f64| s.is_finite() && *s != 0.0)
        .ok_or_else(|| Error::format(path, Some(3), format!("PFM scale `{scale_s}` is not a non-zero number")))?;
    let little = scale < 0.0;

    let n = w
        .checked_mul(h)
        .filter(|n| n.checked_mul(4).is_some())
        .ok_or_else(|| Error::format(path, Some(2), format!("PFM size {w}x{h} is too large")))?;
    let payload = &bytes[pos.min(bytes.len())..];
    if payload.len() != n * 4 {
        return Err(Error::format(
            path,
            None,
            format!(
                "PFM {w}x{h} needs {} bytes of float data, file has {} ({})",
                n * 4,
                payload.len(),
                if payload.len() < n * 4 { "truncated" } else { "trailing bytes" }
            ),
        ));
    }
    let mut data = vec![0f32; n];
    for (file_row, chunk) in payload.chunks_exact(w * 4).enumerate() {
        let y = h - 1 - file_row;
        let dst = &mut data[y * w..(y + 1) * w];
        for (d, b) in dst.iter_mut().zip(chunk.chunks_exact(4)) {
            let arr = [b[0], b[1], b[2], b[3]];
            *d = if little { f32::from_le_bytes(arr) } else { f32::from_be_bytes(arr) };
        }
    }
    Ok((w, h, data))
}

/// Encode a `Pf` file (little-endian, rows bottom-to-top) in memory.
pub fn encode_pfm(w: usize, h: usize, data: &[f32]) -> Result<Vec<u8>> {
    if w == 0 || h == 0 || w.checked_mul(h) != Some(data.len()) {
        return Err(Error::Invalid(format!(
            "write_pfm: {w}x{h} image needs {} values, got {}",
            w.saturating_mul(h),
            data.len()
        )));
    }
    let header = format!("Pf\n{w} {h}\n-1.000000\n");
    let mut out = Vec::with_capacity(header.len() + data.len() * 4);
    out.extend_from_slice(header.as_bytes());
    for row in data.chunks_exact(w).rev() {
        for v in row {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(out)
}

/// Write a `Pf` file atomically (`<path>.tmp` then rename).
pub fn write_pfm(path: &Path, w: usize, h: usize, data: &[f32]) -> Result<()> {
    let bytes = encode_pfm(w, h, data).map_err(|e| Error::format(path, None, e.to_string()))?;
    write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("t.pfm")
    }

    #[test]
    fn encode_parse_roundtrip_and_flip() {
        let data: Vec<f32> = (0..6).map(|i| i as f32 * 0.5 - 1.0).collect();
        let bytes = encode_pfm(3, 2, &data).unwrap();
        assert!(bytes.starts_with(b"Pf\n3 2\n-1.000000\n"));
        // first stored row is the bottom row (values 0.5, 1.0, 1.5)
        let first = f32::from_le_bytes(bytes[17..21].try_into().unwrap());
        assert_eq!(first, data[3]);
        let (w, h, back) = parse_pfm(&bytes, p()).unwrap();
        assert_eq!((w, h), (3, 2));
        assert_eq!(back, data);
    }

    #[test]
    fn big_endian() {
        let mut bytes = b"Pf\n2 1\n1.0\n".to_vec();
        bytes.extend_from_slice(&1.5f32.to_be_bytes());
        bytes.extend_from_slice(&(-2.0f32).to_be_bytes());
        let (_, _, d) = parse_pfm(&bytes, p()).unwrap();
        assert_eq!(d, vec![1.5, -2.0]);
    }

    #[test]
    fn malformed() {
        let good = encode_pfm(3, 2, &[0.0; 6]).unwrap();
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (vec![], "`Pf`"),
            (b"P6\n3 2\n255\n".to_vec(), "not a PFM"),
            (b"PF\n3 2\n-1\n".to_vec(), "3-channel"),
            (b"Pf\n3\n-1\n".to_vec(), "width height"),
            (b"Pf\n3 0\n-1\n".to_vec(), "height"),
            (b"Pf\n3 2\nabc\n".to_vec(), "scale"),
            (b"Pf\n3 2\n0\n".to_vec(), "scale"),
            (b"Pf\n99999999999 99999999999\n-1\n".to_vec(), "too large"),
            (good[..good.len() - 1].to_vec(), "truncated"),
            ([good.clone(), vec![0]].concat(), "trailing"),
        ];
        for (bytes, want) in cases {
            let e = parse_pfm(&bytes, p()).expect_err("must fail").to_string();
            println!("{e}");
            assert!(e.contains("t.pfm") && e.contains(want), "{e} (wanted {want})");
        }
        assert!(encode_pfm(3, 3, &[0.0; 6]).is_err());
    }
}
