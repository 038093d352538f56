//! Binary little-endian PLY: one `vertex` element with `x y z` (float), optionally
//! `nx ny nz` (float, unit normals; COLMAP's order), and `red green blue` (uchar), the
//! layout plyfile, Open3D and MeshLab read. The
//! writer streams to `<path>.tmp` and renames, so readers never see half a file.
//! The reader takes any binary little-endian or ASCII-free PLY whose vertex
//! element has scalar properties including `x y z` (and optionally colours).

use std::io::{BufWriter, Write};
use std::path::Path;

use super::PointCloud;
use crate::error::{Error, Result};
use crate::io::atomic::temp_path_for;

/// The header the writer emits for `n` vertices.
pub fn header(n: usize) -> String {
    header_with(n, false)
}

/// The header for `n` vertices, with `nx ny nz` after `x y z` when `normals`.
pub fn header_with(n: usize, normals: bool) -> String {
    let nrm = if normals {
        "property float nx\nproperty float ny\nproperty float nz\n"
    } else {
        ""
    };
    format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {n}\n\
         property float x\nproperty float y\nproperty float z\n{nrm}\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
}

/// Writes `cloud` atomically.
pub fn write_ply(path: &Path, cloud: &PointCloud) -> Result<()> {
    write_ply_normals(path, cloud, None)
}

/// Writes `cloud` atomically, with one normal per point when `normals` is given.
pub fn write_ply_normals(path: &Path, cloud: &PointCloud, normals: Option<&[[f32; 3]]>) -> Result<()> {
    if cloud.points.len() != cloud.colors.len() {
        return Err(Error::Invalid(format!(
            "{}: {} points but {} colours",
            path.display(),
            cloud.points.len(),
            cloud.colors.len()
        )));
    }
    if let Some(n) = normals
        && n.len() != cloud.points.len()
    {
        return Err(Error::Invalid(format!(
            "{}: {} points but {} normals",
            path.display(),
            cloud.points.len(),
            n.len()
        )));
    }
    let tmp = temp_path_for(path);
    let res = (|| -> Result<()> {
        let f = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        let mut w = BufWriter::with_capacity(1 << 20, f);
        let io = |e| Error::io(&tmp, e);
        w.write_all(header_with(cloud.len(), normals.is_some()).as_bytes()).map_err(io)?;
        let mut rec = Vec::with_capacity(27);
        for (i, (p, c)) in cloud.points.iter().zip(&cloud.colors).enumerate() {
            rec.clear();
            let floats = p.iter().chain(normals.map(|n| &n[i][..]).unwrap_or(&[]));
            for v in floats {
                rec.extend(v.to_le_bytes());
            }
            rec.extend(c);
            w.write_all(&rec).map_err(io)?;
        }
        let f = w.into_inner().map_err(|e| Error::io(&tmp, e.into_error()))?;
        f.sync_all().map_err(io)?;
        drop(f);
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    })();
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res
}

/// An element of a PLY header.
struct Element {
    name: String,
    /// Number of records.
    count: usize,
    /// Scalar properties as (type, name), in record order.
    props: Vec<(String, String)>,
}

fn scalar_size(t: &str) -> Option<usize> {
    Some(match t {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" | "int16" | "uint16" => 2,
        "int" | "uint" | "float" | "int32" | "uint32" | "float32" => 4,
        "double" | "float64" => 8,
        _ => return None,
    })
}

fn read_scalar(t: &str, b: &[u8]) -> f64 {
    match t {
        "char" | "int8" => b[0] as i8 as f64,
        "uchar" | "uint8" => b[0] as f64,
        "short" | "int16" => i16::from_le_bytes([b[0], b[1]]) as f64,
        "ushort" | "uint16" => u16::from_le_bytes([b[0], b[1]]) as f64,
        "int" | "int32" => i32::from_le_bytes(b[..4].try_into().unwrap()) as f64,
        "uint" | "uint32" => u32::from_le_bytes(b[..4].try_into().unwrap()) as f64,
        "float" | "float32" => f32::from_le_bytes(b[..4].try_into().unwrap()) as f64,
        _ => f64::from_le_bytes(b[..8].try_into().unwrap()),
    }
}

/// Reads the vertex element of a binary little-endian PLY. Colours are 0 when absent.
pub fn read_ply(path: &Path) -> Result<PointCloud> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_ply(&bytes, path)
}

pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<PointCloud> {
    Ok(parse_ply_normals(bytes, path)?.0)
}

/// Reads a PLY file and its normals (`nx ny nz`), if it has them.
pub fn read_ply_normals(path: &Path) -> Result<(PointCloud, Option<Vec<[f32; 3]>>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_ply_normals(&bytes, path)
}

