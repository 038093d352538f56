//! `transforms.json` folders (instant-ngp and nerfstudio): posed images with no sparse model.
//!
//! Read: intrinsics from `fl_x`/`fl_y`/`cx`/`cy` or `camera_angle_x` (and `camera_angle_y`),
//! at the top level or overridden per frame; `w`/`h` from the file or the image; camera-to-world
//! `transform_matrix` in the OpenGL convention (x right, y up, looking down −z), turned into
//! the world-to-camera matrix of the OpenCV convention the rest of the house uses; image paths
//! relative to the file (a missing extension tries `.png` then `.jpg`, as the NeRF synthetic
//! scenes write them). Distortion (`k1` `k2` `k3` `k4` `p1` `p2`) is refused unless zero, as is
//! any `camera_model` other than a pinhole (`PINHOLE`, `OPENCV`, `SIMPLE_PINHOLE`).
//! instant-ngp's `scale`, `offset` and `aabb_scale` only place the scene in its own unit cube
//! and are ignored.
//!
//! Two keys of our own: a frame's `depth_range: [min, max]`, and a `pair.txt` beside the file
//! (view ids = frame order). What is missing is derived from the cameras ([`crate::io::posed`]).

use std::path::{Path, PathBuf};

use serde_json::{Map, Value, json};

use crate::error::{Error, Result};
use crate::io::camera::Camera;
use crate::io::scene::{Scene, ViewEntry};

/// The file name looked for in a scene folder.
pub const FILE: &str = "transforms.json";

fn num(obj: &Map<String, Value>, frame: Option<&Map<String, Value>>, key: &str) -> Option<f64> {
    frame.and_then(|f| f.get(key)).or_else(|| obj.get(key)).and_then(Value::as_f64)
}

/// Camera-to-world (OpenGL) to world-to-camera (OpenCV), in f64.
pub fn gl_c2w_to_w2c(m: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    // OpenCV axes are OpenGL's with y and z flipped: columns 1 and 2 of the rotation negated.
    let rot = [0, 1, 2].map(|i| [m[i][0], -m[i][1], -m[i][2]]);
    let c = [m[0][3], m[1][3], m[2][3]];
    let mut e = [[0f64; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            e[i][j] = rot[j][i];
        }
        e[i][3] = -(0..3).map(|k| rot[k][i] * c[k]).sum::<f64>();
    }
    e[3][3] = 1.0;
    e
}

/// World-to-camera (OpenCV) to camera-to-world (OpenGL): the inverse of [`gl_c2w_to_w2c`].
pub fn w2c_to_gl_c2w(e: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut m = [[0f64; 4]; 4];
    for i in 0..3 {
        let c = -(0..3).map(|k| e[k][i] * e[k][3]).sum::<f64>();
        m[i] = [e[0][i], -e[1][i], -e[2][i], c];
    }
    m[3][3] = 1.0;
    m
}

fn matrix(v: &Value, path: &Path, k: usize) -> Result<[[f64; 4]; 4]> {
    let bad = || {
        Error::format(
            path,
            None,
            format!("frame {k}: transform_matrix must be 4 rows of 4 finite numbers"),
        )
    };
    let rows = v.as_array().filter(|r| r.len() == 4 || r.len() == 3).ok_or_else(bad)?;
    let mut m = [[0f64; 4]; 4];
    m[3] = [0.0, 0.0, 0.0, 1.0];
    for (i, row) in rows.iter().enumerate() {
        let r = row.as_array().filter(|r| r.len() == 4).ok_or_else(bad)?;
        for (j, x) in r.iter().enumerate() {
            m[i][j] = x.as_f64().filter(|x| x.is_finite()).ok_or_else(bad)?;
        }
    }
    if (m[3][0], m[3][1], m[3][2], m[3][3]) != (0.0, 0.0, 0.0, 1.0) {
        return Err(Error::format(
            path,
            None,
            format!("frame {k}: transform_matrix bottom row must be 0 0 0 1"),
        ));
    }
    Ok(m)
}

fn image_path(dir: &Path, rel: &str) -> Option<PathBuf> {
    let p = dir.join(rel);
    if p.is_file() {
        return Some(p);
    }
    ["png", "jpg"].iter().map(|e| dir.join(format!("{rel}.{e}"))).find(|p| p.is_file())
}

