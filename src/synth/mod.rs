//! Synthetic multi-view scenes with exact ground truth.
//!
//! [`render_scene`] generates a procedural scene from a seed ([`world::generate`]),
//! places calibrated pinhole cameras on an arc ([`world::cameras`]) and ray-casts
//! every view on the GPU (shaders/synth/synth_render.wgsl): 8-bit RGB, metric depth
//! along the camera z axis, and a validity mask (pixels that see no surface are
//! invalid). [`SynthScene::write_mvsnet`] writes the MVSNet layout plus
//! `depth_gt/` and `mask/`. [`cpu::render_view_cpu`] is a CPU twin of the kernel.

pub mod cpu;
pub mod photo;
pub mod photometric;
pub mod prng;
pub mod world;

use std::path::Path;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, KernelSpec, Shader};
use crate::io::camera::Camera;
use crate::io::image::{write_gray_png_atomic, write_png_atomic};
use crate::io::pfm::write_pfm;

pub use photo::{PhotoAtlas, PhotoOptions};
pub use photometric::Photometric;
pub use world::{SceneDesc, SynthCamera};

/// What to render.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthParams {
    pub seed: u64,
    pub views: usize,
    pub width: usize,
    pub height: usize,
    /// Vary light direction, intensity and colour from view to view.
    pub lighting_changes: bool,
    /// Photo textures ([`photo::PhotoAtlas::load_dir`]); `None` = procedural textures only.
    pub textures: Option<Arc<PhotoAtlas>>,
    /// How primitives take photo crops (used only with `textures`).
    pub photo: PhotoOptions,
    /// Per-view exposure, white balance, blur, vignetting and noise ([`photometric::apply`]);
    /// `None` (the default) leaves the rendered images as they are.
    pub photometric: Option<Photometric>,
}

impl Default for SynthParams {
    fn default() -> Self {
        SynthParams {
            seed: 0,
            views: 8,
            width: 640,
            height: 480,
            lighting_changes: false,
            textures: None,
            photo: PhotoOptions::default(),
            photometric: None,
        }
    }
}

/// A rendered scene. Per view: RGB (HWC u8), depth along the camera z axis
/// (0 where invalid), mask (true = a surface was hit), and the primitive each
/// pixel sees (index + 1, 0 = none).
#[derive(Clone, Debug, PartialEq)]
pub struct SynthScene {
    pub params: SynthParams,
    pub desc: SceneDesc,
    pub rig: Vec<SynthCamera>,
    pub images: Vec<Vec<u8>>,
    pub depths: Vec<Vec<f32>>,
    pub masks: Vec<Vec<bool>>,
    pub prim_ids: Vec<Vec<u8>>,
    /// MVSNet cameras (world→camera extrinsic, K, depth bounds enclosing the valid GT depths).
    pub cameras: Vec<Camera>,
}

/// Relative margin added on each side of the valid-depth range for `DEPTH_MIN DEPTH_MAX`.
pub const DEPTH_MARGIN: f32 = 0.05;

/// The kernel that renders one view.
pub fn render_kernel(width: usize, height: usize, nprim: usize) -> KernelSpec {
    KernelSpec::new(Shader::SynthRender).u("W", width).u("H", height).u("NPRIM", nprim)
}

/// A scene's primitives and photo atlas on the device, uploaded once for all its views.
struct SceneBuffers {
    prims: crate::gpu::GpuTensor,
    atlas: Arc<crate::gpu::GpuBuffer>,
}

impl SceneBuffers {
    fn upload(gpu: &Gpu, desc: &SceneDesc) -> Self {
        SceneBuffers {
            prims: gpu.upload(&[desc.primitives.len() * world::PRIM_VEC4S * 4], &desc.packed()),
            atlas: match &desc.photos {
                Some(a) => gpu.storage(a.bytes()),
                None => gpu.dummy_storage(),
            },
        }
    }
}

