//! Training views with the frozen backbone's output, computed once on the
//! GPU and cached on disk, so a training step runs only the head.
//!
//! A cache file `DIR/cache/{scene}-{key}/{id:08}.safetensors` holds the
//! stage-1 depth `[H/2, W/2]`, PatchmatchNet's refined depth and the
//! confidence `[H, W]`. The key hashes everything the result depends on:
//! the scene's image and camera bytes, the source views, the backbone's
//! weights and the control flow. A file whose key differs is recomputed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::engine::{Engine, ImageInput};
use crate::error::{Error, Result};
use crate::eval::read_mask;
use crate::io::camera::Camera;
use crate::io::checkpoint::StateDict;
use crate::io::pfm::read_pfm;
use crate::io::safetensors_io::{load_safetensors_with_metadata, save_safetensors};
use crate::io::scene::Scene;
use crate::tensor::HostTensor;

/// One training (or validation) view: network input, backbone output and ground truth.
#[derive(Clone, Debug)]
pub struct ViewData {
    /// Scene folder and view id, for messages.
    pub scene: PathBuf,
    pub id: u32,
    /// [3, H, W] in [0, 1].
    pub image: HostTensor,
    /// Backbone stage-1 depth [H/2, W/2].
    pub stage1: HostTensor,
    /// PatchmatchNet's refined depth and its confidence, [H, W] (for comparisons).
    pub pm_depth: HostTensor,
    pub confidence: HostTensor,
    /// Ground truth depth [H, W] and validity (1 / 0).
    pub depth_gt: HostTensor,
    pub mask: HostTensor,
    pub depth_min: f32,
    pub depth_max: f32,
}

pub use crate::hash::{FNV_OFFSET, fnv1a};

/// The content hash of a file, read once per scene however many views use it.
fn file_hash(path: &Path, seen: &mut BTreeMap<PathBuf, u64>) -> Result<u64> {
    if let Some(h) = seen.get(path) {
        return Ok(*h);
    }
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let h = fnv1a(&bytes, FNV_OFFSET);
    seen.insert(path.to_path_buf(), h);
    Ok(h)
}

/// Hash of a set of weights (names, shapes and values), for cache keys.
pub fn weights_hash(tensors: &BTreeMap<String, HostTensor>) -> u64 {
    let mut h = FNV_OFFSET;
    for (k, t) in tensors {
        h = fnv1a(k.as_bytes(), h);
        for d in &t.shape {
            h = fnv1a(&d.to_le_bytes(), h);
        }
        h = fnv1a(bytemuck::cast_slice(&t.data), h);
    }
    h
}

/// The ground-truth file of view `id`: `depth_gt/{id:08}.pfm`.
pub fn ground_truth_path(scene: &Path, id: u32) -> PathBuf {
    scene.join("depth_gt").join(format!("{id:08}.pfm"))
}

/// The top-left `cw×ch` window of a `[C, H, W]` or `[H, W]` tensor. Cropping
/// from the top-left keeps a pinhole camera's intrinsics unchanged.
pub fn crop_top_left(t: &HostTensor, ch: usize, cw: usize) -> HostTensor {
    let n = t.shape.len();
    let (h, w) = (t.shape[n - 2], t.shape[n - 1]);
    if (h, w) == (ch, cw) {
        return t.clone();
    }
    let planes: usize = t.shape[..n - 2].iter().product();
    let mut data = Vec::with_capacity(planes * ch * cw);
    for p in 0..planes {
        for y in 0..ch {
            let row = p * h * w + y * w;
            data.extend_from_slice(&t.data[row..row + cw]);
        }
    }
    let mut shape = t.shape[..n - 2].to_vec();
    shape.extend([ch, cw]);
    HostTensor::new(shape, data)
}

/// The largest multiple of 8 not above `v` (training views must be multiples of 8).
fn floor8(v: usize) -> usize {
    v / 8 * 8
}

