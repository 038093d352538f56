//! The device backward of the three PatchMatch stages (src/train/stage_train_gpu_bwd.rs,
//! issue 19 item 1) against its CPU twin (src/train/stage_train_bwd.rs, itself held to
//! central differences by tests/backbone_grad_fd.rs and to the reference by
//! tests/backbone_grad.rs): the bundled DDL-MVS weights, random features of a batch of
//! two with two source views, a random weighting of every iteration's depth as the loss.

mod common;

use common::full_step::rel_l2;
use common::pinhole::side_by_side;
use common::train_layers::bits;
use common::{Rng, gpu};
use ddlmvs::gpu::{CommandList, Gpu, GpuTensor};
use ddlmvs::io::checkpoint::StateDict;
use ddlmvs::model::Weights;
use ddlmvs::model::patchmatch::STAGES;
use ddlmvs::nn::fmap::Fmap;
use ddlmvs::train::stage_train::{StageBatch, all_stage_params, patchmatch_forward_t};
use ddlmvs::train::stage_train_bwd::stage_backward_t;
use ddlmvs::train::stage_train_gpu::{GpuStageTape, record_patchmatch_forward, upload_stage_params};
use ddlmvs::train::stage_train_gpu_bwd::{record_patchmatch_backward, record_stage_backward};

const B: usize = 2;
const VIEWS: usize = 3;
const SIZE1: (usize, usize) = (16, 24);

const DEPTH_MIN: [f32; B] = [1.0, 1.2];
const DEPTH_MAX: [f32; B] = [2.0, 2.5];

/// Random features of every view and stage, on the host and on the device, and the projections.
struct Case {
    host: Vec<[Vec<f32>; 3]>,
    feats: Vec<[Fmap; 3]>,
    proj: Vec<Vec<f32>>,
    size1: (usize, usize),
}

impl Case {
    fn new(g: &Gpu, rng: &mut Rng, size1: (usize, usize)) -> Self {
        let dims = |s: usize| (STAGES[s].channels, size1.0 >> s, size1.1 >> s);
        let host: Vec<[Vec<f32>; 3]> = (0..VIEWS)
            .map(|_| {
                std::array::from_fn(|s| {
                    let (c, h, w) = dims(s);
                    rng.vec(B * c * h * w, -1.0, 1.0)
                })
            })
            .collect();
        let feats = host
            .iter()
            .map(|f| {
                std::array::from_fn(|s| {
                    let (c, h, w) = dims(s);
                    Fmap::upload(g, B, c, h, w, &f[s])
                })
            })
            .collect();
        let proj = side_by_side(B, VIEWS, size1);
        Case { host, feats, proj, size1 }
    }

    fn batch<'a, F>(&'a self, features: &'a [[F; 3]]) -> StageBatch<'a, F> {
        StageBatch {
            b: B,
            views: VIEWS,
            features,
            proj: [&self.proj[0], &self.proj[1], &self.proj[2]],
            depth_min: &DEPTH_MIN,
            depth_max: &DEPTH_MAX,
            jitter: 0.5,
            size1: self.size1,
        }
    }
}

fn bundled_state() -> StateDict {
    let mut sd = StateDict::new();
    for (name, t) in Weights::bundled_ddl().expect("bundled weights").tensors {
        sd.insert(name, t);
    }
    sd
}

/// Whether the device's tensor `got` meets the rule against the twin's `want`, printed:
/// relative L2 within 5x the twin's own noise floor `floor` (its tensor with every input
/// feature multiplied by 1 + 2^-23, at least the stage's median) and never required below 1e-4. A gradient that is zero
/// in exact arithmetic (`similarity.bias`: a constant added to every hypothesis' score
/// before the softmax) is judged by its norm against the stage's largest (at most 1e-3).
fn judge(name: &str, got: &[f32], want: &[f32], floor: f64, largest: f64) -> bool {
    let (e, tol, what) = if name.ends_with("similarity_net.similarity.bias") {
        (norm(got) / largest, 1e-3, "abs")
    } else {
        (rel_l2(got, want), (5.0 * floor).max(1e-4), "rel")
    };
    println!("{name:<64} {what} {e:9.2e}  twin's floor {floor:9.2e}  tol {tol:8.2e}");
    e <= tol
}

fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

fn norm(v: &[f32]) -> f64 {
    v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt()
}

/// Random per-item depth gradients of every iteration of `st`: `[t][b]` flat `[B, HW]`.
fn depth_grads(rng: &mut Rng, st: &GpuStageTape) -> Vec<Vec<f32>> {
    st.iters.iter().map(|_| rng.vec(B * st.h * st.w, -1.0, 1.0)).collect()
}

