//! COLMAP's text model files (`cameras.txt`, `images.txt`, `points3D.txt`). Lines that are
//! blank or start with `#` are skipped, except the second line of each image (its 2-D
//! points), which may be empty:
//!
//! ```text
//! cameras.txt   CAMERA_ID MODEL WIDTH HEIGHT PARAMS...
//! images.txt    IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME
//!               X Y POINT3D_ID  X Y POINT3D_ID ...        (POINT3D_ID -1: none)
//! points3D.txt  POINT3D_ID X Y Z R G B ERROR  IMAGE_ID POINT2D_IDX ...
//! ```
//!
//! Every error names the file and the 1-based line. Memory grows with the text actually
//! present, never with a number read from it.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::str::FromStr;

use super::model::{
    ColmapCamera, ColmapImage, ColmapModel, ColmapPoint, Point2D, camera_model_by_id, camera_model_by_name, check_image_name,
};
use crate::error::{Error, Result};

/// Data lines (1-based number, trimmed text) of a text file, comments and blanks skipped.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn parse<T: FromStr>(path: &Path, line: usize, tok: Option<&str>, what: &str) -> Result<T> {
    let Some(tok) = tok else {
        return Err(Error::format(path, Some(line), format!("missing {what}")));
    };
    tok.parse::<T>().map_err(|_| {
        let shown: String = tok.chars().take(40).collect();
        Error::format(path, Some(line), format!("{what}: `{shown}` is not valid"))
    })
}

fn parse_f64(path: &Path, line: usize, tok: Option<&str>, what: &str) -> Result<f64> {
    let v: f64 = parse(path, line, tok, what)?;
    if !v.is_finite() {
        return Err(Error::format(path, Some(line), format!("{what} is not a finite number")));
    }
    Ok(v)
}

fn parse_f64s<'a, const N: usize>(path: &Path, line: usize, toks: &mut impl Iterator<Item = &'a str>, what: &str) -> Result<[f64; N]> {
    let mut a = [0f64; N];
    for v in a.iter_mut() {
        *v = parse_f64(path, line, toks.next(), what)?;
    }
    Ok(a)
}

/// Adds record `id` to `out`; an error (naming line `ln`) when `what` `id` is there already.
fn insert_new<K: Ord + std::fmt::Display + Copy, V>(
    out: &mut BTreeMap<K, V>,
    (id, v): (K, V),
    path: &Path,
    ln: usize,
    what: &str,
) -> Result<()> {
    if out.insert(id, v).is_some() {
        return Err(Error::format(path, Some(ln), format!("{what} {id} is listed twice")));
    }
    Ok(())
}

/// Parses `cameras.txt`.
pub fn parse_cameras(text: &str, path: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    let mut out = BTreeMap::new();
    for (ln, line) in data_lines(text) {
        let mut t = line.split_whitespace();
        let id: u32 = parse(path, ln, t.next(), "camera id")?;
        let name = t.next().unwrap_or("");
        let Some((model_id, k)) = camera_model_by_name(name) else {
            return Err(Error::format(path, Some(ln), format!("camera {id}: unknown camera model `{name}`")));
        };
        let width: u64 = parse(path, ln, t.next(), "width")?;
        let height: u64 = parse(path, ln, t.next(), "height")?;
        if width == 0 || height == 0 || width > 1 << 20 || height > 1 << 20 {
            return Err(Error::format(
                path,
                Some(ln),
                format!("camera {id} has an implausible size {width}x{height}"),
            ));
        }
        let params = t
            .map(|tok| parse_f64(path, ln, Some(tok), "camera parameter"))
            .collect::<Result<Vec<f64>>>()?;
        if params.len() != k {
            let m = camera_model_by_id(model_id).map(|m| m.0).unwrap_or(name);
            return Err(Error::format(
                path,
                Some(ln),
                format!("camera {id}: the {m} model has {k} parameters, found {}", params.len()),
            ));
        }
        let camera = ColmapCamera {
            model_id,
            width,
            height,
            params,
            id,
        };
        insert_new(&mut out, (id, camera), path, ln, "camera")?;
    }
    Ok(out)
}

/// Splits `n` whitespace-separated tokens off `s`; returns them and the trimmed rest.
fn split_tokens(s: &str, n: usize) -> (Vec<&str>, &str) {
    let mut toks = Vec::with_capacity(n);
    let mut rest = s.trim_start();
    while toks.len() < n && !rest.is_empty() {
        let end = rest.find(char::is_whitespace).unwrap_or(rest.len());
        toks.push(&rest[..end]);
        rest = rest[end..].trim_start();
    }
    (toks, rest.trim_end())
}

fn parse_points2d(path: &Path, ln: usize, line: &str, id: u32) -> Result<Vec<Point2D>> {
    let toks: Vec<&str> = line.split_whitespace().collect();
    if !toks.len().is_multiple_of(3) {
        return Err(Error::format(
            path,
            Some(ln),
            format!(
                "image {id}: the 2-D point line holds {} values, not a multiple of 3 (X Y POINT3D_ID)",
                toks.len()
            ),
        ));
    }
    toks.chunks(3)
        .map(|c| {
            let x = parse_f64(path, ln, Some(c[0]), "2-D point x")?;
            let y = parse_f64(path, ln, Some(c[1]), "2-D point y")?;
            let point3d_id = if c[2] == "-1" {
                None
            } else {
                Some(parse::<u64>(path, ln, Some(c[2]), "3-D point id")?)
            };
            Ok(Point2D { xy: [x, y], point3d_id })
        })
        .collect()
}