/// Ground truth of view `id`: `depth_gt/{id:08}.pfm` (required) and
/// `mask/{id:08}.png` (optional; without it, valid = finite and > 0).
pub fn load_ground_truth(scene: &Path, id: u32, w: usize, h: usize) -> Result<(HostTensor, HostTensor)> {
    let gt_path = ground_truth_path(scene, id);
    if !gt_path.is_file() {
        return Err(Error::Invalid(format!(
            "{}: no ground truth for view {id} ({} is missing); training scenes need depth_gt/, as `ddlmvs synth` writes",
            scene.display(),
            gt_path.display()
        )));
    }
    let (gw, gh, gt) = read_pfm(&gt_path)?;
    if (gw, gh) != (w, h) {
        return Err(Error::format(
            &gt_path,
            None,
            format!("ground truth is {gw}x{gh}, the image {w}x{h}"),
        ));
    }
    let mask_path = scene.join("mask").join(format!("{id:08}.png"));
    let valid: Vec<f32> = if mask_path.is_file() {
        let (mw, mh, m) = read_mask(&mask_path)?;
        if (mw, mh) != (w, h) {
            return Err(Error::format(&mask_path, None, format!("mask is {mw}x{mh}, the image {w}x{h}")));
        }
        m.iter()
            .zip(&gt)
            .map(|(&v, &d)| (v && d.is_finite() && d > 0.0) as u8 as f32)
            .collect()
    } else {
        gt.iter().map(|&d| (d.is_finite() && d > 0.0) as u8 as f32).collect()
    };
    // invalid pixels get a finite GT so that no NaN reaches the loss (they are masked out)
    let gt: Vec<f32> = gt.iter().zip(&valid).map(|(&d, &v)| if v > 0.5 { d } else { 0.0 }).collect();
    Ok((HostTensor::new(vec![h, w], gt), HostTensor::new(vec![h, w], valid)))
}

/// Every view of `scene_dir` that has ground truth and at least one source
/// view, with the backbone's maps from the cache under `cache_root` (computed
/// and written when missing or stale). `progress(done, total, cached)`.
///
/// Views without a ground-truth file serve only as source views (the
/// Middlebury layout has ground truth for two of seven views); a scene with
/// none at all is refused. Views whose size is not a multiple of 8 are
/// cropped to one from the top-left (sources, ground truth and mask alike),
/// which leaves the cameras unchanged.
pub fn load_scene_views(
    engine: &Engine,
    scene_dir: &Path,
    cache_root: &Path,
    src_views: usize,
    backbone_hash: u64,
    progress: &mut dyn FnMut(usize, usize, bool),
) -> Result<Vec<ViewData>> {
    let scene = Scene::open(scene_dir)?;
    if !scene_dir.join("depth_gt").is_dir() {
        return Err(Error::Invalid(format!(
            "{}: no depth_gt/ folder; training and validation scenes need ground truth (e.g. from `ddlmvs synth`)",
            scene_dir.display()
        )));
    }
    let refs = views_with_ground_truth(&scene, scene_dir, src_views)?;
    let mut cache = SceneCache {
        engine,
        scene: &scene,
        scene_dir,
        dir: scene_cache_dir(cache_root, scene_dir),
        backbone_hash,
        hashes: BTreeMap::new(),
    };
    let mut out = Vec::with_capacity(refs.len());
    for (i, (id, srcs)) in refs.iter().enumerate() {
        let (view, hit) = cache.load_view(*id, srcs)?;
        out.push(view);
        progress(i + 1, refs.len(), hit);
    }
    Ok(out)
}

/// `cache_root/{scene}-{hash of its canonical path}`.
fn scene_cache_dir(cache_root: &Path, scene_dir: &Path) -> PathBuf {
    let canonical = scene_dir.canonicalize().unwrap_or_default();
    let name = canonical
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scene".into());
    cache_root.join(format!(
        "{name}-{:08x}",
        fnv1a(canonical.to_string_lossy().as_bytes(), FNV_OFFSET) as u32
    ))
}

/// The reference views of `scene` with source views (the first `src_views` of each) and a
/// ground-truth file; errors when there are none.
pub(crate) fn views_with_ground_truth(scene: &Scene, scene_dir: &Path, src_views: usize) -> Result<Vec<(u32, Vec<u32>)>> {
    let refs: Vec<(u32, Vec<u32>)> = scene
        .pairs
        .iter()
        .filter(|(_, s)| !s.is_empty())
        .map(|(r, s)| (*r, s.iter().take(src_views).copied().collect()))
        .collect();
    if refs.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: pair.txt lists no view with source views",
            scene_dir.display()
        )));
    }
    let listed = refs.len();
    let refs: Vec<(u32, Vec<u32>)> = refs
        .into_iter()
        .filter(|(r, _)| ground_truth_path(scene_dir, *r).is_file())
        .collect();
    if refs.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: none of the {listed} views with source views has a ground-truth file in depth_gt/ ({} is missing, for one)",
            scene_dir.display(),
            ground_truth_path(scene_dir, scene.pairs.first().map(|p| p.0).unwrap_or(0)).display()
        )));
    }
    Ok(refs)
}

/// One scene's views and their cache folder, with the file hashes computed so far.
struct SceneCache<'a> {
    engine: &'a Engine,
    scene: &'a Scene,
    scene_dir: &'a Path,
    dir: PathBuf,
    backbone_hash: u64,
    hashes: BTreeMap<PathBuf, u64>,
}

