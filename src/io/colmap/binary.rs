//! COLMAP's binary model files (`cameras.bin`, `images.bin`, `points3D.bin`), little-endian:
//!
//! ```text
//! cameras.bin   u64 n, then n × { u32 id, i32 model, u64 width, u64 height, f64 params[k(model)] }
//! images.bin    u64 n, then n × { u32 id, f64 qw qx qy qz, f64 tx ty tz, u32 camera_id,
//!                                 name bytes + NUL, u64 m, m × { f64 x, f64 y, u64 point3D_id } }
//! points3D.bin  u64 n, then n × { u64 id, f64 x y z, u8 r g b, f64 error,
//!                                 u64 t, t × { u32 image_id, u32 point2D_idx } }
//! ```
//!
//! The reader never trusts a count: before reserving anything it checks that the bytes
//! left can hold that many records of the smallest possible size, so a corrupt or hostile
//! file is refused (naming the file, the record and the byte offset), never allocated
//! from, never a panic. Bytes after the last record are refused too.

use std::collections::BTreeMap;
use std::path::Path;

use super::model::{
    ColmapCamera, ColmapImage, ColmapModel, ColmapPoint, INVALID_POINT3D_ID, Point2D, camera_model_by_id, check_image_name,
};
use crate::error::{Error, Result};

/// A cursor over a file's bytes that reports errors against the file.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn new(buf: &'a [u8], path: &'a Path) -> Self {
        Reader { buf, pos: 0, path }
    }

    fn left(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn err(&self, msg: String) -> Error {
        Error::format(self.path, None, format!("{msg} (at byte {} of {})", self.pos, self.buf.len()))
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if n > self.left() {
            return Err(self.err(format!("truncated: {what} needs {n} bytes, {} left", self.left())));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.array::<1>(what)?[0])
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }
    /// A finite f64.
    fn f64(&mut self, what: &str) -> Result<f64> {
        let v = f64::from_le_bytes(self.array(what)?);
        if !v.is_finite() {
            self.pos -= 8;
            return Err(self.err(format!("{what} is {v}, not a finite number")));
        }
        Ok(v)
    }
    fn f64s<const N: usize>(&mut self, what: &str) -> Result<[f64; N]> {
        let mut a = [0f64; N];
        for v in a.iter_mut() {
            *v = self.f64(what)?;
        }
        Ok(a)
    }

    /// A record count, checked against the bytes left: each record takes at least `min_size`.
    fn count(&mut self, what: &str, min_size: usize) -> Result<usize> {
        let at = self.pos;
        let n = self.u64(&format!("the number of {what}"))?;
        let fits = self.left() / min_size.max(1);
        if n > fits as u64 {
            self.pos = at;
            return Err(self.err(format!(
                "declares {n} {what}, but the {} bytes left hold at most {fits} (wrong count or truncated file)",
                self.buf.len() - at - 8
            )));
        }
        Ok(n as usize)
    }

    /// A NUL-terminated UTF-8 string.
    fn cstring(&mut self, what: &str) -> Result<String> {
        let rest = &self.buf[self.pos..];
        let Some(len) = rest.iter().position(|&b| b == 0) else {
            return Err(self.err(format!("truncated: {what} has no terminating NUL")));
        };
        let s = std::str::from_utf8(&rest[..len]).map_err(|_| self.err(format!("{what} is not UTF-8")))?;
        self.pos += len + 1;
        Ok(s.to_string())
    }

    fn finish(&self, what: &str) -> Result<()> {
        if self.left() > 0 {
            return Err(self.err(format!("{} unexpected bytes after the last {what}", self.left())));
        }
        Ok(())
    }
}

/// Smallest record sizes, for the count checks.
const CAMERA_MIN: usize = 4 + 4 + 8 + 8;
const IMAGE_MIN: usize = 4 + 7 * 8 + 4 + 1 + 8;
const POINT2D_SIZE: usize = 3 * 8;
const POINT_MIN: usize = 8 + 3 * 8 + 3 + 8 + 8;
const TRACK_SIZE: usize = 8;

/// Largest image side accepted (COLMAP itself has no limit; this keeps sizes in `u32`).
const MAX_SIDE: u64 = 1 << 20;

/// A file of records: their count (each record at least `min_size` bytes), the records
/// (`record(r, i)` reads record `i` and its id; ids must not repeat) and nothing after.
/// `names` is how errors call the records: (plural, singular).
fn parse_records<K: Ord + std::fmt::Display + Copy, V>(
    buf: &[u8],
    path: &Path,
    names: (&str, &str),
    min_size: usize,
    mut record: impl FnMut(&mut Reader<'_>, usize) -> Result<(K, V)>,
) -> Result<BTreeMap<K, V>> {
    let (plural, one) = names;
    let mut r = Reader::new(buf, path);
    let n = r.count(plural, min_size)?;
    let mut out = BTreeMap::new();
    for i in 0..n {
        let (id, v) = record(&mut r, i)?;
        if out.insert(id, v).is_some() {
            return Err(r.err(format!("{one} {id} is listed twice")));
        }
    }
    r.finish(one)?;
    Ok(out)
}

/// Parses `cameras.bin`.
pub fn parse_cameras(buf: &[u8], path: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    parse_records(buf, path, ("cameras", "camera"), CAMERA_MIN, read_camera)
}

/// Record `i` of `cameras.bin`.
fn read_camera(r: &mut Reader<'_>, i: usize) -> Result<(u32, ColmapCamera)> {
    let id = r.u32(&format!("camera {i}'s id"))?;
    let model_id = r.i32(&format!("camera {id}'s model"))?;
    let Some((_, k)) = camera_model_by_id(model_id) else {
        r.pos -= 4;
        return Err(r.err(format!("camera {id} has unknown model id {model_id}")));
    };
    let width = r.u64(&format!("camera {id}'s width"))?;
    let height = r.u64(&format!("camera {id}'s height"))?;
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(r.err(format!("camera {id} has an implausible size {width}x{height}")));
    }
    let mut params = Vec::with_capacity(k);
    for _ in 0..k {
        params.push(r.f64(&format!("camera {id}'s parameters"))?);
    }
    let cam = ColmapCamera {
        id,
        model_id,
        width,
        height,
        params,
    };
    Ok((id, cam))
}