/// Intrinsics of frame `k` for a `w`×`h` image.
fn intrinsics(obj: &Map<String, Value>, f: &Map<String, Value>, w: f64, h: f64, path: &Path, k: usize) -> Result<[[f32; 3]; 3]> {
    for key in ["k1", "k2", "k3", "k4", "p1", "p2"] {
        if let Some(x) = num(obj, Some(f), key).filter(|x| *x != 0.0) {
            return Err(Error::format(
                path,
                None,
                format!("frame {k}: distortion {key} = {x}; undistort the images first (e.g. `colmap image_undistorter`)"),
            ));
        }
    }
    let model = f.get("camera_model").or_else(|| obj.get("camera_model")).and_then(Value::as_str);
    if let Some(m) = model.filter(|m| !["PINHOLE", "OPENCV", "SIMPLE_PINHOLE"].contains(m)) {
        return Err(Error::format(
            path,
            None,
            format!("frame {k}: camera_model {m} is not a pinhole camera"),
        ));
    }
    let angle = |key: &str, size: f64| num(obj, Some(f), key).map(|a| 0.5 * size / (0.5 * a).tan());
    let fx = num(obj, Some(f), "fl_x").or_else(|| angle("camera_angle_x", w));
    let fy = num(obj, Some(f), "fl_y").or_else(|| angle("camera_angle_y", h)).or(fx);
    let (Some(fx), Some(fy)) = (fx, fy) else {
        return Err(Error::format(
            path,
            None,
            format!("frame {k}: no focal length (fl_x or camera_angle_x)"),
        ));
    };
    let cx = num(obj, Some(f), "cx").unwrap_or(w / 2.0);
    let cy = num(obj, Some(f), "cy").unwrap_or(h / 2.0);
    if !(fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite() && cx.is_finite() && cy.is_finite()) {
        return Err(Error::format(
            path,
            None,
            format!("frame {k}: focal lengths must be positive, got {fx} {fy}"),
        ));
    }
    Ok([[fx as f32, 0.0, cx as f32], [0.0, fy as f32, cy as f32], [0.0, 0.0, 1.0]])
}

/// One frame of the file as a view (depth range [`Camera::NO_RANGE`] unless it gives one).
fn frame_view(obj: &Map<String, Value>, fv: &Value, dir: &Path, path: &Path, k: usize) -> Result<ViewEntry> {
    let f = fv
        .as_object()
        .ok_or_else(|| Error::format(path, None, format!("frame {k} is not an object")))?;
    let rel = f
        .get("file_path")
        .and_then(Value::as_str)
        .ok_or_else(|| Error::format(path, None, format!("frame {k} has no file_path")))?;
    let image_path =
        image_path(dir, rel).ok_or_else(|| Error::format(path, None, format!("frame {k}: image `{rel}` not found next to the file")))?;
    let (iw, ih) = image::image_dimensions(&image_path).map_err(|e| Error::format(&image_path, None, e.to_string()))?;
    let (w, h) = (
        num(obj, Some(f), "w").unwrap_or(iw as f64),
        num(obj, Some(f), "h").unwrap_or(ih as f64),
    );
    if (w, h) != (iw as f64, ih as f64) {
        return Err(Error::format(
            &image_path,
            None,
            format!("the image is {iw}x{ih} but {} says {w}x{h} for frame {k}", path.display()),
        ));
    }
    let intrinsic = intrinsics(obj, f, w, h, path, k)?;
    let e = gl_c2w_to_w2c(&matrix(f.get("transform_matrix").unwrap_or(&Value::Null), path, k)?);
    let (depth_min, depth_max) = match f
        .get("depth_range")
        .and_then(Value::as_array)
        .map(|a| a.iter().map(Value::as_f64).collect::<Vec<_>>())
    {
        None => Camera::NO_RANGE,
        Some(r) => match r[..] {
            [Some(lo), Some(hi)] if lo > 0.0 && lo < hi && hi.is_finite() => (lo as f32, hi as f32),
            _ => {
                return Err(Error::format(
                    path,
                    None,
                    format!("frame {k}: depth_range must be [min, max] with 0 < min < max"),
                ));
            }
        },
    };
    let name = rel.replace('\\', "/");
    Ok(ViewEntry {
        id: k as u32,
        image_path,
        cam_path: path.to_path_buf(),
        camera: Camera {
            extrinsic: e.map(|r| r.map(|x| x as f32)),
            intrinsic,
            depth_min,
            depth_max,
        },
        name: name.clone(),
        image_name: name,
    })
}

