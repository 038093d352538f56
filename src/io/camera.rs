//! MVSNet-style `cam.txt` files (SPEC §1.1).
//!
//! ```text
//! extrinsic
//! e00 e01 e02 e03        world -> camera, row-major 4x4
//! e10 e11 e12 e13
//! e20 e21 e22 e23
//! 0 0 0 1
//!
//! intrinsic
//! fx s cx                row-major 3x3
//! 0 fy cy
//! 0 0 1
//!
//! DEPTH_MIN DEPTH_MAX [anything else]
//! ```
//!
//! The parser skips blank lines (so extra or missing blank separators are fine) and
//! trailing whitespace; every error carries the 1-based line it refers to.

use std::path::Path;

use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// World-to-camera transform, row-major: `X_cam = E · [X_world; 1]`.
    pub extrinsic: [[f32; 4]; 4],
    /// Pinhole intrinsics, row-major.
    pub intrinsic: [[f32; 3]; 3],
    pub depth_min: f32,
    pub depth_max: f32,
}

impl Camera {
    /// The depth range of a camera whose range is not known yet (`0, 0`).
    pub const NO_RANGE: (f32, f32) = (0.0, 0.0);

    /// Whether the camera carries a usable depth range (`0 < depth_min < depth_max`).
    pub fn has_depth_range(&self) -> bool {
        self.depth_min > 0.0 && self.depth_min < self.depth_max
    }

    /// Camera centre in world coordinates, `-Rᵀ t` (f64).
    pub fn center(&self) -> [f64; 3] {
        let e = self.extrinsic.map(|row| row.map(|v| v as f64));
        let r = [0, 1, 2].map(|i| [e[i][0], e[i][1], e[i][2]]);
        crate::io::colmap::views::camera_center(&r, &[e[0][3], e[1][3], e[2][3]])
    }

    /// The same camera for an image resized by `sx` horizontally and `sy` vertically:
    /// row 0 of K is multiplied by `sx`, row 1 by `sy` (float32 arithmetic, as numpy does
    /// for a float32 array times a Python float).
    pub fn scaled(&self, sx: f32, sy: f32) -> Camera {
        let mut c = *self;
        for v in c.intrinsic[0].iter_mut() {
            *v *= sx;
        }
        for v in c.intrinsic[1].iter_mut() {
            *v *= sy;
        }
        c
    }
}

/// Read and validate a `cam.txt` file.
pub fn read_cam_file(path: &Path) -> Result<Camera> {
    let text = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let text = String::from_utf8(text).map_err(|e| Error::format(path, None, format!("not UTF-8 text: {e}")))?;
    parse_cam_str(&text, path)
}

/// Non-blank lines with their 1-based numbers.
struct Lines<'a> {
    inner: std::iter::Enumerate<std::str::Lines<'a>>,
    last_line: usize,
}

impl<'a> Lines<'a> {
    fn new(text: &'a str) -> Self {
        Lines {
            inner: text.lines().enumerate(),
            last_line: 0,
        }
    }
    /// Whether a non-blank line is left.
    fn any_left(&self) -> bool {
        self.inner.clone().any(|(_, l)| !l.trim().is_empty())
    }
    /// Next non-blank line (1-based number, trimmed text), or an error saying what was expected.
    fn next_nonblank(&mut self, path: &Path, expected: &str) -> Result<(usize, &'a str)> {
        for (i, line) in self.inner.by_ref() {
            self.last_line = i + 1;
            let t = line.trim();
            if !t.is_empty() {
                return Ok((i + 1, t));
            }
        }
        Err(Error::format(
            path,
            Some(self.last_line + 1),
            format!("unexpected end of file: expected {expected}"),
        ))
    }
}

fn parse_number(path: &Path, line: usize, tok: &str, what: &str) -> Result<f32> {
    // Parse in f64 and round once to f32, as numpy's float32 text parsing does.
    let v: f64 = tok
        .parse()
        .map_err(|_| Error::format(path, Some(line), format!("{what}: `{tok}` is not a number")))?;
    let v32 = v as f32;
    if !v.is_finite() || !v32.is_finite() {
        return Err(Error::format(path, Some(line), format!("{what}: `{tok}` is not a finite number")));
    }
    Ok(v32)
}

fn parse_row<const N: usize>(path: &Path, line: usize, text: &str, what: &str) -> Result<[f32; N]> {
    let toks: Vec<&str> = text.split_whitespace().collect();
    if toks.len() != N {
        return Err(Error::format(
            path,
            Some(line),
            format!("{what}: expected {N} numbers, found {} tokens", toks.len()),
        ));
    }
    let mut row = [0f32; N];
    for (slot, tok) in row.iter_mut().zip(toks) {
        *slot = parse_number(path, line, tok, what)?;
    }
    Ok(row)
}

