//! The in-memory COLMAP sparse model (cameras, registered images, 3-D points)
//! and where it lives in a workspace.
//!
//! Both COLMAP 3.x models and 4.x ones are read: 4.x adds `rigs` and `frames`
//! files but keeps `cameras`, `images` (each registered image with its own
//! `cam_from_world` pose) and `points3D` in the 3.x layout, so those three are
//! complete and the extra files are ignored.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

use crate::error::{Error, Result};

/// The camera models COLMAP defines: (model id, name, number of parameters).
/// Only the first two have no lens distortion.
pub const CAMERA_MODELS: [(i32, &str, usize); 12] = [
    (0, "SIMPLE_PINHOLE", 3),
    (1, "PINHOLE", 4),
    (2, "SIMPLE_RADIAL", 4),
    (3, "RADIAL", 5),
    (4, "OPENCV", 8),
    (5, "OPENCV_FISHEYE", 8),
    (6, "FULL_OPENCV", 12),
    (7, "FOV", 5),
    (8, "SIMPLE_RADIAL_FISHEYE", 4),
    (9, "RADIAL_FISHEYE", 5),
    (10, "THIN_PRISM_FISHEYE", 12),
    (11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
];

/// `(name, parameter count)` of a COLMAP camera model id.
pub fn camera_model_by_id(id: i32) -> Option<(&'static str, usize)> {
    CAMERA_MODELS.iter().find(|m| m.0 == id).map(|m| (m.1, m.2))
}

/// `(id, parameter count)` of a COLMAP camera model name.
pub fn camera_model_by_name(name: &str) -> Option<(i32, usize)> {
    CAMERA_MODELS.iter().find(|m| m.1 == name).map(|m| (m.0, m.2))
}

/// Point id COLMAP's binary format writes for a 2-D point without a 3-D point (`-1` in text).
pub const INVALID_POINT3D_ID: u64 = u64::MAX;

/// One camera (intrinsics) of `cameras.bin|txt`.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    /// COLMAP model id (see [`CAMERA_MODELS`]).
    pub model_id: i32,
    pub width: u64,
    pub height: u64,
    pub params: Vec<f64>,
}

impl ColmapCamera {
    /// The model's name, e.g. `PINHOLE`.
    pub fn model_name(&self) -> &'static str {
        camera_model_by_id(self.model_id).map(|m| m.0).unwrap_or("UNKNOWN")
    }
}

/// One observation of an image: pixel position and the 3-D point it belongs to, if any.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point2D {
    pub xy: [f64; 2],
    pub point3d_id: Option<u64>,
}

/// One registered image of `images.bin|txt`.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    pub id: u32,
    /// World-to-camera rotation as a quaternion `(qw, qx, qy, qz)`.
    pub qvec: [f64; 4],
    /// World-to-camera translation.
    pub tvec: [f64; 3],
    pub camera_id: u32,
    /// Path of the image relative to the workspace's `images/` folder (`/`-separated).
    pub name: String,
    pub points2d: Vec<Point2D>,
}

/// One 3-D point of `points3D.bin|txt`.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapPoint {
    pub id: u64,
    pub xyz: [f64; 3],
    pub color: [u8; 3],
    pub error: f64,
    /// `(image id, index into that image's points2d)` per observation.
    pub track: Vec<(u32, u32)>,
}

/// A whole sparse model, each part keyed by its id (so iteration order is fixed).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColmapModel {
    pub cameras: BTreeMap<u32, ColmapCamera>,
    pub images: BTreeMap<u32, ColmapImage>,
    pub points: BTreeMap<u64, ColmapPoint>,
}

/// Binary (`.bin`) or text (`.txt`) files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelFormat {
    Binary,
    Text,
}

impl ModelFormat {
    /// The file extension, without the dot.
    pub fn ext(self) -> &'static str {
        match self {
            ModelFormat::Binary => "bin",
            ModelFormat::Text => "txt",
        }
    }
}

/// The three files every model has, without extension.
pub const MODEL_FILES: [&str; 3] = ["cameras", "images", "points3D"];
/// The files COLMAP 4.x adds (read by nothing here; copied along with the model).
pub const MODEL_FILES_4X: [&str; 2] = ["rigs", "frames"];

/// A model folder and its format.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelLocation {
    pub dir: PathBuf,
    pub format: ModelFormat,
}

impl ModelLocation {
    /// `dir/{stem}.{bin|txt}`.
    pub fn file(&self, stem: &str) -> PathBuf {
        self.dir.join(format!("{stem}.{}", self.format.ext()))
    }
}

/// Whether `root` looks like a COLMAP workspace: `images/` and `sparse/` folders.
pub fn is_workspace(root: &Path) -> bool {
    root.join("images").is_dir() && root.join("sparse").is_dir()
}

/// Finds the model of a workspace: `sparse/` itself or `sparse/0/`, in the binary format
/// when its three files are there, else the text format. The error lists what is missing.
pub fn locate_model(root: &Path) -> Result<ModelLocation> {
    let sparse = root.join("sparse");
    for dir in [sparse.clone(), sparse.join("0")] {
        for format in [ModelFormat::Binary, ModelFormat::Text] {
            let loc = ModelLocation { dir: dir.clone(), format };
            if MODEL_FILES.iter().all(|f| loc.file(f).is_file()) {
                return Ok(loc);
            }
        }
    }
    Err(Error::format(
        &sparse,
        None,
        "no COLMAP model: expected cameras, images and points3D (all .bin or all .txt) \
         in sparse/ or sparse/0/",
    ))
}

/// Checks an image name from a model before it is used to build paths: relative, no `..`,
/// no empty parts, no NUL or backslash.
pub fn check_image_name(name: &str) -> std::result::Result<(), String> {
    if name.is_empty() {
        return Err("empty image name".into());
    }
    if name.contains('\0') || name.contains('\\') {
        return Err(format!("image name `{}` holds a NUL or a backslash", name.escape_debug()));
    }
    let p = Path::new(name);
    let clean = p.components().all(|c| matches!(c, Component::Normal(_)));
    if !clean || name.starts_with('/') || name.ends_with('/') || name.contains("//") {
        return Err(format!(
            "image name `{}` must be a plain relative path under images/ (no `..`, `.` or leading `/`)",
            name.escape_debug()
        ));
    }
    Ok(())
}

impl ColmapModel {
    /// Checks the parts refer to each other: every image's camera exists and every observed
    /// point id exists in `points3D`. `images_file`/`points_file` name the files in errors.
    pub fn check_references(&self, images_file: &Path, points_file: &Path) -> Result<()> {
        for img in self.images.values() {
            if !self.cameras.contains_key(&img.camera_id) {
                return Err(Error::format(
                    images_file,
                    None,
                    format!(
                        "image {} ({}) uses camera {}, which the model's cameras file does not hold",
                        img.id, img.name, img.camera_id
                    ),
                ));
            }
            if let Some(pid) = img
                .points2d
                .iter()
                .filter_map(|p| p.point3d_id)
                .find(|pid| !self.points.contains_key(pid))
            {
                return Err(Error::format(
                    points_file,
                    None,
                    format!(
                        "image {} ({}) observes 3-D point {pid}, which this file does not hold",
                        img.id, img.name
                    ),
                ));
            }
        }
        Ok(())
    }
}