/// The views of `dir/transforms.json` in frame order (ids 0, 1, …; output names the image
/// stems), and the file's path.
pub fn read_views(dir: &Path) -> Result<(Vec<ViewEntry>, PathBuf)> {
    let path = dir.join(FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| Error::format(&path, Some(e.line()), format!("not valid JSON: {e}")))?;
    let obj = v
        .as_object()
        .ok_or_else(|| Error::format(&path, None, "the file must hold one JSON object"))?;
    let frames = obj
        .get("frames")
        .and_then(Value::as_array)
        .filter(|f| !f.is_empty())
        .ok_or_else(|| Error::format(&path, None, "no `frames` list (or it is empty)"))?;
    let mut views = frames
        .iter()
        .enumerate()
        .map(|(k, f)| frame_view(obj, f, dir, &path, k))
        .collect::<Result<Vec<_>>>()?;
    let names = views.iter().map(|v| (v.id, v.image_name.clone())).collect();
    let stems = crate::io::colmap::output_names(&names, &path)?;
    for v in &mut views {
        v.name = stems[&v.id].clone();
    }
    Ok((views, path))
}

/// Writes `scene` as `dir/transforms.json` (image paths relative to `dir`, per-frame
/// intrinsics; `depth_range` per frame when `ranges`), and `dir/pair.txt` when `pairs`.
pub fn write(scene: &Scene, dir: &Path, ranges: bool, pairs: bool) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let abs = |p: &Path| std::fs::canonicalize(p).map_err(|e| Error::io(p, e));
    let base = abs(dir)?;
    let mut frames = Vec::new();
    for v in &scene.views {
        let img = abs(&v.image_path)?;
        let rel = relative(&img, &base);
        let (w, h) = image::image_dimensions(&img).map_err(|e| Error::format(&img, None, e.to_string()))?;
        let k = v.camera.intrinsic;
        let e = v.camera.extrinsic.map(|r| r.map(|x| x as f64));
        let mut f = json!({
            "file_path": rel, "w": w, "h": h,
            "fl_x": k[0][0], "fl_y": k[1][1], "cx": k[0][2], "cy": k[1][2],
            "transform_matrix": w2c_to_gl_c2w(&e),
        });
        if ranges && v.camera.has_depth_range() {
            f["depth_range"] = json!([v.camera.depth_min, v.camera.depth_max]);
        }
        frames.push(f);
    }
    let path = dir.join(FILE);
    let text = serde_json::to_string_pretty(&json!({ "frames": frames })).map_err(|e| Error::Invalid(e.to_string()))?;
    crate::io::atomic::write_atomic(&path, text.as_bytes())?;
    if pairs {
        let index: std::collections::HashMap<u32, u32> = scene.views.iter().enumerate().map(|(k, v)| (v.id, k as u32)).collect();
        let renumbered: crate::io::pair::Pairs = scene
            .pairs
            .iter()
            .map(|(r, s)| (index[r], s.iter().map(|j| index[j]).collect()))
            .collect();
        let t = crate::io::pair::pair_text(&crate::io::pair::unit_scores(&renumbered), None);
        crate::io::atomic::write_atomic(&dir.join("pair.txt"), t.as_bytes())?;
    }
    Ok(path)
}

/// `target` relative to `base` (both absolute), `/`-separated.
fn relative(target: &Path, base: &Path) -> String {
    let (t, b): (Vec<_>, Vec<_>) = (target.components().collect(), base.components().collect());
    let common = t.iter().zip(&b).take_while(|(x, y)| x == y).count();
    let mut parts: Vec<String> = vec!["..".into(); b.len() - common];
    parts.extend(t[common..].iter().map(|c| c.as_os_str().to_string_lossy().into_owned()));
    parts.join("/")
}
