//! The stitched backward of the backbone (src/train/stage_train_bwd.rs) against
//! central differences of the f64 twin on a tiny random case: every stage's
//! depths with the detached quantities held at the base point
//! (`stage_depths_frozen_t`), a fixed random weighting of the depths as the
//! loss, two elements of every parameter tensor and eight of every view's features.

mod common;

use common::Rng;
use common::fdiff::f64s;
use common::pinhole::side_by_side;
use ddlmvs::model::patchmatch::{STAGES, StageConfig};
use ddlmvs::nn::mlp_train::{MlpBlock, MlpHost, MlpKind};
use ddlmvs::train::stage_train::{OffsetConv, StageBatch, StageParams, patchmatch_forward_t};
use ddlmvs::train::stage_train_bwd::{StageGrads, stage_backward_t, stage_depths_frozen_t};

const B: usize = 2;
const VIEWS: usize = 3;
const SIZE1: (usize, usize) = (8, 12);

fn random_mlp(rng: &mut Rng, kind: MlpKind, groups: usize) -> MlpHost<f64> {
    let b = MlpBlock { kind, groups };
    let n: usize = b.learnable().iter().map(|t| t.len).sum();
    MlpHost::from_flat(&b, &f64s(&rng.vec(n, -0.6, 0.6)))
}

fn random_params(rng: &mut Rng) -> Vec<StageParams<f64>> {
    let conv = |rng: &mut Rng, cin: usize, cout: usize, scale: f32| OffsetConv {
        weight: f64s(&rng.vec(cout * cin * 9, -scale, scale)),
        bias: f64s(&rng.vec(cout, -0.5, 0.5)),
    };
    STAGES
        .iter()
        .map(|&cfg| StageParams {
            // wider perturbation ranges than DDL's (0.005, 0.0125 at stages 1, 2), so
            // that the depths' gradients stand well above the differences' rounding
            cfg: StageConfig {
                interval_scale: cfg.interval_scale.max(0.1),
                ..cfg
            },
            propa: (cfg.prop_neighbors > 0).then(|| conv(rng, cfg.channels, 2 * cfg.prop_neighbors, 0.1)),
            eval: conv(rng, cfg.channels, 18, 0.1),
            feature_weight: random_mlp(rng, MlpKind::FeatureWeight, cfg.groups),
            similarity: random_mlp(rng, MlpKind::Similarity, cfg.groups),
            pixel_wise: (cfg.stage == 3).then(|| random_mlp(rng, MlpKind::PixelWise, cfg.groups)),
        })
        .collect()
}

/// Every parameter value, in [`StageGrads::named`]'s order, as mutable slots.
fn slots(p: &mut StageParams<f64>) -> Vec<&mut Vec<f64>> {
    let mut v = vec![];
    if let Some(c) = p.propa.as_mut() {
        v.extend([&mut c.weight, &mut c.bias]);
    }
    v.extend([&mut p.eval.weight, &mut p.eval.bias]);
    let mut mlps = vec![&mut p.feature_weight, &mut p.similarity];
    mlps.extend(p.pixel_wise.as_mut());
    for m in mlps {
        for l in &mut m.layers {
            v.extend(
                [&mut l.weight, &mut l.bias, &mut l.gamma, &mut l.beta]
                    .into_iter()
                    .filter(|t| !t.is_empty()),
            );
        }
    }
    v
}

fn loss(depths: &[Vec<f64>], w: &[Vec<f64>]) -> f64 {
    depths.iter().zip(w).map(|(d, w)| common::fdiff::dot(d, w)).sum()
}

/// Checked (finite difference, analytic) pairs of one group: max |fd - analytic| / max |analytic|.
fn group_err(what: &str, pairs: &[(f64, f64)]) -> f64 {
    let (fd, an): (Vec<f64>, Vec<f64>) = pairs.iter().copied().unzip();
    let e = common::fdiff::rel64(&fd, &an);
    println!(
        "{what}: {} elements, largest |analytic| {:.3e}, max |fd - analytic| / max |analytic| {e:.2e}",
        pairs.len(),
        an.iter().fold(0f64, |a, v| a.max(v.abs()))
    );
    e
}

#[test]
fn backbone_backward_matches_central_differences() {
    let mut rng = Rng::new(19);
    let params = random_params(&mut rng);
    let feats: Vec<[Vec<f64>; 3]> = (0..VIEWS)
        .map(|_| std::array::from_fn(|s| f64s(&rng.vec(B * STAGES[s].channels * (SIZE1.0 >> s) * (SIZE1.1 >> s), -1.0, 1.0))))
        .collect();
    let proj = side_by_side(B, VIEWS, SIZE1);
    let (dmin, dmax) = ([1.0f32, 1.2], [2.0f32, 2.5]);
    let inp = StageBatch {
        b: B,
        views: VIEWS,
        features: &feats,
        proj: [&proj[0], &proj[1], &proj[2]],
        depth_min: &dmin,
        depth_max: &dmax,
        jitter: 0.5,
        size1: SIZE1,
    };
    let tapes = patchmatch_forward_t(&params, &inp).expect("forward");
    let (eps, mut worst) = (1e-5, 0f64);
    for st in &tapes {
        let s = st.stage;
        let p = &params[s - 1];
        let w: Vec<Vec<f64>> = st.iters.iter().map(|it| f64s(&rng.vec(it.depth.len(), -1.0, 1.0))).collect();
        let base = stage_depths_frozen_t(p, &inp, &feats[0][s - 1], st).expect("frozen forward");
        for (d, it) in base.iter().zip(&st.iters) {
            assert_eq!(d, &it.depth, "stage {s}: the frozen forward is the forward");
        }
        let wr: Vec<&[f64]> = w.iter().map(|v| &v[..]).collect();
        let (g, dfeat): (StageGrads<f64>, _) = stage_backward_t(p, &inp, st, &wr).expect("backward");
        let named = g.named();
        let eval_p = |q: &StageParams<f64>| loss(&stage_depths_frozen_t(q, &inp, &feats[0][s - 1], st).expect("frozen"), &w);
        let mut pairs = vec![];
        for (k, (_, an)) in named.iter().enumerate() {
            for i in [0, an.len() / 2 + 1].into_iter().filter(|&i| i < an.len()) {
                let fd = [eps, -eps].map(|e| {
                    let mut q = p.clone();
                    slots(&mut q)[k][i] += e;
                    eval_p(&q)
                });
                pairs.push(((fd[0] - fd[1]) / (2.0 * eps), an[i]));
            }
        }
        worst = worst.max(group_err(&format!("stage {s}, {} parameter tensors", named.len()), &pairs));
        let mut pairs = vec![];
        for (v, d) in dfeat.iter().enumerate() {
            for i in (0..8).map(|j| (j * 7919 + v * 13) % d.len()) {
                let fd = [eps, -eps].map(|e| {
                    let mut f2 = feats.clone();
                    f2[v][s - 1][i] += e;
                    let q = StageBatch { features: &f2, ..inp };
                    loss(&stage_depths_frozen_t(p, &q, &feats[0][s - 1], st).expect("frozen"), &w)
                });
                pairs.push(((fd[0] - fd[1]) / (2.0 * eps), d[i]));
            }
        }
        worst = worst.max(group_err(&format!("stage {s}, features of {VIEWS} views"), &pairs));
    }
    println!("worst (eps {eps:e}): {worst:.2e} (tolerance 1e-6)");
    assert!(worst <= 1e-6);
}