fn expect_keyword(path: &Path, lines: &mut Lines<'_>, word: &str) -> Result<()> {
    let (ln, t) = lines.next_nonblank(path, &format!("the word `{word}`"))?;
    if !t.eq_ignore_ascii_case(word) {
        let shown: String = t.chars().take(40).collect();
        return Err(Error::format(
            path,
            Some(ln),
            format!("expected the word `{word}`, found `{shown}`"),
        ));
    }
    Ok(())
}

/// Parse the text of a `cam.txt`; `path` is only used in error messages.
pub fn parse_cam_str(text: &str, path: &Path) -> Result<Camera> {
    parse_cam(text, path, false)
}

/// Read a `cam.txt` whose depth-range line may be missing (posed images without a
/// sparse model): the camera then has [`Camera::NO_RANGE`], to be derived
/// ([`crate::io::posed`]).
pub fn read_cam_file_posed(path: &Path) -> Result<Camera> {
    let text = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let text = String::from_utf8(text).map_err(|e| Error::format(path, None, format!("not UTF-8 text: {e}")))?;
    parse_cam(&text, path, true)
}

fn parse_cam(text: &str, path: &Path, range_optional: bool) -> Result<Camera> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = Lines::new(text);
    let extrinsic = parse_extrinsic(path, &mut lines)?;
    let intrinsic = parse_intrinsic(path, &mut lines)?;
    if range_optional && !lines.any_left() {
        return Ok(Camera {
            extrinsic,
            intrinsic,
            depth_min: 0.0,
            depth_max: 0.0,
        });
    }
    let (depth_min, depth_max) = parse_depth_range(path, &mut lines)?;
    Ok(Camera {
        extrinsic,
        intrinsic,
        depth_min,
        depth_max,
    })
}

/// The keyword `name` and the `N` rows of an `N`x`N` matrix after it, with the line
/// number of each row.
fn parse_matrix<const N: usize>(path: &Path, lines: &mut Lines<'_>, name: &str) -> Result<([[f32; N]; N], [usize; N])> {
    expect_keyword(path, lines, name)?;
    let mut m = [[0f32; N]; N];
    let mut row_lines = [0usize; N];
    for (r, row) in m.iter_mut().enumerate() {
        let what = format!("{name} row {}", r + 1);
        let (ln, t) = lines.next_nonblank(path, &what)?;
        *row = parse_row::<N>(path, ln, t, &what)?;
        row_lines[r] = ln;
    }
    Ok((m, row_lines))
}

/// The `extrinsic` block: a 4x4 world-to-camera matrix whose bottom row is `0 0 0 1`.
fn parse_extrinsic(path: &Path, lines: &mut Lines<'_>) -> Result<[[f32; 4]; 4]> {
    let (extrinsic, row_lines) = parse_matrix::<4>(path, lines, "extrinsic")?;
    let bottom = extrinsic[3];
    let want = [0.0, 0.0, 0.0, 1.0];
    if bottom.iter().zip(want).any(|(a, b)| (a - b).abs() > 1e-6) {
        return Err(Error::format(
            path,
            Some(row_lines[3]),
            format!("extrinsic bottom row must be `0 0 0 1`, found {bottom:?}"),
        ));
    }
    Ok(extrinsic)
}

/// The `intrinsic` block: a 3x3 matrix with positive focal lengths that is not singular.
fn parse_intrinsic(path: &Path, lines: &mut Lines<'_>) -> Result<[[f32; 3]; 3]> {
    let (k, k_lines) = parse_matrix::<3>(path, lines, "intrinsic")?;
    if k[0][0] <= 0.0 {
        return Err(Error::format(
            path,
            Some(k_lines[0]),
            format!("intrinsic fx = {} must be > 0", k[0][0]),
        ));
    }
    if k[1][1] <= 0.0 {
        return Err(Error::format(
            path,
            Some(k_lines[1]),
            format!("intrinsic fy = {} must be > 0", k[1][1]),
        ));
    }
    let kd = |r: usize, c: usize| k[r][c] as f64;
    let det = kd(0, 0) * (kd(1, 1) * kd(2, 2) - kd(1, 2) * kd(2, 1)) - kd(0, 1) * (kd(1, 0) * kd(2, 2) - kd(1, 2) * kd(2, 0))
        + kd(0, 2) * (kd(1, 0) * kd(2, 1) - kd(1, 1) * kd(2, 0));
    let scale = k.iter().flatten().fold(0f64, |m, &v| m.max((v as f64).abs()));
    if det.is_nan() || det.abs() <= 1e-10 * scale * scale * scale {
        return Err(Error::format(
            path,
            Some(k_lines[2]),
            format!("intrinsic matrix is singular (det = {det:e})"),
        ));
    }
    Ok(k)
}

