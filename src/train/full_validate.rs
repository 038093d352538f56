//! Validation during `train --full`: the whole current model through the
//! inference engine (eval mode, BatchNorm with the running statistics, exactly
//! as `infer --head ddl` runs it) on the validation scenes' views that have
//! ground truth, beside PatchmatchNet with its bundled weights and own
//! refinement on the same views and sources (run once, at the start). Unlike
//! the head's validation (`validate`), nothing is cached: the backbone changes
//! with every step.

use std::path::PathBuf;
use std::sync::Arc;

use crate::engine::{Engine, EngineConfig, ImageInput, ViewResult};
use crate::error::Result;
use crate::eval::health::MixtureView;
use crate::eval::heldout::{ViewTruth, infer_inputs, read_truth, score_view};
use crate::eval::{DepthMetrics, valid_pixels};
use crate::gpu::Gpu;
use crate::io::scene::Scene;
use crate::model::{HeadKind, Weights};
use crate::train::cache::views_with_ground_truth;
use crate::train::validate::{Validation, ViewFigures};

/// One validation view: the network's inputs (reference first), its ground
/// truth and PatchmatchNet's scores on it.
struct ValView {
    scene: String,
    inputs: Vec<ImageInput>,
    truth: ViewTruth,
    pm: DepthMetrics,
}

/// The validation views of a `train --full` run.
pub struct FullValidator {
    views: Vec<ValView>,
}

impl FullValidator {
    /// Every view of `scenes` with ground truth and `src_views` sources, scored
    /// once with PatchmatchNet (the bundled weights, default control flow).
    pub fn new(gpu: &Arc<Gpu>, scenes: &[PathBuf], src_views: usize) -> Result<FullValidator> {
        let config = EngineConfig {
            head: Some(HeadKind::PatchmatchNet),
            ..Default::default()
        };
        let pm = Engine::with_gpu(gpu.clone(), &Weights::bundled_patchmatchnet()?, config)?;
        let mut views = Vec::new();
        for dir in scenes {
            let scene = Scene::open(dir)?;
            for (id, srcs) in views_with_ground_truth(&scene, dir, src_views)? {
                let mut ids = vec![id];
                ids.extend(&srcs);
                let inputs: Vec<ImageInput> = scene
                    .load_network_views(&ids, None)?
                    .into_iter()
                    .map(|(image, camera)| ImageInput { image, camera })
                    .collect();
                let truth = read_truth(&scene, id)?;
                let pm_scores = score_view(&infer_inputs(&pm, &inputs)?, &truth)?.depth;
                views.push(ValView {
                    scene: dir.display().to_string(),
                    inputs,
                    truth,
                    pm: pm_scores,
                });
            }
        }
        Ok(FullValidator { views })
    }

    /// The model `weights` (the whole network, PyTorch names) on every view.
    pub fn run(&self, gpu: &Arc<Gpu>, weights: &Weights) -> Result<Validation> {
        let config = EngineConfig {
            head: Some(HeadKind::Ddl),
            ..Default::default()
        };
        let engine = Engine::with_gpu(gpu.clone(), weights, config)?;
        let mut v = Validation::default();
        for view in &self.views {
            let r = infer_inputs(&engine, &view.inputs)?;
            let d = score_view(&r, &view.truth)?.depth;
            add_view(&mut v, view, &r, d);
        }
        Ok(v)
    }
}

/// One view's figures into `v`: the depth metrics per scene and pooled, and
/// (from the mixture) the mixture's health and the edge map's texture contrast.
fn add_view(v: &mut Validation, view: &ValView, r: &ViewResult, d: DepthMetrics) {
    let t = &view.truth;
    let valid = valid_pixels(&t.depth, t.mask.as_deref());
    let mixture = r.mixture.as_ref().map(|m| {
        let mv = MixtureView {
            mu0: &m.mu0.data,
            mu1: &m.mu1.data,
            sigma0: &m.sigma0.data,
            sigma1: &m.sigma1.data,
            pi0: &m.pi0.data,
            depth: &r.depth.data,
        };
        (mv, &m.edge.data[..])
    });
    v.add(&ViewFigures {
        scene: &view.scene,
        ddl: d,
        pm: view.pm,
        mixture,
        image: &view.inputs[0].image.data,
        gt: &t.depth,
        valid: &valid,
        size: (t.width, t.height),
        span: t.depth_range.1 - t.depth_range.0,
    });
}