impl SceneCache<'_> {
    /// The cache key of reference `id` with sources `srcs`: the backbone, the control flow
    /// and the bytes of every image and camera involved.
    fn key(&mut self, id: u32, srcs: &[u32]) -> Result<String> {
        let mut key = fnv1a(&self.backbone_hash.to_le_bytes(), FNV_OFFSET);
        key = fnv1a(
            format!("prop3={};jitter=0.5;", self.engine.config.network.propagate_stage3_first).as_bytes(),
            key,
        );
        for v in std::iter::once(&id).chain(srcs) {
            let e = self
                .scene
                .view(*v)
                .ok_or_else(|| Error::Invalid(format!("{}: view {v} has no entry", self.scene_dir.display())))?;
            key = fnv1a(&file_hash(&e.image_path, &mut self.hashes)?.to_le_bytes(), key);
            key = fnv1a(&file_hash(&e.cam_path, &mut self.hashes)?.to_le_bytes(), key);
        }
        Ok(format!("{key:016x}"))
    }

    /// View `id` with its backbone maps (from the cache, or computed and cached) and ground
    /// truth, cropped to a multiple of 8; and whether the cache held the maps.
    fn load_view(&mut self, id: u32, srcs: &[u32]) -> Result<(ViewData, bool)> {
        let key = self.key(id, srcs)?;
        let path = self.dir.join(format!("{id:08}.safetensors"));
        let (full, cam) = self.scene.load_network_image(id, None)?;
        let (fh, fw) = (full.shape[1], full.shape[2]);
        let (h, w) = (floor8(fh), floor8(fw));
        if h < 16 || w < 16 {
            return Err(Error::Invalid(format!(
                "{}: view {id} is {fw}x{fh}; training views must be at least 16x16",
                self.scene_dir.display()
            )));
        }
        let image = crop_top_left(&full, h, w);
        let cached = read_cache(&path, &key, h, w);
        let hit = cached.is_some();
        let [stage1, pm_depth, confidence] = match cached {
            Some(m) => m,
            None => {
                let maps = self.backbone_maps(&image, cam, srcs)?;
                self.write(&path, &key, &maps)?;
                maps
            }
        };
        let (depth_gt, mask) = load_ground_truth(self.scene_dir, id, fw, fh)?;
        let (depth_gt, mask) = (crop_top_left(&depth_gt, h, w), crop_top_left(&mask, h, w));
        let view = ViewData {
            scene: self.scene_dir.to_path_buf(),
            id,
            image,
            stage1,
            pm_depth,
            confidence,
            depth_gt,
            mask,
            depth_min: cam.depth_min,
            depth_max: cam.depth_max,
        };
        Ok((view, hit))
    }

    /// The backbone's maps of the reference `image` (already cropped) with sources `srcs`
    /// cropped alike.
    fn backbone_maps(&self, image: &HostTensor, camera: Camera, srcs: &[u32]) -> Result<[HostTensor; 3]> {
        let (h, w) = (image.shape[1], image.shape[2]);
        let engine = self.engine;
        let reference = engine.prepare(&ImageInput {
            image: image.clone(),
            camera,
        })?;
        let mut prepared = Vec::new();
        for s in srcs {
            let (img, c) = self.scene.load_network_image(*s, None)?;
            // a source of another size is left for the engine to refuse with its message
            let img = if img.shape[1] >= h && img.shape[2] >= w {
                crop_top_left(&img, h, w)
            } else {
                img
            };
            prepared.push(engine.prepare(&ImageInput { image: img, camera: c })?);
        }
        engine.backbone_maps(&reference, &prepared.iter().collect::<Vec<_>>())
    }

    /// Writes `maps` to the cache file `path` under `key`.
    fn write(&self, path: &Path, key: &str, maps: &[HostTensor; 3]) -> Result<()> {
        std::fs::create_dir_all(&self.dir).map_err(|e| Error::io(&self.dir, e))?;
        let mut sd = StateDict::new();
        for (n, t) in ["stage1", "pm_depth", "confidence"].iter().zip(maps) {
            sd.insert(*n, t.clone());
        }
        let mut meta = BTreeMap::new();
        meta.insert("key".to_string(), key.to_string());
        save_safetensors(path, &sd, Some(&meta))
    }
}

/// The cached maps when the file exists, carries `key` and has the right shapes.
fn read_cache(path: &Path, key: &str, h: usize, w: usize) -> Option<[HostTensor; 3]> {
    let (sd, meta) = load_safetensors_with_metadata(path).ok()?;
    if meta.get("key").map(String::as_str) != Some(key) {
        return None;
    }
    let get = |n: &str, shape: &[usize]| {
        sd.get(n)
            .filter(|t| t.shape == shape && t.data.iter().all(|v| v.is_finite()))
            .cloned()
    };
    Some([
        get("stage1", &[h / 2, w / 2])?,
        get("pm_depth", &[h, w])?,
        get("confidence", &[h, w])?,
    ])
}
