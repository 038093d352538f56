//! Depth maps on disk in PatchmatchNet's layout, next to a scene:
//!
//! ```text
//! DIR/depth_est/{name}.pfm    depth
//! DIR/confidence/{name}.pfm   photometric confidence (reference views only)
//! ```
//!
//! `{name}` is the view's output name ([`crate::io::scene::ViewEntry::name`]): `{id:08}`
//! for an MVSNet scene, the image's file stem for a COLMAP workspace.
//!
//! Each depth map must have its image's size, or the size PatchmatchNet's loader
//! (`infer --max-dim N`, SPEC 1.3 step 1) gives that image for `N = max(width,
//! height)` of the depth map; then K is scaled the same way and the colours come
//! from the resized image. Anything else is refused, naming the depth file.
//!
//! Colours: the network input image (`float32(uint8) / 255`, resized as above)
//! times 255, truncated to uint8 — PatchmatchNet's `eval.py`.
//!
//! Non-finite depth or confidence values are refused (naming the file) unless
//! `nonfinite_as_invalid` is set; then they are invalid pixels and the count is
//! reported by the fuser.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::DepthView;
use crate::error::{Error, Result};
use crate::io::camera::Camera;
use crate::io::pfm::read_pfm;
use crate::io::scene::{Scene, scale_camera};

pub struct DepthDir<'a> {
    pub scene: &'a Scene,
    pub root: PathBuf,
    pub nonfinite_as_invalid: bool,
    /// Recently loaded source views (bounded, so host memory does not grow with the scene).
    cache: VecDeque<(u32, Arc<DepthView>)>,
    pub cache_views: usize,
}

impl<'a> DepthDir<'a> {
    pub fn new(scene: &'a Scene, root: &Path) -> Self {
        DepthDir {
            scene,
            root: root.to_path_buf(),
            nonfinite_as_invalid: false,
            cache: VecDeque::new(),
            cache_views: 12,
        }
    }

    /// The view's output name (`{id:08}` for a view the scene does not hold).
    fn name(&self, id: u32) -> String {
        self.scene.view(id).map(|v| v.name.clone()).unwrap_or_else(|| format!("{id:08}"))
    }
    pub fn depth_path(&self, id: u32) -> PathBuf {
        self.root.join("depth_est").join(format!("{}.pfm", self.name(id)))
    }
    pub fn confidence_path(&self, id: u32) -> PathBuf {
        self.root.join("confidence").join(format!("{}.pfm", self.name(id)))
    }

    fn read_map(&self, path: &Path, id: u32, what: &str) -> Result<(usize, usize, Vec<f32>)> {
        if !path.is_file() {
            return Err(Error::format(
                path,
                None,
                format!(
                    "{what} map of view {id} is missing ({} lists the view)",
                    self.scene.pairs_file().display()
                ),
            ));
        }
        let (w, h, data) = read_pfm(path)?;
        let bad = data.iter().filter(|v| !v.is_finite()).count();
        if bad > 0 && !self.nonfinite_as_invalid {
            let first = data.iter().position(|v| !v.is_finite()).unwrap();
            return Err(Error::format(
                path,
                None,
                format!(
                    "{bad} non-finite {what} values (first at column {}, row {}); \
                     pass --nonfinite-as-invalid to fuse them as invalid pixels",
                    first % w,
                    first / w
                ),
            ));
        }
        Ok((w, h, data))
    }

    /// The camera at the depth map's size, and the `max_dim` that resizes the image to it.
    fn camera_for(&self, id: u32, depth_path: &Path, w: usize, h: usize) -> Result<(Camera, Option<u32>)> {
        let v = self
            .scene
            .view(id)
            .ok_or_else(|| Error::Invalid(format!("view {id} is not part of the scene at {}", self.scene.root.display())))?;
        let (iw, ih) = ::image::image_dimensions(&v.image_path)
            .map_err(|e| Error::format(&v.image_path, None, format!("cannot read the image size: {e}")))?;
        let (iw, ih) = (iw as usize, ih as usize);
        if (iw, ih) == (w, h) {
            return Ok((v.camera, None));
        }
        let md = w.max(h);
        let big = iw.max(ih);
        if big > md {
            let r = md as f64 / big as f64;
            if ((r * iw as f64) as usize, (r * ih as f64) as usize) == (w, h) {
                return Ok((scale_camera(&v.camera, iw, ih, w, h), Some(md as u32)));
            }
        }
        Err(Error::format(
            depth_path,
            None,
            format!(
                "depth map is {w}x{h} but the image {} is {iw}x{ih}; fusion needs depth maps at the image size \
                 or at the size `infer --max-dim` gives it",
                v.image_path.display()
            ),
        ))
    }

    /// A reference view: depth, confidence, colours and the camera at the depth size.
    pub fn reference(&mut self, id: u32) -> Result<DepthView> {
        let dp = self.depth_path(id);
        let (w, h, depth) = self.read_map(&dp, id, "depth")?;
        let cp = self.confidence_path(id);
        let (cw, ch, confidence) = self.read_map(&cp, id, "confidence")?;
        if (cw, ch) != (w, h) {
            return Err(Error::format(
                &cp,
                None,
                format!("confidence map is {cw}x{ch} but the depth map {} is {w}x{h}", dp.display()),
            ));
        }
        let (_, max_dim) = self.camera_for(id, &dp, w, h)?;
        let (img, camera) = self.scene.load_network_image(id, max_dim)?;
        if img.shape[1..] != [h, w] {
            return Err(Error::format(
                &dp,
                None,
                format!("depth map is {w}x{h} but the image loads as {:?}", &img.shape[1..]),
            ));
        }
        Ok(DepthView {
            confidence,
            colors: rgb8_of_planes(&img.data, w * h),
            ..depth_only(&dp, camera, (w, h), depth)
        })
    }

    /// A source view (depth and camera only), from a small cache.
    pub fn source(&mut self, id: u32) -> Result<Arc<DepthView>> {
        if let Some((_, v)) = self.cache.iter().find(|(i, _)| *i == id) {
            return Ok(v.clone());
        }
        let dp = self.depth_path(id);
        let (w, h, depth) = self.read_map(&dp, id, "depth")?;
        let (camera, _) = self.camera_for(id, &dp, w, h)?;
        let v = Arc::new(depth_only(&dp, camera, (w, h), depth));
        if self.cache_views > 0 {
            if self.cache.len() >= self.cache_views {
                self.cache.pop_front();
            }
            self.cache.push_back((id, v.clone()));
        }
        Ok(v)
    }
}

/// A view with its depth map and camera only (what a source view needs),
/// named after its depth file.
fn depth_only(depth_path: &Path, camera: Camera, (width, height): (usize, usize), depth: Vec<f32>) -> DepthView {
    DepthView {
        name: depth_path.display().to_string(),
        camera,
        width,
        height,
        depth,
        confidence: Vec::new(),
        colors: Vec::new(),
    }
}

/// Interleaved 8-bit RGB of a planar [3, n] image in [0, 1].
fn rgb8_of_planes(planes: &[f32], n: usize) -> Vec<u8> {
    let mut colors = vec![0u8; 3 * n];
    for c in 0..3 {
        for p in 0..n {
            // `as` truncates (and saturates), like numpy's astype(uint8) on [0, 255]
            colors[3 * p + c] = (planes[c * n + p] * 255.0) as u8;
        }
    }
    colors
}
