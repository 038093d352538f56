//! The training step against the original code (issue 9): one train-mode
//! forward and backward of the DDL head on the reference crop, compared with
//! `../shared/reference/ddl/ddl_head_seed23.temple_view00.safetensors`
//! (`train.*`), and `ddlmvs train-step` writing the same tensors.

mod common;
use std::collections::BTreeMap;

use common::{ddl_check, fixture, gpu, max_diff, share_within};
use ddlmvs::io::checkpoint::StateDict;
use ddlmvs::io::safetensors_io::load_safetensors;
use ddlmvs::train::head::OUTPUT_CHANNELS;
use ddlmvs::train::step::{train_step, StepInputs};

const REF: &str = "reference/ddl/ddl_head_seed23.temple_view00.safetensors";
const WEIGHTS: &str = "reference/ddl/ddl_head_seed23.weights.safetensors";

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0f64, 0f64, 0f64);
    for (x, y) in a.iter().zip(b) {
        ab += *x as f64 * *y as f64;
        aa += *x as f64 * *x as f64;
        bb += *y as f64 * *y as f64;
    }
    if aa == 0.0 && bb == 0.0 { 1.0 } else { ab / (aa.sqrt() * bb.sqrt()).max(1e-300) }
}

/// Gradient rule of issue 9: >= 99.5 % of elements within 1e-3 of the
/// reference tensor's largest magnitude, and cosine similarity >= 0.9999.
fn grad_ok(name: &str, got: &[f32], want: &[f32]) -> bool {
    let m = want.iter().fold(0f32, |a, v| a.max(v.abs()));
    let s = share_within(got, want, 1e-3 * m.max(1e-30));
    let c = cosine(got, want);
    let (abs, rel) = max_diff(got, want);
    let ok = s >= 0.995 && c >= 0.9999;
    println!(
        "{}{name}: {:.3} % within 1e-3 x max |ref| ({m:.3e}), cosine {c:.7}, max |diff| {abs:.3e} ({rel:.2e} of max); tolerance 99.5 %, 0.9999",
        if ok { "" } else { "FAIL " },
        100.0 * s
    );
    ok
}

fn load(rel: &str) -> Option<StateDict> {
    Some(load_safetensors(&fixture(rel)?).unwrap())
}

fn head_weights(sd: &StateDict) -> BTreeMap<String, ddlmvs::HostTensor> {
    sd.iter().filter(|(k, _)| !k.ends_with("num_batches_tracked")).map(|(k, v)| (k.to_string(), v.clone())).collect()
}

#[test]
fn training_step_matches_reference_seed23() {
    let (Some(r), Some(wsd)) = (load(REF), load(WEIGHTS)) else { return };
    let path = fixture(REF).unwrap();
    let inputs = StepInputs::from_state_dict(&r, &path).unwrap();
    let g = gpu();
    let res = train_step(&g, &head_weights(&wsd), &inputs, false).unwrap();
    let want = |n: &str| r.get(n).unwrap_or_else(|| panic!("reference lacks {n}")).data.clone();
    let t = &res.terms;
    let ref_loss = want("train.loss")[0];
    let rel = ((t.total - ref_loss) / ref_loss).abs();
    println!("loss {:.6} vs reference {ref_loss:.6}: relative difference {rel:.2e} (tolerance 1e-4)", t.total);
    println!("  depth {:.4} (reference 51.331), smoothness {:.4} (0.114), edge {:.4} (1.170), bimodal {:.4} (5.728); {} valid pixels", t.depth, t.smooth, t.edge, t.bimodal, t.count);
    let mut fails = Vec::new();
    if rel > 1e-4 {
        fails.push("train.loss".to_string());
    }
    // outputs: the eval parity rule of the head (tests/common ddl_check, strict)
    let (dmin, dmax) = (want("eval.input.depth_min")[0], want("eval.input.depth_max")[0]);
    let outs: Vec<(String, Vec<f32>)> = OUTPUT_CHANNELS.iter().map(|k| (k.to_string(), res.tensors.get(&format!("train.output.{k}")).unwrap().data.clone())).collect();
    let got: Vec<(&str, &[f32])> = outs.iter().map(|(k, v)| (k.as_str(), v.as_slice())).collect();
    fails.extend(ddl_check("train.output", &got, &|k| want(&format!("train.output.{k}")), dmax - dmin, true, &[]));
    for (name, tensor) in res.tensors.iter() {
        if name.starts_with("train.grad_output.") || name.starts_with("train.grad.") {
            if !grad_ok(name, &tensor.data, &want(name)) {
                fails.push(name.to_string());
            }
        }
    }
    let n_grads = r.names().filter(|n| n.starts_with("train.grad.")).count();
    let ours = res.tensors.names().filter(|n| n.starts_with("train.grad.")).count();
    println!("{ours} parameter gradients compared; the reference has {n_grads}");
    assert_eq!(ours, n_grads, "every parameter gradient of the reference must be produced");
    assert!(fails.is_empty(), "out of tolerance: {fails:?}");
}

