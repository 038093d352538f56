//! A scene directory: the MVSNet layout
//!
//! ```text
//! <root>/images/{id:08}.jpg | .png
//! <root>/cams/{id:08}_cam.txt
//! <root>/pair.txt
//! ```
//!
//! or a COLMAP workspace (`images/` and `sparse/` or `sparse/0/`, without `pair.txt`; see
//! [`crate::io::colmap`]), which gives the same [`Scene`]: cameras, depth ranges and source
//! views derived from the sparse model, view ids = COLMAP image ids. Finding the views of
//! each layout is [`crate::io::open`]; this file is the scene itself and its images.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::camera::Camera;
use crate::io::image::{RgbImage, hwc_to_chw, load_rgb, resize_linear_cv, resize_linear_cv_f32, to_chw_f32, to_hwc_f32};
use crate::tensor::HostTensor;

/// One view of a scene.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewEntry {
    pub id: u32,
    pub image_path: PathBuf,
    /// The file that holds the view's camera: its `cam.txt`, or the COLMAP `images` file
    /// (which holds its pose).
    pub cam_path: PathBuf,
    pub camera: Camera,
    /// Output name stem: `{id:08}` in the MVSNet layout (the image's own stem there), the
    /// image's file stem in a COLMAP workspace (`IMG_0042` for `IMG_0042.jpg`; images whose
    /// stems collide get `{path with / as _}_{id}`).
    pub name: String,
    /// The image's path under `images/`, `/`-separated (COLMAP's image name).
    pub image_name: String,
}

/// Where a scene's cameras and view selection come from.
#[derive(Clone, Debug, PartialEq)]
pub enum SceneLayout {
    /// `cams/*_cam.txt` and `pair.txt`.
    MvsNet,
    /// A COLMAP sparse model.
    Colmap(crate::io::colmap::model::ModelLocation),
    /// A `transforms.json` (instant-ngp / nerfstudio, [`crate::io::transforms`]).
    Transforms(PathBuf),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    pub root: PathBuf,
    /// Every view named in `pair.txt` (as reference or source), sorted by id.
    pub views: Vec<ViewEntry>,
    /// `pair.txt` as read: `(reference id, source ids best first)`, including views with no sources.
    pub pairs: Vec<(u32, Vec<u32>)>,
    pub layout: SceneLayout,
    /// Things worth telling the user that are not errors (e.g. images COLMAP did not register).
    pub notes: Vec<String>,
}

impl Scene {
    /// The file that lists the view selection (`pair.txt`, or the COLMAP `images` file), for messages.
    pub fn pairs_file(&self) -> PathBuf {
        match &self.layout {
            SceneLayout::MvsNet => self.root.join("pair.txt"),
            SceneLayout::Colmap(loc) => loc.file("images"),
            SceneLayout::Transforms(p) if !self.root.join("pair.txt").is_file() => p.clone(),
            SceneLayout::Transforms(_) => self.root.join("pair.txt"),
        }
    }

    pub fn view(&self, id: u32) -> Option<&ViewEntry> {
        self.views.binary_search_by_key(&id, |v| v.id).ok().map(|i| &self.views[i])
    }

    fn view_or_err(&self, id: u32) -> Result<&ViewEntry> {
        self.view(id)
            .ok_or_else(|| Error::Invalid(format!("view {id} is not part of the scene at {}", self.root.display())))
    }

    /// Source ids of reference view `id` from `pair.txt` (best first), if it is a reference.
    pub fn sources_of(&self, id: u32) -> Option<&[u32]> {
        self.pairs.iter().find(|(r, _)| *r == id).map(|(_, s)| s.as_slice())
    }

    /// Decode view `id` and apply PatchmatchNet's loader resize (SPEC §1.3 step 1) on the
    /// uint8 image: if `max(H, W) > max_dim`, resize to `(int(r·W), int(r·H))` with
    /// `r = max_dim / max(H, W)` by OpenCV-style INTER_LINEAR, and scale K accordingly.
    pub fn load_image(&self, id: u32, max_dim: Option<u32>) -> Result<(RgbImage, Camera)> {
        let v = self.view_or_err(id)?;
        let img = load_rgb(&v.image_path)?;
        let Some((nw, nh)) = target_size(&v.image_path, img.width, img.height, max_dim)? else {
            return Ok((img, v.camera));
        };
        let cam = scale_camera(&v.camera, img.width, img.height, nw, nh);
        Ok((resize_linear_cv(&img, nw, nh), cam))
    }

