//! COLMAP workspaces in and out.
//!
//! **In.** A workspace is `images/` plus a sparse model in `sparse/` or `sparse/0/`
//! (`cameras`, `images`, `points3D`, all `.bin` or all `.txt`; COLMAP 4.x `rigs`/`frames`
//! files are ignored, since the other three are complete without them). [`open_scene`]
//! turns it into the same [`Scene`] an MVSNet folder gives:
//! * K from PINHOLE / SIMPLE_PINHOLE cameras; cameras with lens distortion are refused
//!   (undistort first with `colmap image_undistorter`);
//! * world-to-camera extrinsics from each image's quaternion and translation;
//! * each image's depth range from its observed sparse points ([`views::depth_range`]);
//! * source views ranked by triangulation angle ([`views::select_views`]);
//! * view ids are COLMAP image ids, output names the image file stems.
//!
//! Pixel convention: K is used as COLMAP stores it, without a half-pixel shift, as
//! PatchmatchNet's `colmap_input.py` does and as COLMAP's own dense code does (it
//! back-projects pixel `(col, row)` with `K⁻¹ (col, row, 1)`).
//!
//! **Out.** [`dense`] writes COLMAP's dense-workspace layout (depth and normal maps in
//! COLMAP's array format, `fusion.cfg`, `patch-match.cfg`) so `colmap stereo_fusion` runs on
//! our depth maps; [`import`] writes the MVSNet layout from a workspace.

pub mod array;
pub mod binary;
pub mod dense;
pub mod import;
pub mod model;
pub mod text;
pub mod views;

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

pub use model::{ColmapModel, ModelFormat, ModelLocation, is_workspace, locate_model};

use crate::error::{Error, Result};
use crate::io::camera::Camera;
use crate::io::scene::{Scene, SceneLayout, ViewEntry};
use views::{ViewScore, camera_center, depth_range, image_pose, intrinsic_matrix, select_views};

/// Most source views kept per image (as many as a PatchmatchNet `pair.txt` lists).
pub const MAX_SOURCES: usize = 10;

fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

fn read_text(path: &Path) -> Result<String> {
    String::from_utf8(read_file(path)?).map_err(|e| Error::format(path, None, format!("not UTF-8 text: {e}")))
}

/// Reads the three model files at `loc` and checks they refer to each other.
pub fn read_model(loc: &ModelLocation) -> Result<ColmapModel> {
    let (cp, ip, pp) = (loc.file("cameras"), loc.file("images"), loc.file("points3D"));
    let model = match loc.format {
        ModelFormat::Binary => ColmapModel {
            cameras: binary::parse_cameras(&read_file(&cp)?, &cp)?,
            images: binary::parse_images(&read_file(&ip)?, &ip)?,
            points: binary::parse_points(&read_file(&pp)?, &pp)?,
        },
        ModelFormat::Text => ColmapModel {
            cameras: text::parse_cameras(&read_text(&cp)?, &cp)?,
            images: text::parse_images(&read_text(&ip)?, &ip)?,
            points: text::parse_points(&read_text(&pp)?, &pp)?,
        },
    };
    model.check_references(&ip, &pp)?;
    Ok(model)
}

/// Writes the three model files into `dir` (created if needed) in `format`, atomically each.
pub fn write_model(model: &ColmapModel, dir: &Path, format: ModelFormat) -> Result<ModelLocation> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let loc = ModelLocation {
        dir: dir.to_path_buf(),
        format,
    };
    let files: [(&str, Vec<u8>); 3] = match format {
        ModelFormat::Binary => [
            ("cameras", binary::encode_cameras(model)),
            ("images", binary::encode_images(model)),
            ("points3D", binary::encode_points(model)),
        ],
        ModelFormat::Text => [
            ("cameras", text::format_cameras(model).into_bytes()),
            ("images", text::format_images(model).into_bytes()),
            ("points3D", text::format_points(model).into_bytes()),
        ],
    };
    for (stem, bytes) in files {
        crate::io::atomic::write_atomic(&loc.file(stem), &bytes)?;
    }
    Ok(loc)
}