/// The line `DEPTH_MIN DEPTH_MAX` (extra tokens are ignored), with 0 < min < max.
fn parse_depth_range(path: &Path, lines: &mut Lines<'_>) -> Result<(f32, f32)> {
    let (ln, t) = lines.next_nonblank(path, "the line `DEPTH_MIN DEPTH_MAX`")?;
    let toks: Vec<&str> = t.split_whitespace().collect();
    if toks.len() < 2 {
        return Err(Error::format(
            path,
            Some(ln),
            format!("depth range: expected `DEPTH_MIN DEPTH_MAX`, found {} token(s)", toks.len()),
        ));
    }
    let depth_min = parse_number(path, ln, toks[0], "DEPTH_MIN")?;
    let depth_max = parse_number(path, ln, toks[1], "DEPTH_MAX")?;
    if depth_min <= 0.0 {
        return Err(Error::format(path, Some(ln), format!("DEPTH_MIN = {depth_min} must be > 0")));
    }
    if depth_min >= depth_max {
        return Err(Error::format(
            path,
            Some(ln),
            format!(
                "DEPTH_MIN = {depth_min} must be < DEPTH_MAX = {depth_max} \
                 (is line {ln} in the MVSNet `DEPTH_MIN DEPTH_INTERVAL` convention?)"
            ),
        ));
    }
    Ok((depth_min, depth_max))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A well-formed MVSNet `cam.txt` (also the fuzz tests' seed).
    const GOOD: &str = include_str!("../../tests/common/sample_cam.txt");

    fn p() -> &'static Path {
        Path::new("test_cam.txt")
    }

    fn err_of(text: &str) -> String {
        let e = parse_cam_str(text, p()).expect_err("should be refused");
        let s = e.to_string();
        println!("{s}");
        assert!(s.contains("test_cam.txt"), "error must name the file: {s}");
        s
    }

    #[test]
    fn parses_good_file() {
        let c = parse_cam_str(GOOD, p()).unwrap();
        assert_eq!(c.intrinsic[0][0], 1520.4f32);
        assert_eq!(c.intrinsic[1][2], 246.87f32);
        assert_eq!(c.extrinsic[2][3], 0.614_604_85_f32);
        assert_eq!(c.depth_min, 0.49055f32);
        assert_eq!(c.depth_max, 0.655507f32);
    }

    #[test]
    fn tolerant_of_layout() {
        let crlf = GOOD.replace('\n', "  \r\n");
        let extra = format!(
            "\n\n{}",
            GOOD.replace("\n\n", "\n\n\n")
                .replace("0.490550 0.655507", "0.490550 0.655507 192 3.5")
        );
        let no_blank = GOOD.replace("\n\n", "\n");
        for t in [crlf.as_str(), extra.as_str(), no_blank.as_str()] {
            let c = parse_cam_str(t, p()).unwrap();
            assert_eq!(c, parse_cam_str(GOOD, p()).unwrap());
        }
    }

    #[test]
    fn malformed_files_give_lines() {
        assert!(err_of("").contains(":1:"));
        assert!(err_of(&GOOD.replace("extrinsic", "extrinsics")).contains(":1:"));
        // (replaced, by, line named, words named); "" where the line alone is checked
        let cases = [
            ("0.9985670807 -0.0126611465", "0.9985670807", ":3:", "expected 4 numbers"),
            ("0.0488387837", "0.04883x", ":4:", "not a number"),
            ("1525.900000", "nan", ":9:", "finite"),
            ("302.320000", "inf", ":8:", ""),
            ("1525.900000", "-1525.9", ":9:", "fy"),
            ("0.000000 0.000000 1.000000", "0.000000 1525.9 246.87", ":10:", "singular"),
            ("0.490550 0.655507", "0.7 0.6", ":12:", "DEPTH_MIN"),
            ("0.490550 0.655507", "0 0.6", ":12:", "> 0"),
            ("0.490550 0.655507", "0.490550", ":12:", ""),
            ("0.490550 0.655507\n", "", ":12:", "end of file"),
            (
                "0.0000000000 0.0000000000 0.0000000000 1.0000000000",
                "0 0 0 2",
                ":5:",
                "bottom row",
            ),
            ("intrinsic", "K", ":7:", ""),
        ];
        for (replaced, by, line, words) in cases {
            let s = err_of(&GOOD.replace(replaced, by));
            assert!(s.contains(line) && s.contains(words), "{s}");
        }
        let truncated = &GOOD[..60];
        let s = err_of(truncated);
        assert!(s.contains("end of file") || s.contains("expected 4"), "{s}");
    }

    #[test]
    fn scaled_scales_rows_0_and_1() {
        let c = parse_cam_str(GOOD, p()).unwrap().scaled(0.5, 0.25);
        assert_eq!(c.intrinsic[0], [760.2, 0.0, 151.16]);
        assert_eq!(c.intrinsic[1], [0.0, 1525.9f32 * 0.25, 246.87f32 * 0.25]);
        assert_eq!(c.intrinsic[2], [0.0, 0.0, 1.0]);
    }
}
