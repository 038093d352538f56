//! Training data of the whole network (`ddlmvs train --full`, issue 19): every
//! view of a scene with ground truth, its source views' images and cameras, and
//! batches of crops laid out as the original's loader does (image pyramid's
//! stage 0, per-stage projection matrices, ground truth and mask nearest-
//! downsampled per stage), in the head's training units.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::camera::Camera;
use crate::io::scene::Scene;
use crate::model::projection::projection_f32;
use crate::tensor::HostTensor;
use crate::train::cache::{load_ground_truth, views_with_ground_truth};
use crate::train::data::depth_scale_for;
use crate::train::full_step::FullInputs;
use crate::train::rng::Rng;

/// One reference view with its sources, at the scene's size.
pub struct FullView {
    pub scene: PathBuf,
    pub id: u32,
    /// `[3, H, W]` in the network's input range, the reference first.
    pub images: Vec<HostTensor>,
    pub cameras: Vec<Camera>,
    /// `[H, W]`; invalid pixels hold 0 and mask 0.
    pub depth_gt: HostTensor,
    pub mask: HostTensor,
}

impl FullView {
    fn size(&self) -> (usize, usize) {
        (self.images[0].shape[1], self.images[0].shape[2])
    }
}

/// Every view of `scene_dir` with ground truth and `src_views` source views
/// (views with fewer are left out; a scene with none left is refused).
pub fn load_full_views(scene_dir: &Path, src_views: usize) -> Result<Vec<FullView>> {
    let scene = Scene::open(scene_dir)?;
    let mut out = Vec::new();
    for (id, srcs) in views_with_ground_truth(&scene, scene_dir, src_views)? {
        if srcs.len() < src_views {
            continue;
        }
        let mut ids = vec![id];
        ids.extend(&srcs);
        let (images, cameras): (Vec<_>, Vec<_>) = scene.load_network_views(&ids, None)?.into_iter().unzip();
        let (h, w) = (images[0].shape[1], images[0].shape[2]);
        let (depth_gt, mask) = load_ground_truth(scene_dir, id, w, h)?;
        out.push(FullView {
            scene: scene_dir.to_path_buf(),
            id,
            images,
            cameras,
            depth_gt,
            mask,
        });
    }
    if out.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no view with ground truth has {src_views} source views; lower --src-views",
            scene_dir.display()
        )));
    }
    Ok(out)
}

/// `t [C, H, W]` (or `[H, W]`) cropped to `(ch, cw)` at `(y0, x0)`, values times `k`.
fn crop(t: &HostTensor, (y0, x0): (usize, usize), (ch, cw): (usize, usize), k: f32) -> Vec<f32> {
    let (h, w) = (t.shape[t.shape.len() - 2], t.shape[t.shape.len() - 1]);
    let planes = t.data.len() / (h * w);
    let mut out = Vec::with_capacity(planes * ch * cw);
    for p in 0..planes {
        for y in y0..y0 + ch {
            out.extend(t.data[(p * h + y) * w + x0..][..cw].iter().map(|v| v * k));
        }
    }
    out
}

/// Every `2^s`-th pixel of an `[h, w]` plane (nearest, as `F.interpolate` by 2^-s).
fn nearest(plane: &[f32], (h, w): (usize, usize), s: usize) -> Vec<f32> {
    let f = 1 << s;
    (0..h / f).flat_map(|y| (0..w / f).map(move |x| plane[y * f * w + x * f])).collect()
}

/// The camera of a crop at `(y0, x0)` in units scaled by `k` (translation and depth range).
fn cropped_camera(c: &Camera, (y0, x0): (usize, usize), k: f32) -> Camera {
    let mut cam = *c;
    cam.intrinsic[0][2] -= x0 as f32;
    cam.intrinsic[1][2] -= y0 as f32;
    for row in cam.extrinsic.iter_mut().take(3) {
        row[3] *= k;
    }
    cam.depth_min *= k;
    cam.depth_max *= k;
    cam
}

/// A batch of `b` crops of `(ch, cw)` from views `pick` chooses, each at a
/// random window (the same for all its views), in training units.
pub fn full_batch(
    views: &[FullView],
    b: usize,
    (ch, cw): (usize, usize),
    rng: &mut Rng,
    pick: &mut dyn FnMut(&mut Rng) -> usize,
) -> Result<FullInputs> {
    let nv = views[0].images.len();
    let (mut imgs, mut proj) = (Vec::new(), [Vec::new(), Vec::new(), Vec::new()]);
    let (mut dmin, mut dmax) = (Vec::new(), Vec::new());
    let mut truth: [(Vec<f32>, Vec<f32>); 4] = Default::default();
    for _ in 0..b {
        let v = &views[pick(rng)];
        let (h, w) = v.size();
        if ch > h || cw > w || v.images.len() != nv {
            return Err(Error::Invalid(format!(
                "{} view {}: {w}x{h} with {} views cannot give a {cw}x{ch} crop of {nv} views",
                v.scene.display(),
                v.id,
                v.images.len()
            )));
        }
        let at = (rng.below(h - ch + 1), rng.below(w - cw + 1));
        let k = depth_scale_for(v.cameras[0].depth_min, v.cameras[0].depth_max);
        for (img, cam) in v.images.iter().zip(&v.cameras) {
            imgs.extend(crop(img, at, (ch, cw), 1.0));
            let c = cropped_camera(cam, at, k);
            for (s, p) in proj.iter_mut().enumerate() {
                p.extend(projection_f32(&c, s + 1).iter().flatten());
            }
        }
        let c0 = cropped_camera(&v.cameras[0], at, k);
        dmin.push(c0.depth_min);
        dmax.push(c0.depth_max);
        let (gt, mask) = (crop(&v.depth_gt, at, (ch, cw), k), crop(&v.mask, at, (ch, cw), 1.0));
        for (s, t) in truth.iter_mut().enumerate() {
            t.0.extend(nearest(&gt, (ch, cw), s));
            t.1.extend(nearest(&mask, (ch, cw), s));
        }
    }
    Ok(FullInputs {
        b,
        views: nv,
        h: ch,
        w: cw,
        imgs,
        proj,
        depth_min: dmin,
        depth_max: dmax,
        truth,
    })
}