/// One registered image as the engine sees it.
#[derive(Clone, Debug)]
pub struct ColmapView {
    pub id: u32,
    pub name: String,
    pub camera: Camera,
    /// World-to-camera rotation and translation in f64.
    pub rotation: views::Mat3,
    pub translation: [f64; 3],
    /// Depth range in f64, before rounding into `camera`.
    pub depth_range: (f64, f64),
}

/// Cameras, depth ranges and ranked sources (with scores) of every registered image.
#[derive(Clone, Debug)]
pub struct ColmapViews {
    pub views: BTreeMap<u32, ColmapView>,
    pub sources: BTreeMap<u32, Vec<(u32, f64)>>,
}

/// Derives [`ColmapViews`] from a model read from `loc`.
pub fn derive_views(model: &ColmapModel, loc: &ModelLocation) -> Result<ColmapViews> {
    let (cp, ip, pp) = (loc.file("cameras"), loc.file("images"), loc.file("points3D"));
    let mut k_of: HashMap<u32, views::Mat3> = HashMap::new();
    let mut views = BTreeMap::new();
    for img in model.images.values() {
        let cam = &model.cameras[&img.camera_id];
        let k = match k_of.get(&cam.id) {
            Some(k) => *k,
            None => {
                let k = intrinsic_matrix(cam, &cp)?;
                k_of.insert(cam.id, k);
                k
            }
        };
        let (r, t) = image_pose(img, &ip)?;
        let (lo, hi) = depth_range(model, img, &r, &t, &pp)?;
        let mut extrinsic = [[0f32; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                extrinsic[i][j] = r[i][j] as f32;
            }
            extrinsic[i][3] = t[i] as f32;
        }
        extrinsic[3][3] = 1.0;
        let camera = Camera {
            extrinsic,
            intrinsic: k.map(|row| row.map(|v| v as f32)),
            depth_min: lo as f32,
            depth_max: hi as f32,
        };
        views.insert(
            img.id,
            ColmapView {
                id: img.id,
                name: img.name.clone(),
                camera,
                rotation: r,
                translation: t,
                depth_range: (lo, hi),
            },
        );
    }
    let centers: BTreeMap<u32, [f64; 3]> = views
        .iter()
        .map(|(id, v)| (*id, camera_center(&v.rotation, &v.translation)))
        .collect();
    let sources = select_views(model, &centers, ViewScore::default(), MAX_SOURCES);
    Ok(ColmapViews { views, sources })
}

/// Output stems of images named `names` (by id): the file stem, or for stems that collide
/// `{path without extension, / as _}_{id}`. Errors if even that collides.
pub fn output_names(names: &BTreeMap<u32, String>, images_file: &Path) -> Result<BTreeMap<u32, String>> {
    let stem = |n: &str| {
        Path::new(n)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| n.to_string())
    };
    let mut count: HashMap<String, usize> = HashMap::new();
    for n in names.values() {
        *count.entry(stem(n)).or_default() += 1;
    }
    let mut out = BTreeMap::new();
    let mut used = HashSet::new();
    for (id, n) in names {
        let s = stem(n);
        let name = if count[&s] == 1 {
            s
        } else {
            let p = Path::new(n);
            let no_ext = p.with_extension("");
            format!("{}_{id}", no_ext.to_string_lossy().replace('/', "_"))
        };
        if !used.insert(name.clone()) {
            return Err(Error::format(
                images_file,
                None,
                format!("two images would both write outputs named `{name}`; rename one"),
            ));
        }
        out.insert(*id, name);
    }
    Ok(out)
}

