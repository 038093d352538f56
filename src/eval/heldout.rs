//! Engines side by side on scenes with ground truth: every reference view of a scene
//! (MVSNet layout with `depth_gt/`, e.g. from `ddlmvs synth`) through each engine with
//! the same source views, scored with [`evaluate_depth`] and, where an engine gives an
//! edge map, [`EdgeMetrics`]. This is how the trained DDL head is compared with
//! PatchmatchNet's refinement on held-out scenes (`examples/heldout.rs`, `tests/heldout_ddl.rs`).

use std::path::Path;

use super::{DepthMetrics, EDGE_GT_FRACTION, EdgeMetrics, Thresholds, edge_ground_truth, evaluate_depth, valid_pixels};
use crate::engine::{Engine, ImageInput, PreparedImage, ViewResult};
use crate::error::{Error, Result};
use crate::io::pfm::read_pfm;
use crate::io::scene::Scene;

/// One engine's scores on one scene.
#[derive(Clone, Debug, Default)]
pub struct EngineScores {
    pub depth: DepthMetrics,
    /// Pooled edge scores (`None` when the engine gives no edge map).
    pub edges: Option<EdgeMetrics>,
}

/// The ground truth of one view, as read from the scene.
pub struct ViewTruth {
    pub id: u32,
    pub width: usize,
    pub height: usize,
    pub depth: Vec<f32>,
    pub mask: Option<Vec<bool>>,
    pub thresholds: Thresholds,
    pub depth_range: (f32, f32),
}

/// Reads `depth_gt/{id:08}.pfm` and `mask/{id:08}.png` (when present) of a view.
pub fn read_truth(scene: &Scene, id: u32) -> Result<ViewTruth> {
    let stem = format!("{id:08}");
    let (w, h, depth) = read_pfm(&scene.root.join("depth_gt").join(format!("{stem}.pfm")))?;
    let mask = super::read_view_mask(&scene.root, &stem, w, h)?;
    let cam = &scene
        .view(id)
        .ok_or_else(|| Error::Invalid(format!("view {id} is not in the scene")))?
        .camera;
    Ok(ViewTruth {
        id,
        width: w,
        height: h,
        depth,
        mask,
        thresholds: Thresholds::for_range(cam.depth_min, cam.depth_max),
        depth_range: (cam.depth_min, cam.depth_max),
    })
}

/// Scores of one view's result against its ground truth.
pub fn score_view(result: &ViewResult, truth: &ViewTruth) -> Result<EngineScores> {
    let (w, h) = (truth.width, truth.height);
    if result.depth.shape != [h, w] {
        return Err(Error::Invalid(format!(
            "view {}: prediction is {:?}, ground truth {h}x{w}",
            truth.id, result.depth.shape
        )));
    }
    let mask = truth.mask.as_deref();
    let depth = evaluate_depth(&result.depth.data, &truth.depth, mask, w, h, &truth.thresholds);
    let edges = result.mixture.as_ref().map(|m| {
        let tau = EDGE_GT_FRACTION * (truth.depth_range.1 - truth.depth_range.0).abs();
        let gt_edge = edge_ground_truth(&truth.depth, w, h, tau);
        EdgeMetrics::of_view(&m.edge.data, &gt_edge, &valid_pixels(&truth.depth, mask))
    });
    Ok(EngineScores { depth, edges })
}

impl EngineScores {
    /// Adds another view's or scene's scores.
    pub fn merge(&mut self, o: &EngineScores) {
        self.depth.merge(&o.depth);
        if let Some(e) = &o.edges {
            self.edges.get_or_insert_with(EdgeMetrics::default).merge(e);
        }
    }
}

/// `engine` on one view: the reference `inputs[0]` with the others as its sources.
pub fn infer_inputs(engine: &Engine, inputs: &[ImageInput]) -> Result<ViewResult> {
    let prepared = inputs.iter().map(|x| engine.prepare(x)).collect::<Result<Vec<PreparedImage>>>()?;
    let srcs: Vec<&PreparedImage> = prepared[1..].iter().collect();
    engine.infer_view(&prepared[0], &srcs, false)
}

/// Runs every reference view of `scene` (with its first `src_views` sources from
/// `pair.txt`) through each engine and scores it. `on_view(id, truth, results)` sees
/// each view's results in engine order (for pictures). Returns each engine's pooled scores.
pub fn compare_engines(
    engines: &[&Engine],
    scene_dir: &Path,
    src_views: usize,
    on_view: &mut dyn FnMut(&ViewTruth, &[ViewResult]) -> Result<()>,
) -> Result<Vec<EngineScores>> {
    let scene = Scene::open(scene_dir)?;
    let mut scores = vec![EngineScores::default(); engines.len()];
    for (id, sources) in &scene.pairs {
        if sources.is_empty() {
            continue;
        }
        let truth = read_truth(&scene, *id)?;
        let mut ids = vec![*id];
        ids.extend(sources.iter().take(src_views));
        let inputs: Vec<ImageInput> = scene
            .load_network_views(&ids, None)?
            .into_iter()
            .map(|(image, camera)| ImageInput { image, camera })
            .collect();
        let mut results = Vec::with_capacity(engines.len());
        for (k, engine) in engines.iter().enumerate() {
            let r = infer_inputs(engine, &inputs)?;
            scores[k].merge(&score_view(&r, &truth)?);
            results.push(r);
        }
        on_view(&truth, &results)?;
    }
    Ok(scores)
}