/// Renders camera `cam` of a scene whose buffers are `bufs`: `(rgb, primitive ids, depth)`
/// (the kernel writes `2·W·H` words: packed RGB + id, then depth bits). An image whose
/// output passes one storage binding is rendered in bands of rows, each with the
/// principal point moved up by the band's first row.
fn render_with(gpu: &Gpu, bufs: &SceneBuffers, nprim: usize, cam: &SynthCamera, width: usize, height: usize) -> Result<Rendered> {
    let rows = ((gpu.max_binding_bytes() / (8 * width as u64)) as usize).clamp(1, height);
    let (mut rgb, mut ids, mut depth) = (Vec::new(), Vec::new(), Vec::new());
    for y0 in (0..height).step_by(rows) {
        let bh = rows.min(height - y0);
        let band = SynthCamera {
            cy: cam.cy - y0 as f32,
            ..*cam
        };
        let (r, i, d) = render_band(gpu, (bufs, nprim), &band, (width, bh))?;
        rgb.extend(r);
        ids.extend(i);
        depth.extend(d);
    }
    Ok((rgb, ids, depth))
}

/// A rendered image: packed RGB, primitive ids, depth.
type Rendered = (Vec<u8>, Vec<u8>, Vec<f32>);

/// [`render_with`] of one band of `(width, height)` that fits a binding.
fn render_band(gpu: &Gpu, (bufs, nprim): (&SceneBuffers, usize), cam: &SynthCamera, (width, height): (usize, usize)) -> Result<Rendered> {
    let spec = render_kernel(width, height, nprim);
    let mut list = CommandList::new();
    let u: Vec<f32> = cam.uniform().into_iter().flatten().collect();
    let uni = gpu.uniform(bytemuck::cast_slice(&u));
    let out = gpu.tensor(&[2, height, width]);
    let bindings = vec![
        (&uni).into(),
        (&bufs.prims.buffer).into(),
        (&bufs.atlas).into(),
        (&out.buffer).into(),
    ];
    list.push_kernel(gpu, spec, bindings, width * height, 0);
    gpu.run(&list)?;
    unpack(&gpu.read(&out)?, width * height)
}

/// The scene of `p`'s seed: [`world::generate`], with photo crops when `p.textures` is set.
pub fn scene_desc(p: &SynthParams) -> SceneDesc {
    let mut desc = world::generate(p.seed);
    if let Some(atlas) = &p.textures {
        world::assign_crops(&mut desc, atlas, &p.photo, p.seed);
        desc.photos = Some(atlas.clone());
    }
    desc
}

/// Renders one camera on the GPU: `(rgb, primitive ids, depth)`.
pub fn render_view(gpu: &Gpu, desc: &SceneDesc, cam: &SynthCamera, width: usize, height: usize) -> Result<(Vec<u8>, Vec<u8>, Vec<f32>)> {
    render_with(gpu, &SceneBuffers::upload(gpu, desc), desc.primitives.len(), cam, width, height)
}

fn unpack(words: &[f32], n: usize) -> Result<(Vec<u8>, Vec<u8>, Vec<f32>)> {
    let mut rgb = vec![0u8; n * 3];
    let mut ids = vec![0u8; n];
    for i in 0..n {
        let w = words[i].to_bits();
        rgb[i * 3] = w as u8;
        rgb[i * 3 + 1] = (w >> 8) as u8;
        rgb[i * 3 + 2] = (w >> 16) as u8;
        ids[i] = (w >> 24) as u8;
    }
    Ok((rgb, ids, words[n..2 * n].to_vec()))
}