/// [`parse_ply`], also returning the normals when the vertex element has `nx ny nz`.
pub fn parse_ply_normals(bytes: &[u8], path: &Path) -> Result<(PointCloud, Option<Vec<[f32; 3]>>)> {
    let (elements, mut pos) = parse_header(bytes, path)?;
    for Element { name, count: n, props } in &elements {
        let stride: usize = props.iter().map(|(t, _)| scalar_size(t).unwrap()).sum();
        let size = n.checked_mul(stride).filter(|&s| s <= bytes.len() - pos).ok_or_else(|| {
            Error::format(
                path,
                None,
                format!("element `{name}`: {n} records of {stride} bytes do not fit in the file"),
            )
        })?;
        if name == "vertex" {
            return read_vertices(&bytes[pos..pos + size], *n, stride, props, path);
        }
        pos += size;
    }
    Err(Error::format(path, None, "no vertex element"))
}

/// The elements a PLY header declares and the offset of the body after it.
fn parse_header(bytes: &[u8], path: &Path) -> Result<(Vec<Element>, usize)> {
    let bad = |line: usize, m: String| Error::format(path, Some(line), m);
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .ok_or_else(|| bad(1, "no `end_header` line".into()))?;
    let head = std::str::from_utf8(&bytes[..end]).map_err(|_| bad(1, "header is not text".into()))?;
    let mut lines = head.lines().enumerate();
    if lines.next().map(|(_, l)| l.trim()) != Some("ply") {
        return Err(bad(1, "not a PLY file (first line is not `ply`)".into()));
    }
    let mut elements: Vec<Element> = Vec::new();
    for (i, l) in lines {
        let t: Vec<&str> = l.split_whitespace().collect();
        match t.as_slice() {
            ["format", f, _] => {
                if *f != "binary_little_endian" {
                    return Err(bad(i + 1, format!("format `{f}` is not supported (binary_little_endian only)")));
                }
            }
            ["element", name, n] => {
                let n = n.parse().map_err(|_| bad(i + 1, format!("bad element count `{n}`")))?;
                elements.push(Element {
                    name: name.to_string(),
                    count: n,
                    props: Vec::new(),
                });
            }
            ["property", "list", ..] => {
                return Err(bad(i + 1, "list properties are not supported".into()));
            }
            ["property", ty, name] => {
                if scalar_size(ty).is_none() {
                    return Err(bad(i + 1, format!("unknown property type `{ty}`")));
                }
                let e = elements
                    .last_mut()
                    .ok_or_else(|| bad(i + 1, "property before any element".into()))?;
                e.props.push((ty.to_string(), name.to_string()));
            }
            ["comment", ..] | ["obj_info", ..] | [] => {}
            _ => return Err(bad(i + 1, format!("unexpected header line `{l}`"))),
        }
    }
    Ok((elements, end + 11))
}

/// The `n` vertex records of `stride` bytes in `body`, with properties `props`: points,
/// colours (0 when absent) and normals (when `nx ny nz` are there).
fn read_vertices(
    body: &[u8],
    n: usize,
    stride: usize,
    props: &[(String, String)],
    path: &Path,
) -> Result<(PointCloud, Option<Vec<[f32; 3]>>)> {
    let mut offs = std::collections::HashMap::new();
    let mut o = 0;
    for (t, p) in props {
        offs.insert(p.as_str(), (t.as_str(), o));
        o += scalar_size(t).unwrap();
    }
    let get = |k: &str| offs.get(k).copied();
    let (Some(x), Some(y), Some(z)) = (get("x"), get("y"), get("z")) else {
        return Err(Error::format(path, None, "vertex element has no x, y, z"));
    };
    let cols = [get("red"), get("green"), get("blue")];
    let nrm = match (get("nx"), get("ny"), get("nz")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let mut cloud = PointCloud {
        points: Vec::with_capacity(n),
        colors: Vec::with_capacity(n),
    };
    let mut normals = nrm.map(|_| Vec::with_capacity(n));
    for r in 0..n {
        let rec = &body[r * stride..(r + 1) * stride];
        let f = |(t, o): (&str, usize)| read_scalar(t, &rec[o..]);
        cloud.points.push([f(x) as f32, f(y) as f32, f(z) as f32]);
        cloud.colors.push(cols.map(|c| c.map(|c| f(c) as u8).unwrap_or(0)));
        if let (Some(v), Some(props)) = (normals.as_mut(), nrm) {
            v.push(props.map(|p| f(p) as f32));
        }
    }
    Ok((cloud, normals))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let dir = std::env::temp_dir().join(format!("ddlmvs_ply_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("c.ply");
        let cloud = PointCloud {
            points: vec![[1.0, -2.5, 3.25], [0.0, 1e-7, -0.0]],
            colors: vec![[1, 2, 3], [255, 0, 128]],
        };
        write_ply(&p, &cloud).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(bytes.len(), header(2).len() + 30);
        assert_eq!(read_ply(&p).unwrap(), cloud);
        assert!(!temp_path_for(&p).exists());
        let normals = [[0.0, 0.0, -1.0], [0.6, -0.8, 0.0]];
        write_ply_normals(&p, &cloud, Some(&normals)).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(bytes.len(), header_with(2, true).len() + 2 * 27);
        assert_eq!(read_ply_normals(&p).unwrap(), (cloud.clone(), Some(normals.to_vec())));
        assert!(write_ply_normals(&p, &cloud, Some(&normals[..1])).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