/// Same inputs, same bits: the step is deterministic (no float atomics).
#[test]
fn training_step_is_deterministic() {
    let (Some(r), Some(wsd)) = (load(REF), load(WEIGHTS)) else { return };
    let inputs = StepInputs::from_state_dict(&r, &fixture(REF).unwrap()).unwrap();
    let g = gpu();
    let a = train_step(&g, &head_weights(&wsd), &inputs, true).unwrap();
    let b = train_step(&g, &head_weights(&wsd), &inputs, true).unwrap();
    let mut compared = 0;
    for (name, t) in a.tensors.iter() {
        let u = b.tensors.get(name).unwrap();
        let same = t.data.iter().zip(&u.data).all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "{name} differs between two identical runs");
        compared += t.data.len();
    }
    println!("two runs: {} tensors, {compared} values, identical bits", a.tensors.len());
}

/// Over-fitting one crop: 40 Adam steps (lr 1e-3) on the reference crop
/// with the seed-23 head must bring the loss down by at least 2x.
#[test]
fn overfitting_one_crop_lowers_the_loss() {
    use ddlmvs::gpu::CommandList;
    use ddlmvs::nn::fmap::ParamSlice;
    use ddlmvs::nn::reduce::record_fill;
    use ddlmvs::train::adam::{Adam, AdamConfig};
    use ddlmvs::train::head::{HeadParams, TrainGraph};
    use ddlmvs::train::loss::{read_terms, LossConfig};
    let (Some(r), Some(wsd)) = (load(REF), load(WEIGHTS)) else { return };
    let i = StepInputs::from_state_dict(&r, &fixture(REF).unwrap()).unwrap();
    let g = gpu();
    let hp = HeadParams::upload(&g, &head_weights(&wsd)).unwrap();
    let graph = TrainGraph::record(&g, &hp, i.batch, i.h, i.w, &LossConfig::default(), true).unwrap();
    graph.write_inputs(&g, &i.image, &i.depth, &i.depth_gt, &i.mask, &i.range).unwrap();
    let adam = Adam::new(&g, AdamConfig::default());
    let mut init = CommandList::new();
    let mut zeros = || {
        let buf = g.buffer(hp.n_params as u64 * 4);
        record_fill(&g, &mut init, "adam", &buf, 0, hp.n_params, 0.0);
        ParamSlice { buf, offset: 0, len: hp.n_params }
    };
    let (m, v) = (zeros(), zeros());
    g.run(&init).unwrap();
    let mut list = graph.list.clone();
    adam.record_step(&g, &mut list, &hp.all_params(), &hp.all_grads(), &m, &v);
    let mut losses = Vec::new();
    for t in 1..=40 {
        adam.set_step(&g, t);
        g.run(&list).unwrap();
        losses.push(read_terms(&g, &graph.terms).unwrap().total);
    }
    let (first, last) = (losses[0], *losses.last().unwrap());
    println!("loss over 40 steps on one crop: {first:.3} -> {last:.3} (factor {:.2}; required >= 2)", first / last);
    println!("every 5th: {:?}", losses.iter().step_by(5).map(|l| format!("{l:.2}")).collect::<Vec<_>>());
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(first / last >= 2.0, "the loss fell only from {first} to {last}");
}