/// The MVSNet camera of a rig camera, with depth bounds from its valid depths.
pub fn mvsnet_camera(cam: &SynthCamera, depth: &[f32], mask: &[bool]) -> Camera {
    let t = cam.translation();
    let mut e = [[0f32; 4]; 4];
    for r in 0..3 {
        e[r] = [cam.rot[r][0], cam.rot[r][1], cam.rot[r][2], t[r] as f32];
    }
    e[3] = [0.0, 0.0, 0.0, 1.0];
    let k = [[cam.focal, 0.0, cam.cx], [0.0, cam.focal, cam.cy], [0.0, 0.0, 1.0]];
    let (mut lo, mut hi) = (f32::INFINITY, 0f32);
    for (&d, &m) in depth.iter().zip(mask) {
        if m {
            lo = lo.min(d);
            hi = hi.max(d);
        }
    }
    if !lo.is_finite() {
        (lo, hi) = (1.0, 20.0);
    }
    let margin = DEPTH_MARGIN * (hi - lo).max(0.01 * hi);
    Camera {
        extrinsic: e,
        intrinsic: k,
        depth_min: (lo - margin).max(0.5 * lo),
        depth_max: hi + margin,
    }
}

/// Renders a whole scene on the GPU.
pub fn render_scene(gpu: &Arc<Gpu>, p: &SynthParams) -> Result<SynthScene> {
    render_scene_with_progress(gpu, p, |_, _| {})
}

/// As [`render_scene`], calling `progress(done, total)` after each view.
pub fn render_scene_with_progress(gpu: &Arc<Gpu>, p: &SynthParams, mut progress: impl FnMut(usize, usize)) -> Result<SynthScene> {
    if p.views == 0 || p.width == 0 || p.height == 0 {
        return Err(Error::Invalid(format!(
            "synth: need at least one view and a non-empty image, got {} views of {}x{}",
            p.views, p.width, p.height
        )));
    }
    let desc = scene_desc(p);
    let rig = world::cameras(&desc, p.views, p.width, p.height, p.lighting_changes, p.seed);
    let n = p.width * p.height;
    let mut s = SynthScene {
        params: p.clone(),
        desc,
        rig,
        images: vec![],
        depths: vec![],
        masks: vec![],
        prim_ids: vec![],
        cameras: vec![],
    };
    let bufs = SceneBuffers::upload(gpu, &s.desc);
    for (i, cam) in s.rig.clone().iter().enumerate() {
        let (mut rgb, ids, depth) = render_with(gpu, &bufs, s.desc.primitives.len(), cam, p.width, p.height)?;
        if let Some(ph) = &p.photometric {
            photometric::apply(&mut rgb, p.width, p.height, ph, p.seed, i);
        }
        let mask: Vec<bool> = ids.iter().map(|&id| id != 0).collect();
        debug_assert_eq!(mask.len(), n);
        s.cameras.push(mvsnet_camera(cam, &depth, &mask));
        s.images.push(rgb);
        s.depths.push(depth);
        s.masks.push(mask);
        s.prim_ids.push(ids);
        progress(i + 1, p.views);
    }
    Ok(s)
}

/// Centre of camera `e` (world→camera) in world coordinates, `−Rᵀt`, in f64.
fn cam_centre(c: &Camera) -> [f64; 3] {
    let e = &c.extrinsic;
    [0, 1, 2].map(|k| -(0..3).map(|r| e[r][k] as f64 * e[r][3] as f64).sum::<f64>())
}

/// Score of a source view seen from a reference view at triangulation angle
/// `theta` (degrees) at the scene centre: a Gaussian around 10° that falls off
/// faster below (narrow baselines triangulate badly) than above.
pub fn pair_score(theta: f64) -> f64 {
    let (peak, below, above) = (10.0, 4.0, 10.0);
    let s = if theta <= peak { below } else { above };
    (-(theta - peak).powi(2) / (2.0 * s * s)).exp()
}