/// Image files under `dir` (recursively, `/`-separated relative names), for the
/// "not registered" note.
fn image_files(dir: &Path) -> Vec<String> {
    const EXTS: [&str; 7] = ["jpg", "jpeg", "png", "tif", "tiff", "bmp", "webp"];
    let mut out = Vec::new();
    let mut stack = vec![(dir.to_path_buf(), String::new(), 0usize)];
    while let Some((d, prefix, depth)) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else { continue };
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let rel = if prefix.is_empty() {
                name.clone()
            } else {
                format!("{prefix}/{name}")
            };
            let p = e.path();
            if p.is_dir() && depth < 8 {
                stack.push((p, rel, depth + 1));
            } else if p
                .extension()
                .map(|x| EXTS.contains(&x.to_string_lossy().to_lowercase().as_str()))
                .unwrap_or(false)
            {
                out.push(rel);
            }
        }
    }
    out.sort();
    out
}

/// Checks an image exists and has its camera's size.
fn check_image(path: &Path, img: &model::ColmapImage, cam: &model::ColmapCamera, images_file: &Path) -> Result<()> {
    if !path.is_file() {
        return Err(Error::format(
            path,
            None,
            format!(
                "image {} `{}` of {} is missing from images/",
                img.id,
                img.name,
                images_file.display()
            ),
        ));
    }
    let (w, h) = ::image::image_dimensions(path).map_err(|e| Error::format(path, None, format!("cannot read the image size: {e}")))?;
    if (w as u64, h as u64) != (cam.width, cam.height) {
        return Err(Error::format(
            path,
            None,
            format!(
                "image is {w}x{h} but its camera {} in the model is {}x{}",
                cam.id, cam.width, cam.height
            ),
        ));
    }
    Ok(())
}

/// Opens a COLMAP workspace as a [`Scene`]. Every registered image must be in `images/` at
/// its camera's size; image files the model does not register are skipped with a note.
pub fn open_scene(root: &Path) -> Result<Scene> {
    Ok(open_scene_with_views(root)?.0)
}

/// [`open_scene`], also returning the derived views with their source scores.
pub fn open_scene_with_views(root: &Path) -> Result<(Scene, ColmapViews)> {
    let loc = locate_model(root)?;
    let model = read_model(&loc)?;
    let ip = loc.file("images");
    if model.images.is_empty() {
        return Err(Error::format(&ip, None, "the model has no registered image"));
    }
    let derived = derive_views(&model, &loc)?;
    let names = output_names(&model.images.iter().map(|(id, i)| (*id, i.name.clone())).collect(), &ip)?;
    let images_dir = root.join("images");
    let mut views = Vec::with_capacity(model.images.len());
    for (id, img) in &model.images {
        let image_path: PathBuf = images_dir.join(&img.name);
        check_image(&image_path, img, &model.cameras[&img.camera_id], &ip)?;
        views.push(ViewEntry {
            id: *id,
            image_path,
            cam_path: ip.clone(),
            camera: derived.views[id].camera,
            name: names[id].clone(),
            image_name: img.name.clone(),
        });
    }
    let pairs = derived
        .sources
        .iter()
        .map(|(id, s)| (*id, s.iter().map(|(j, _)| *j).collect()))
        .collect();
    let registered: HashSet<&str> = model.images.values().map(|i| i.name.as_str()).collect();
    let skipped: Vec<String> = image_files(&images_dir)
        .into_iter()
        .filter(|n| !registered.contains(n.as_str()))
        .collect();
    let mut notes = Vec::new();
    if !skipped.is_empty() {
        let shown: Vec<&str> = skipped.iter().take(5).map(String::as_str).collect();
        notes.push(format!(
            "{} image(s) in {} are not registered in the COLMAP model and are skipped: {}{}",
            skipped.len(),
            images_dir.display(),
            shown.join(", "),
            if skipped.len() > shown.len() { ", ..." } else { "" }
        ));
    }
    Ok((
        Scene {
            root: root.to_path_buf(),
            views,
            pairs,
            layout: SceneLayout::Colmap(loc),
            notes,
        },
        derived,
    ))
}
