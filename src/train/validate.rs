//! Validation during training: the head in eval mode (BatchNorm folded with
//! the running statistics, exactly as `infer` runs it) on cached backbone
//! depths, scored with `eval`'s metrics against the ground truth, beside
//! PatchmatchNet's own refinement of the same backbone depth.

use crate::error::Result;
use crate::eval::{DepthMetrics, Thresholds, evaluate_depth};
use crate::gpu::{CommandList, Gpu};
use crate::model::Weights;
use crate::model::ddl_head::DdlHead;
use crate::model::network::range_uniform;
use crate::model::refinement::RefinementFront;
use crate::tensor::HostTensor;
use crate::train::cache::ViewData;

/// Pooled metrics of the DDL head and of PatchmatchNet's refinement.
#[derive(Clone, Copy, Debug, Default)]
pub struct Validation {
    pub ddl: DepthMetrics,
    pub pm: DepthMetrics,
    pub views: usize,
}

/// Runs the head `head` (PyTorch names) on every view and evaluates the depths.
pub fn validate(gpu: &Gpu, head: &[(String, HostTensor)], views: &[ViewData]) -> Result<Validation> {
    let w = Weights::from_pairs(head.iter().cloned());
    let front = RefinementFront::load(&w, gpu)?;
    let ddl = DdlHead::load(&w, gpu)?;
    let mut v = Validation::default();
    for view in views {
        let depth = predict(gpu, &front, &ddl, view)?;
        let (h, wd) = (view.depth_gt.shape[0], view.depth_gt.shape[1]);
        let t = Thresholds::for_range(view.depth_min, view.depth_max);
        let mask: Vec<bool> = view.mask.data.iter().map(|&m| m > 0.5).collect();
        v.ddl.merge(&evaluate_depth(&depth, &view.depth_gt.data, Some(&mask), wd, h, &t));
        v.pm.merge(&evaluate_depth(&view.pm_depth.data, &view.depth_gt.data, Some(&mask), wd, h, &t));
        v.views += 1;
    }
    Ok(v)
}

/// The eval-mode head's refined depth of one view.
pub fn predict(gpu: &Gpu, front: &RefinementFront, ddl: &DdlHead, view: &ViewData) -> Result<Vec<f32>> {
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
    gpu.read(&m.depth)
}