    /// The network input of view `id` exactly as PatchmatchNet's loader makes it:
    /// `float32(uint8) / 255` first, then (if needed) the float INTER_LINEAR resize of
    /// SPEC §1.3 step 1. Returns `[3, H, W]` and the camera with K scaled.
    pub fn load_network_image(&self, id: u32, max_dim: Option<u32>) -> Result<(HostTensor, Camera)> {
        let v = self.view_or_err(id)?;
        let img = load_rgb(&v.image_path)?;
        let Some((nw, nh)) = target_size(&v.image_path, img.width, img.height, max_dim)? else {
            return Ok((to_chw_f32(&img), v.camera));
        };
        let cam = scale_camera(&v.camera, img.width, img.height, nw, nh);
        let resized = resize_linear_cv_f32(&to_hwc_f32(&img), img.width, img.height, 3, nw, nh);
        Ok((hwc_to_chw(&resized, nw, nh, 3), cam))
    }

    /// `(height, width)` [`Scene::load_network_image`] gives view `id`, from the file's header.
    pub fn network_image_size(&self, id: u32, max_dim: Option<u32>) -> Result<(usize, usize)> {
        let v = self.view_or_err(id)?;
        let (w, h) = image::image_dimensions(&v.image_path)
            .map_err(|e| Error::format(&v.image_path, None, format!("cannot read the image size: {e}")))?;
        let (w, h) = (w as usize, h as usize);
        Ok(match target_size(&v.image_path, w, h, max_dim)? {
            Some((nw, nh)) => (nh, nw),
            None => (h, w),
        })
    }

    /// Load several views (e.g. reference + sources) with [`Scene::load_network_image`] and
    /// check they all end up the same size.
    pub fn load_network_views(&self, ids: &[u32], max_dim: Option<u32>) -> Result<Vec<(HostTensor, Camera)>> {
        let mut out = Vec::with_capacity(ids.len());
        let mut sizes = Vec::with_capacity(ids.len());
        for &id in ids {
            let (t, c) = self.load_network_image(id, max_dim)?;
            let (w, h) = (t.shape.get(2).copied().unwrap_or(0), t.shape.get(1).copied().unwrap_or(0));
            sizes.push((self.view_or_err(id)?.image_path.clone(), w, h));
            out.push((t, c));
        }
        check_same_size(&sizes)?;
        Ok(out)
    }
}

/// `Some(new size)` when `max_dim` asks for a reduction, `None` to keep the image as is.
fn target_size(path: &Path, w: usize, h: usize, max_dim: Option<u32>) -> Result<Option<(usize, usize)>> {
    let Some(md) = max_dim else { return Ok(None) };
    if md == 0 {
        return Err(Error::Invalid("max_dim must be positive".into()));
    }
    let big = w.max(h);
    if big <= md as usize {
        return Ok(None);
    }
    let r = md as f64 / big as f64;
    let (nw, nh) = ((r * w as f64) as usize, (r * h as f64) as usize);
    if nw == 0 || nh == 0 {
        return Err(Error::format(
            path,
            None,
            format!("{w}x{h} image would shrink to {nw}x{nh} with max_dim {md}"),
        ));
    }
    Ok(Some((nw, nh)))
}

/// K rows 0 and 1 multiplied by `new/old` (ratio in f64, applied in f32 like numpy).
pub fn scale_camera(cam: &Camera, w: usize, h: usize, new_w: usize, new_h: usize) -> Camera {
    cam.scaled((new_w as f64 / w as f64) as f32, (new_h as f64 / h as f64) as f32)
}

/// All images of one network call must share a size: `(path, width, height)` per view.
/// The error names the first mismatching file and the size it differs from.
pub fn check_same_size(images: &[(PathBuf, usize, usize)]) -> Result<()> {
    let Some((p0, w0, h0)) = images.first() else {
        return Ok(());
    };
    for (p, w, h) in &images[1..] {
        if (w, h) != (w0, h0) {
            return Err(Error::format(
                p,
                None,
                format!(
                    "image is {w}x{h} but {} is {w0}x{h0}: all views of a scene must have the same size",
                    p0.display()
                ),
            ));
        }
    }
    Ok(())
}
