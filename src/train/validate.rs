//! Validation during training: the head in eval mode (BatchNorm folded with
//! the running statistics, exactly as `infer` runs it) on cached backbone
//! depths, scored with `eval`'s metrics against the ground truth, beside
//! PatchmatchNet's own refinement of the same backbone depth.

use crate::error::Result;
use crate::eval::health::{EdgeContrast, MixtureHealth, MixtureView};
use crate::eval::{DepthMetrics, Thresholds, evaluate_depth, valid_pixels};
use crate::gpu::{CommandList, Gpu};
use crate::model::Weights;
use crate::model::ddl_head::DdlHead;
use crate::model::network::range_uniform;
use crate::model::refinement::RefinementFront;
use crate::tensor::HostTensor;
use crate::train::cache::ViewData;

/// Pooled metrics of the DDL head and of PatchmatchNet's refinement, the
/// mixture's health and the edge map's texture contrast, and per scene the
/// DDL/PatchmatchNet ratios (scenes of different depth units pool fairly only
/// as ratios).
#[derive(Clone, Debug, Default)]
pub struct Validation {
    pub ddl: DepthMetrics,
    pub pm: DepthMetrics,
    pub views: usize,
    pub health: MixtureHealth,
    pub contrast: EdgeContrast,
    /// (scene, DDL metrics, PatchmatchNet metrics), in the order met.
    pub scenes: Vec<(String, DepthMetrics, DepthMetrics)>,
}

impl Validation {
    /// Means over scenes of DDL MAE / PatchmatchNet MAE and of the boundary MAE ratio.
    pub fn mean_scene_ratios(&self) -> (f64, f64) {
        let n = self.scenes.len().max(1) as f64;
        let mae = self.scenes.iter().map(|(_, d, p)| d.mae() / p.mae()).sum::<f64>() / n;
        let bnd = self.scenes.iter().map(|(_, d, p)| d.boundary_mae() / p.boundary_mae()).sum::<f64>() / n;
        (mae, bnd)
    }
    /// The largest per-scene MAE ratio, with its scene.
    pub fn worst_scene(&self) -> Option<(&str, f64)> {
        self.scenes
            .iter()
            .map(|(s, d, p)| (s.as_str(), d.mae() / p.mae()))
            .max_by(|a, b| a.1.total_cmp(&b.1))
    }
}

/// One view's figures for [`Validation::add`].
pub struct ViewFigures<'a> {
    pub scene: &'a str,
    pub ddl: DepthMetrics,
    pub pm: DepthMetrics,
    /// The DDL mixture and its edge map (`None` when the model gave none).
    pub mixture: Option<(MixtureView<'a>, &'a [f32])>,
    /// The reference image `[3, H, W]`, the ground truth `[H, W]` and its valid pixels.
    pub image: &'a [f32],
    pub gt: &'a [f32],
    pub valid: &'a [bool],
    /// `(width, height)`.
    pub size: (usize, usize),
    /// The view's depth range, `depth_max - depth_min`.
    pub span: f32,
}

impl Validation {
    /// Adds one view: both heads' metrics pooled and per scene, and (with a
    /// mixture) the mixture's health and the edge map's texture contrast.
    pub fn add(&mut self, f: &ViewFigures) {
        self.ddl.merge(&f.ddl);
        self.pm.merge(&f.pm);
        match self.scenes.iter_mut().find(|(s, _, _)| s == f.scene) {
            Some((_, sd, sp)) => {
                sd.merge(&f.ddl);
                sp.merge(&f.pm);
            }
            None => self.scenes.push((f.scene.to_string(), f.ddl, f.pm)),
        }
        if let Some((m, edge)) = &f.mixture {
            let (w, h) = f.size;
            self.health.merge(&MixtureHealth::of_view(m, f.gt, f.valid, w, h, f.span));
            self.contrast
                .merge(&EdgeContrast::of_view(edge, f.image, f.gt, f.valid, w, h, f.span));
        }
        self.views += 1;
    }
}

/// Runs the head `head` (PyTorch names) on every view and evaluates the depths.
pub fn validate(gpu: &Gpu, head: &[(String, HostTensor)], views: &[ViewData]) -> Result<Validation> {
    let w = Weights::from_pairs(head.iter().cloned());
    let front = RefinementFront::load(&w, gpu)?;
    let ddl = DdlHead::load(&w, gpu)?;
    let mut v = Validation::default();
    for view in views {
        let (depth, mixture) = predict(gpu, &front, &ddl, view)?;
        let (h, wd) = (view.depth_gt.shape[0], view.depth_gt.shape[1]);
        let t = Thresholds::for_range(view.depth_min, view.depth_max);
        let mask: Vec<bool> = view.mask.data.iter().map(|&m| m > 0.5).collect();
        let d = evaluate_depth(&depth, &view.depth_gt.data, Some(&mask), wd, h, &t);
        let p = evaluate_depth(&view.pm_depth.data, &view.depth_gt.data, Some(&mask), wd, h, &t);
        let name = view.scene.display().to_string();
        let valid = valid_pixels(&view.depth_gt.data, Some(&mask));
        let n = h * wd;
        let ch = |k: usize| &mixture[k * n..(k + 1) * n];
        let m = MixtureView {
            mu0: ch(0),
            mu1: ch(1),
            sigma0: ch(2),
            sigma1: ch(3),
            pi0: ch(4),
            depth: &depth,
        };
        v.add(&ViewFigures {
            scene: &name,
            ddl: d,
            pm: p,
            mixture: Some((m, ch(5))),
            image: &view.image.data,
            gt: &view.depth_gt.data,
            valid: &valid,
            size: (wd, h),
            span: view.depth_max - view.depth_min,
        });
    }
    Ok(v)
}

/// The eval-mode head's refined depth `[H, W]` and mixture `[6, H, W]` of one view.
pub fn predict(gpu: &Gpu, front: &RefinementFront, ddl: &DdlHead, view: &ViewData) -> Result<(Vec<f32>, Vec<f32>)> {
    let (h, w) = (view.image.shape[1], view.image.shape[2]);
    let image = gpu.upload(&[3, h, w], &view.image.data);
    let depth1 = gpu.upload(&[h / 2, w / 2], &view.stage1.data);
    let cam = crate::io::camera::Camera {
        extrinsic: [[0.0; 4]; 4],
        intrinsic: [[0.0; 3]; 3],
        depth_min: view.depth_min,
        depth_max: view.depth_max,
    };
    let range = range_uniform(gpu, &cam);
    let mut list = CommandList::new();
    let f = front.record(gpu, &mut list, &image, &depth1, &range);
    let m = ddl.record(gpu, &mut list, &f, &range);
    gpu.run(&list)?;
    Ok((gpu.read(&m.depth)?, gpu.read(&m.mixture)?))
}