/// Parses `images.bin`.
pub fn parse_images(buf: &[u8], path: &Path) -> Result<BTreeMap<u32, ColmapImage>> {
    parse_records(buf, path, ("images", "image"), IMAGE_MIN, read_image)
}

/// Record `i` of `images.bin`.
fn read_image(r: &mut Reader<'_>, i: usize) -> Result<(u32, ColmapImage)> {
    let id = r.u32(&format!("image {i}'s id"))?;
    let qvec = r.f64s::<4>(&format!("image {id}'s rotation"))?;
    let tvec = r.f64s::<3>(&format!("image {id}'s translation"))?;
    let camera_id = r.u32(&format!("image {id}'s camera id"))?;
    let name = r.cstring(&format!("image {id}'s name"))?;
    check_image_name(&name).map_err(|m| r.err(format!("image {id}: {m}")))?;
    let m = r.count(&format!("2-D points of image {id}"), POINT2D_SIZE)?;
    let mut points2d = Vec::with_capacity(m);
    for _ in 0..m {
        let xy = r.f64s::<2>(&format!("a 2-D point of image {id}"))?;
        let pid = r.u64(&format!("a 3-D point id of image {id}"))?;
        points2d.push(Point2D {
            xy,
            point3d_id: (pid != INVALID_POINT3D_ID).then_some(pid),
        });
    }
    let img = ColmapImage {
        id,
        qvec,
        tvec,
        camera_id,
        name,
        points2d,
    };
    Ok((id, img))
}

/// Parses `points3D.bin`.
pub fn parse_points(buf: &[u8], path: &Path) -> Result<BTreeMap<u64, ColmapPoint>> {
    parse_records(buf, path, ("3-D points", "point"), POINT_MIN, read_point)
}

/// Record `i` of `points3D.bin`.
fn read_point(r: &mut Reader<'_>, i: usize) -> Result<(u64, ColmapPoint)> {
    let id = r.u64(&format!("point {i}'s id"))?;
    let xyz = r.f64s::<3>(&format!("point {id}'s position"))?;
    let color = [r.u8("colour")?, r.u8("colour")?, r.u8("colour")?];
    let error = r.f64(&format!("point {id}'s error"))?;
    let t = r.count(&format!("track elements of point {id}"), TRACK_SIZE)?;
    let mut track = Vec::with_capacity(t);
    for _ in 0..t {
        let image = r.u32("a track element's image id")?;
        let idx = r.u32("a track element's point index")?;
        track.push((image, idx));
    }
    let p = ColmapPoint {
        id,
        xyz,
        color,
        error,
        track,
    };
    Ok((id, p))
}

/// `cameras.bin` bytes.
pub fn encode_cameras(model: &ColmapModel) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend((model.cameras.len() as u64).to_le_bytes());
    for c in model.cameras.values() {
        b.extend(c.id.to_le_bytes());
        b.extend(c.model_id.to_le_bytes());
        b.extend(c.width.to_le_bytes());
        b.extend(c.height.to_le_bytes());
        for p in &c.params {
            b.extend(p.to_le_bytes());
        }
    }
    b
}

/// `images.bin` bytes.
pub fn encode_images(model: &ColmapModel) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend((model.images.len() as u64).to_le_bytes());
    for img in model.images.values() {
        b.extend(img.id.to_le_bytes());
        for v in img.qvec.iter().chain(&img.tvec) {
            b.extend(v.to_le_bytes());
        }
        b.extend(img.camera_id.to_le_bytes());
        b.extend(img.name.as_bytes());
        b.push(0);
        b.extend((img.points2d.len() as u64).to_le_bytes());
        for p in &img.points2d {
            b.extend(p.xy[0].to_le_bytes());
            b.extend(p.xy[1].to_le_bytes());
            b.extend(p.point3d_id.unwrap_or(INVALID_POINT3D_ID).to_le_bytes());
        }
    }
    b
}

/// `points3D.bin` bytes.
pub fn encode_points(model: &ColmapModel) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend((model.points.len() as u64).to_le_bytes());
    for p in model.points.values() {
        b.extend(p.id.to_le_bytes());
        for v in &p.xyz {
            b.extend(v.to_le_bytes());
        }
        b.extend(p.color);
        b.extend(p.error.to_le_bytes());
        b.extend((p.track.len() as u64).to_le_bytes());
        for (img, idx) in &p.track {
            b.extend(img.to_le_bytes());
            b.extend(idx.to_le_bytes());
        }
    }
    b
}