/// Parses `images.txt`.
pub fn parse_images(text: &str, path: &Path) -> Result<BTreeMap<u32, ColmapImage>> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut out = BTreeMap::new();
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim()));
    while let Some((ln, line)) = lines.next() {
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let (toks, name) = split_tokens(line, 9);
        let mut t = toks.iter().copied();
        let id: u32 = parse(path, ln, t.next(), "image id")?;
        let qvec = parse_f64s::<4>(path, ln, &mut t, "rotation (QW QX QY QZ)")?;
        let tvec = parse_f64s::<3>(path, ln, &mut t, "translation (TX TY TZ)")?;
        let camera_id: u32 = parse(path, ln, t.next(), "camera id")?;
        check_image_name(name).map_err(|m| Error::format(path, Some(ln), format!("image {id}: {m}")))?;
        // The next line, whatever it holds, is this image's 2-D points (COLMAP writes an
        // empty line for none); a file ending here means none.
        let points2d = match lines.next() {
            Some((pln, pl)) => parse_points2d(path, pln, pl, id)?,
            None => Vec::new(),
        };
        let img = ColmapImage {
            id,
            qvec,
            tvec,
            camera_id,
            name: name.to_string(),
            points2d,
        };
        insert_new(&mut out, (id, img), path, ln, "image")?;
    }
    Ok(out)
}

/// Parses `points3D.txt`.
pub fn parse_points(text: &str, path: &Path) -> Result<BTreeMap<u64, ColmapPoint>> {
    let mut out = BTreeMap::new();
    for (ln, line) in data_lines(text) {
        let mut t = line.split_whitespace();
        let id: u64 = parse(path, ln, t.next(), "point id")?;
        let xyz = parse_f64s::<3>(path, ln, &mut t, "position (X Y Z)")?;
        let mut color = [0u8; 3];
        for c in color.iter_mut() {
            *c = parse(path, ln, t.next(), "colour (R G B, 0-255)")?;
        }
        let error = parse_f64(path, ln, t.next(), "error")?;
        let rest: Vec<&str> = t.collect();
        if !rest.len().is_multiple_of(2) {
            return Err(Error::format(
                path,
                Some(ln),
                format!(
                    "point {id}: the track holds {} values, not pairs (IMAGE_ID POINT2D_IDX)",
                    rest.len()
                ),
            ));
        }
        let track = rest
            .chunks(2)
            .map(|c| {
                Ok((
                    parse::<u32>(path, ln, Some(c[0]), "track image id")?,
                    parse::<u32>(path, ln, Some(c[1]), "track point index")?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let point = ColmapPoint {
            id,
            xyz,
            color,
            error,
            track,
        };
        insert_new(&mut out, (id, point), path, ln, "point")?;
    }
    Ok(out)
}

/// `cameras.txt` text, in COLMAP's layout (shortest round-trip numbers).
pub fn format_cameras(model: &ColmapModel) -> String {
    let mut s = String::from("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
    let _ = writeln!(s, "# Number of cameras: {}", model.cameras.len());
    for c in model.cameras.values() {
        let _ = write!(s, "{} {} {} {}", c.id, c.model_name(), c.width, c.height);
        for p in &c.params {
            let _ = write!(s, " {p:?}");
        }
        s.push('\n');
    }
    s
}

/// `images.txt` text.
pub fn format_images(model: &ColmapModel) -> String {
    let mut s = String::from(
        "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    let _ = writeln!(s, "# Number of images: {}", model.images.len());
    for img in model.images.values() {
        let _ = write!(s, "{}", img.id);
        for v in img.qvec.iter().chain(&img.tvec) {
            let _ = write!(s, " {v:?}");
        }
        let _ = writeln!(s, " {} {}", img.camera_id, img.name);
        let pts: Vec<String> = img
            .points2d
            .iter()
            .map(|p| match p.point3d_id {
                Some(id) => format!("{:?} {:?} {id}", p.xy[0], p.xy[1]),
                None => format!("{:?} {:?} -1", p.xy[0], p.xy[1]),
            })
            .collect();
        let _ = writeln!(s, "{}", pts.join(" "));
    }
    s
}

/// `points3D.txt` text.
pub fn format_points(model: &ColmapModel) -> String {
    let mut s = String::from(
        "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n",
    );
    let _ = writeln!(s, "# Number of points: {}", model.points.len());
    for p in model.points.values() {
        let _ = write!(
            s,
            "{} {:?} {:?} {:?} {} {} {} {:?}",
            p.id, p.xyz[0], p.xyz[1], p.xyz[2], p.color[0], p.color[1], p.color[2], p.error
        );
        for (img, idx) in &p.track {
            let _ = write!(s, " {img} {idx}");
        }
        s.push('\n');
    }
    s
}