#[test]
fn stage_backward_on_the_device_matches_the_twin() {
    let (g, sd, mut rng) = (gpu(), bundled_state(), Rng::new(23));
    let case = Case::new(&g, &mut rng, SIZE1);
    let (inp, hinp) = (case.batch(&case.feats), case.batch(&case.host));
    let params = upload_stage_params(&g, &sd).expect("stage parameters");
    let mut list = CommandList::new();
    let tapes = record_patchmatch_forward(&g, &mut list, &params, &inp, false).expect("forward");
    g.run(&list).expect("forward run");
    let hparams = all_stage_params::<f32>(&sd).unwrap();
    let twin = patchmatch_forward_t(&hparams, &hinp).expect("twin forward");
    let nudged: Vec<[Vec<f32>; 3]> = case
        .host
        .iter()
        .map(|f| f.clone().map(|v| v.iter().map(|x| x * (1.0 + f32::EPSILON)).collect()))
        .collect();
    let ninp = case.batch(&nudged);
    let ntwin = patchmatch_forward_t(&hparams, &ninp).expect("twin forward");
    // one random weighting of every iteration's depth, in the forward's order
    let dd: Vec<Vec<f32>> = tapes.iter().flat_map(|st| depth_grads(&mut rng, st)).collect();
    let mut items: Vec<Vec<GpuTensor>> = Vec::new();
    for st in &tapes {
        for d in &dd[items.len()..items.len() + st.iters.len()] {
            items.push(d.chunks(st.h * st.w).map(|x| g.upload(&[st.h, st.w], x)).collect());
        }
    }
    let mut list = CommandList::new();
    let out = record_patchmatch_backward(&g, &mut list, &params, &inp, &tapes, &items).expect("record backward");
    let t0 = std::time::Instant::now();
    g.run(&list).expect("backward run");
    let secs = t0.elapsed().as_secs_f64();
    let first: Vec<_> = out.iter().map(|o| o.grads.read(&g).expect("read")).collect();
    g.run(&list).expect("second run");
    let same = out.iter().zip(&first).all(|(o, f)| {
        let again = o.grads.read(&g).expect("read");
        again.iter().zip(f).all(|(a, b)| bits(&a.1) == bits(&b.1))
    });
    println!("device backward of stages 3, 2, 1: {secs:.2} s (first run); two runs same bits: {same}");
    let mut ok = same;
    let mut at = 0;
    for (k, st) in tapes.iter().enumerate() {
        let s = st.stage;
        let ddr: Vec<&[f32]> = dd[at..at + st.iters.len()].iter().map(|v| &v[..]).collect();
        at += st.iters.len();
        let (cg, cdf) = stage_backward_t(&hparams[s - 1], &hinp, &twin[k], &ddr).expect("twin backward");
        let (ng, ndf) = stage_backward_t(&hparams[s - 1], &ninp, &ntwin[k], &ddr).expect("twin backward");
        let (cn, nn) = (cg.named(), ng.named());
        let largest = cn.iter().map(|(_, v)| norm(v)).fold(0.0, f64::max);
        assert_eq!(first[k].len(), cn.len(), "stage {s}: tensor count");
        // a one-value tensor's single nudge can leave it all but unmoved: no floor
        // is taken below the stage's median
        let mut floors: Vec<f64> = cn.iter().zip(&nn).map(|((_, a), (_, b))| rel_l2(b, a)).collect();
        floors.extend(cdf.iter().zip(&ndf).map(|(a, b)| rel_l2(b, a)));
        let median = median(&floors);
        println!("stage {s}: the twin's median floor {median:.2e}");
        for (((name, got), (_, want)), f) in first[k].iter().zip(&cn).zip(&floors) {
            ok &= judge(name, got, want, f.max(median), largest);
        }
        for (v, (t, want)) in out[k].dfeat.iter().zip(&cdf).enumerate() {
            let got = g.read(t).expect("read");
            let f = floors[cn.len() + v].max(median);
            ok &= judge(&format!("stage {s} features of view {v}"), &got, want, f, largest);
        }
    }
    assert!(ok, "a tensor misses the rule (see above)");
}

/// Depth gradients of the wrong size or count are refused by name.
#[test]
fn stage_backward_refuses_what_it_cannot_do() {
    let (g, sd, mut rng) = (gpu(), bundled_state(), Rng::new(5));
    let case = Case::new(&g, &mut rng, (8, 8));
    let inp = case.batch(&case.feats);
    let params = upload_stage_params(&g, &sd).expect("stage parameters");
    let mut list = CommandList::new();
    let tapes = record_patchmatch_forward(&g, &mut list, &params, &inp, false).expect("forward");
    let plane = |st: &GpuStageTape| g.tensor(&[st.h, st.w]);
    let grads = |st: &GpuStageTape, n: usize| (0..n).map(|_| (0..B).map(|_| plane(st)).collect()).collect::<Vec<Vec<GpuTensor>>>();
    let st3 = &tapes[0];
    let mut wrong = grads(st3, st3.iters.len());
    wrong[1][1] = g.tensor(&[st3.h * st3.w + 1]);
    let e = record_stage_backward(&g, &mut CommandList::new(), &params[2], &inp, st3, &wrong)
        .err()
        .expect("a depth gradient of the wrong size refused")
        .to_string();
    println!("stage 3, a depth gradient one value long: {e}");
    assert!(e.contains("stage 3 iteration 1") && e.contains("depth gradient"), "{e}");
    let st2 = &tapes[1];
    let e = record_stage_backward(&g, &mut CommandList::new(), &params[1], &inp, st2, &grads(st2, 1))
        .err()
        .expect("one depth gradient for two iterations refused")
        .to_string();
    println!("stage 2, one of two depth gradients: {e}");
    assert!(e.contains("stage 2") && e.contains("2 iterations"), "{e}");
}