/// For each view, the others ranked by [`pair_score`] (best first, at most 10): `(id, score)`.
pub fn rank_pairs(cameras: &[Camera], centre: [f32; 3]) -> Vec<Vec<(usize, f64)>> {
    let c = centre.map(|v| v as f64);
    let dirs: Vec<[f64; 3]> = cameras
        .iter()
        .map(|cam| {
            let p = cam_centre(cam);
            let v = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            v.map(|x| x / l)
        })
        .collect();
    (0..cameras.len())
        .map(|i| {
            let mut v: Vec<(usize, f64)> = (0..cameras.len())
                .filter(|&j| j != i)
                .map(|j| {
                    let cosang = (0..3).map(|k| dirs[i][k] * dirs[j][k]).sum::<f64>().clamp(-1.0, 1.0);
                    (j, pair_score(cosang.acos().to_degrees()))
                })
                .collect();
            v.sort_by(|a, b| b.1.partial_cmp(&a.1).unwrap().then(a.0.cmp(&b.0)));
            v.truncate(10);
            v
        })
        .collect()
}

/// `cam.txt` text in the PatchmatchNet layout; numbers printed so they parse back to the same f32.
pub fn cam_text(c: &Camera) -> String {
    let line = |row: &[f32]| row.iter().map(|v| format!("{v:?}")).collect::<Vec<_>>().join(" ") + "\n";
    let mut s = String::from("extrinsic\n");
    c.extrinsic.iter().for_each(|row| s.push_str(&line(row)));
    s.push_str("\nintrinsic\n");
    c.intrinsic.iter().for_each(|row| s.push_str(&line(row)));
    s.push_str(&format!("\n{:?} {:?}\n", c.depth_min, c.depth_max));
    s
}

/// `pair.txt` text of ranked pairs by view index (scores with 4 decimals).
pub fn pair_text(pairs: &[Vec<(usize, f64)>]) -> String {
    let by_id: Vec<(u32, Vec<(u32, f64)>)> = pairs
        .iter()
        .enumerate()
        .map(|(i, p)| (i as u32, p.iter().map(|&(j, sc)| (j as u32, sc)).collect()))
        .collect();
    crate::io::pair::pair_text(&by_id, Some(4))
}

impl SynthScene {
    pub fn width(&self) -> usize {
        self.params.width
    }
    pub fn height(&self) -> usize {
        self.params.height
    }

    /// Writes `images/{id:08}.png`, `cams/{id:08}_cam.txt`, `pair.txt`,
    /// `depth_gt/{id:08}.pfm` (0 where invalid) and `mask/{id:08}.png` (255 = valid).
    pub fn write_mvsnet(&self, dir: &Path) -> Result<()> {
        self.write_mvsnet_with_progress(dir, |_, _| {})
    }

    pub fn write_mvsnet_with_progress(&self, dir: &Path, mut progress: impl FnMut(usize, usize)) -> Result<()> {
        for sub in ["images", "cams", "depth_gt", "mask"] {
            std::fs::create_dir_all(dir.join(sub)).map_err(|e| Error::io(dir.join(sub), e))?;
        }
        let (w, h) = (self.width(), self.height());
        for i in 0..self.images.len() {
            let stem = format!("{i:08}");
            write_png_atomic(&dir.join("images").join(format!("{stem}.png")), w, h, &self.images[i])?;
            crate::io::atomic::write_atomic(
                &dir.join("cams").join(format!("{stem}_cam.txt")),
                cam_text(&self.cameras[i]).as_bytes(),
            )?;
            write_pfm(&dir.join("depth_gt").join(format!("{stem}.pfm")), w, h, &self.depths[i])?;
            let m: Vec<u8> = self.masks[i].iter().map(|&v| if v { 255 } else { 0 }).collect();
            write_gray_png_atomic(&dir.join("mask").join(format!("{stem}.png")), w, h, &m)?;
            progress(i + 1, self.images.len());
        }
        let pairs = rank_pairs(&self.cameras, self.desc.centre);
        crate::io::atomic::write_atomic(&dir.join("pair.txt"), pair_text(&pairs).as_bytes())?;
        Ok(())
    }
}
