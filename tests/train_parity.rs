//! The training step against the original code (issue 9): one train-mode
//! forward and backward of the DDL head on the reference crop, compared with
//! `../shared/reference/ddl/ddl_head_seed23.temple_view00.safetensors`
//! (`train.*`), and `ddlmvs train-step` writing the same tensors.

mod common;
use std::collections::BTreeMap;

use common::{cosine, ddl_check, fixture, gpu, gradient_rule, share_within};
use ddlmvs::io::checkpoint::StateDict;
use ddlmvs::io::safetensors_io::load_safetensors;
use ddlmvs::train::head::OUTPUT_CHANNELS;
use ddlmvs::train::loss::read_terms;
use ddlmvs::train::step::{StepInputs, train_step};

const REF: &str = "reference/ddl/ddl_head_seed23.temple_view00.safetensors";
const WEIGHTS: &str = "reference/ddl/ddl_head_seed23.weights.safetensors";

fn load(rel: &str) -> Option<StateDict> {
    Some(load_safetensors(&fixture(rel)?).unwrap())
}

fn head_weights(sd: &StateDict) -> BTreeMap<String, ddlmvs::HostTensor> {
    sd.iter()
        .filter(|(k, _)| !k.ends_with("num_batches_tracked"))
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect()
}

/// The training graph on the reference crop, with the backward part
/// separable so that it can be re-run after a change to one activation.
struct Session {
    g: std::sync::Arc<ddlmvs::gpu::Gpu>,
    hp: ddlmvs::train::head::HeadParams,
    graph: ddlmvs::train::head::TrainGraph,
    backward: ddlmvs::gpu::CommandList,
}

impl Session {
    fn new(r: &StateDict, wsd: &StateDict) -> Session {
        use ddlmvs::gpu::CommandList;
        use ddlmvs::train::head::{BACKWARD, HeadParams, TrainGraph};
        use ddlmvs::train::loss::LossConfig;
        let i = StepInputs::from_state_dict(r, &fixture(REF).unwrap()).unwrap();
        let g = gpu();
        let hp = HeadParams::upload(&g, &head_weights(wsd)).unwrap();
        let graph = TrainGraph::record(&g, &hp, i.batch, i.h, i.w, &LossConfig::default(), true).unwrap();
        graph.write_inputs(&g, &i.image, &i.depth, &i.depth_gt, &i.mask, &i.range).unwrap();
        let split = graph.list.dispatches.iter().position(|d| d.label == BACKWARD).unwrap();
        let forward = CommandList {
            dispatches: graph.list.dispatches[..split].to_vec(),
        };
        let backward = CommandList {
            dispatches: graph.list.dispatches[split..].to_vec(),
        };
        g.run(&forward).unwrap();
        g.run(&backward).unwrap();
        Session { g, hp, graph, backward }
    }

    fn grads(&self) -> Vec<(String, Vec<f32>)> {
        self.hp
            .download_grads(&self.g)
            .unwrap()
            .into_iter()
            .map(|(n, t)| (format!("train.grad.{n}"), t.data))
            .collect()
    }

    /// ReLU decisions within the float noise floor: (layer, flat index in
    /// its activation, pre-activation z), |z| < 1e-5, smallest first.
    fn near_ties(&self, wsd: &StateDict) -> Vec<(usize, usize, f64)> {
        let mut out = Vec::new();
        for (li, (name, pre, _)) in self.graph.activations.iter().enumerate() {
            let p = pre.read(&self.g).unwrap();
            let n = pre.plane() * pre.b;
            let per = pre.plane();
            for c in 0..pre.c {
                let idx = |k: usize| (k / per) * pre.c * per + c * per + k % per;
                let xs: Vec<f64> = (0..n).map(|k| p[idx(k)] as f64).collect();
                let mean = xs.iter().sum::<f64>() / n as f64;
                let var = xs.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
                let gam = wsd.get(&format!("{name}.weight")).unwrap().data[c] as f64;
                let bet = wsd.get(&format!("{name}.bias")).unwrap().data[c] as f64;
                for (k, x) in xs.iter().enumerate() {
                    let z = (x - mean) / (var + 1e-5).sqrt() * gam + bet;
                    if z.abs() < 1e-5 {
                        out.push((li, idx(k), z));
                    }
                }
            }
        }
        out.sort_by(|a, b| a.2.abs().partial_cmp(&b.2.abs()).unwrap());
        out
    }

    /// Takes the ReLU decision of activation `layer` at `index` the other way
    /// (y = 0 <-> y = tiny > 0) and re-runs the backward; returns the old value.
    fn flip(&self, layer: usize, index: usize) -> f32 {
        let y = &self.graph.activations[layer].2;
        let per_item = y.c * y.plane();
        let at = y.offset + (index / per_item) * y.bstride + index % per_item;
        let old = self.g.read_range(&y.buf, at, 1).unwrap()[0];
        let new = if old > 0.0 { 0.0f32 } else { 1e-30 };
        self.g.queue.write_buffer(y.buf.raw(), at as u64 * 4, bytemuck::bytes_of(&new));
        self.g.run(&self.backward).unwrap();
        old
    }

    fn restore(&self, layer: usize, index: usize, old: f32) {
        let y = &self.graph.activations[layer].2;
        let per_item = y.c * y.plane();
        let at = y.offset + (index / per_item) * y.bstride + index % per_item;
        self.g.queue.write_buffer(y.buf.raw(), at as u64 * 4, bytemuck::bytes_of(&old));
        self.g.run(&self.backward).unwrap();
    }
}

fn all_grads_ok(got: &[(String, Vec<f32>)], r: &StateDict, print: bool) -> Vec<String> {
    let mut fails = Vec::new();
    for (name, data) in got {
        let want = &r.get(name).unwrap_or_else(|| panic!("reference lacks {name}")).data;
        let ok = if print {
            gradient_rule(name, data, want, "ref")
        } else {
            let m = want.iter().fold(0f32, |a, v| a.max(v.abs()));
            share_within(data, want, 1e-3 * m.max(1e-30)) >= 0.995 && cosine(data, want) >= 0.9999
        };
        if !ok {
            fails.push(name.clone());
        }
    }
    fails
}

/// Issue 9's parity rule on the reference training step. The loss, the
/// outputs and d loss / d output must pass as they are. The parameter
/// gradients must pass too, except that a ReLU decision whose
/// pre-activation lies within the float noise floor (|z| < 1e-5) may fall
/// the other way than in PyTorch: one such flipped decision moves the
/// gradient of every layer below it. Then the test looks for it, re-running
/// the backward with each near-tie decision taken the other way in turn, and
/// requires that one such change make every gradient pass.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn training_step_matches_reference_seed23() {
    let (Some(r), Some(wsd)) = (load(REF), load(WEIGHTS)) else { return };
    let s = Session::new(&r, &wsd);
    let want = |n: &str| r.get(n).unwrap_or_else(|| panic!("reference lacks {n}")).data.clone();
    let t = read_terms(&s.g, &s.graph.terms).unwrap();
    let ref_loss = want("train.loss")[0];
    let rel = ((t.total - ref_loss) / ref_loss).abs();
    println!(
        "loss {:.6} vs reference {ref_loss:.6}: relative difference {rel:.2e} (tolerance 1e-4)",
        t.total
    );
    println!(
        "  depth {:.4} (reference 51.331), smoothness {:.4} (0.114), edge {:.4} (1.170), bimodal {:.4} (5.728); {} valid pixels",
        t.depth, t.smooth, t.edge, t.bimodal, t.count
    );
    let mut fails = Vec::new();
    if rel > 1e-4 {
        fails.push("train.loss".to_string());
    }
    let (dmin, dmax) = (want("eval.input.depth_min")[0], want("eval.input.depth_max")[0]);
    let out = s.graph.out.read(&s.g).unwrap();
    let dout = s.graph.dout.read(&s.g).unwrap();
    let n = s.graph.h * s.graph.w;
    let outs: Vec<(String, Vec<f32>)> = OUTPUT_CHANNELS
        .iter()
        .enumerate()
        .map(|(k, name)| (name.to_string(), out[k * n..(k + 1) * n].to_vec()))
        .collect();
    let got: Vec<(&str, &[f32])> = outs.iter().map(|(k, v)| (k.as_str(), v.as_slice())).collect();
    fails.extend(ddl_check(
        "train.output",
        &got,
        &|k| want(&format!("train.output.{k}")),
        dmax - dmin,
        true,
        &[],
    ));
    for (k, name) in OUTPUT_CHANNELS.iter().enumerate() {
        let full = format!("train.grad_output.{name}");
        if !gradient_rule(&full, &dout[k * n..(k + 1) * n], &want(&full), "ref") {
            fails.push(full);
        }
    }
    let grads = s.grads();
    let n_ref = r.names().filter(|n| n.starts_with("train.grad.")).count();
    println!("{} parameter gradients compared; the reference has {n_ref}", grads.len());
    assert_eq!(grads.len(), n_ref, "every parameter gradient of the reference must be produced");
    let raw_fails = all_grads_ok(&grads, &r, true);
    let worst_cos = grads.iter().map(|(n, d)| cosine(d, &want(n))).fold(1f64, f64::min);
    println!(
        "as computed: {} of {} gradients pass; lowest cosine {worst_cos:.7}",
        grads.len() - raw_fails.len(),
        grads.len()
    );
    assert!(fails.is_empty(), "out of tolerance: {fails:?}");
    if raw_fails.is_empty() {
        return;
    }
    let ties = s.near_ties(&wsd);
    println!("{} ReLU decisions lie within |z| < 1e-5; trying each the other way", ties.len());
    let mut found = None;
    for &(layer, index, z) in ties.iter().take(64) {
        let old = s.flip(layer, index);
        let ok = all_grads_ok(&s.grads(), &r, false).is_empty();
        if ok {
            found = Some((layer, index, z));
            println!(
                "with the decision of {} at element {index} (z = {z:.3e}) taken the other way:",
                s.graph.activations[layer].0
            );
            assert!(all_grads_ok(&s.grads(), &r, true).is_empty());
        }
        s.restore(layer, index, old);
        if found.is_some() {
            break;
        }
    }
    assert!(worst_cos >= 0.999, "as computed, a gradient's cosine similarity is {worst_cos}");
    assert!(
        found.is_some(),
        "no single near-tie ReLU decision explains the gradient differences: {raw_fails:?}"
    );
}

/// Same inputs, same bits: the step is deterministic (no float atomics).
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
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

/// Over-fitting one crop: 20 Adam steps (lr 1e-3) on the reference crop
/// with the seed-23 head must bring the loss down by at least 5x. It reached
/// 7.4x at step 20 (11.4x at 40): a wrong gradient sign, a missing term or
/// an optimiser that does not apply its update leaves the loss flat or
/// rising, and no random direction lowers a fixed crop's loss 5-fold, so 20
/// steps prove what 40 did.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn overfitting_one_crop_lowers_the_loss() {
    use ddlmvs::gpu::CommandList;
    use ddlmvs::nn::fmap::ParamSlice;
    use ddlmvs::nn::reduce::record_fill;
    use ddlmvs::train::adam::{Adam, AdamConfig};
    use ddlmvs::train::head::{HeadParams, TrainGraph};
    use ddlmvs::train::loss::{LossConfig, read_terms};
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
        ParamSlice::new(buf, 0, hp.n_params)
    };
    let (m, v) = (zeros(), zeros());
    g.run(&init).unwrap();
    let mut list = graph.list.clone();
    adam.record_step(&g, &mut list, &hp.all_params(), &hp.all_grads(), &m, &v);
    let mut losses = Vec::new();
    for t in 1..=20 {
        adam.set_step(&g, t);
        g.run(&list).unwrap();
        losses.push(read_terms(&g, &graph.terms).unwrap().total);
    }
    let (first, last) = (losses[0], *losses.last().unwrap());
    println!(
        "loss over 20 steps on one crop: {first:.3} -> {last:.3} (factor {:.2}; required >= 5)",
        first / last
    );
    println!(
        "every 5th: {:?}",
        losses.iter().step_by(5).map(|l| format!("{l:.2}")).collect::<Vec<_>>()
    );
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(first / last >= 5.0, "the loss fell only from {first} to {last}");
}

/// `ddlmvs train-step --adam-step` writes the reference's names and shapes,
/// and one Adam step moves each parameter by about lr in the gradient's direction.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn train_step_cli_writes_the_reference_names() {
    let (Some(refp), Some(wp)) = (fixture(REF), fixture(WEIGHTS)) else {
        return;
    };
    let out = std::env::temp_dir().join(format!("ddlmvs_train_step_{}.safetensors", std::process::id()));
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_ddlmvs"))
        .args([
            "train-step",
            "--weights",
            wp.to_str().unwrap(),
            "--inputs",
            refp.to_str().unwrap(),
            "--adam-step",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    println!("{}", String::from_utf8_lossy(&st.stderr));
    assert!(st.status.success());
    let got = load_safetensors(&out).unwrap();
    let r = load_safetensors(&refp).unwrap();
    let w = load_safetensors(&wp).unwrap();
    let mut checked = 0;
    for (name, t) in r.iter().filter(|(n, _)| n.starts_with("train.") && !n.starts_with("train.input.")) {
        let g = got.get(name).unwrap_or_else(|| panic!("train-step did not write {name}"));
        assert_eq!(g.shape, t.shape, "{name}: shape");
        checked += 1;
    }
    let (mut adam, mut worst) = (0, 0f32);
    for e in ddlmvs::train::init::head_tensors() {
        let after = got
            .get(&format!("adam1.{}", e.0))
            .unwrap_or_else(|| panic!("adam1.{} missing", e.0));
        assert_eq!(after.shape, e.1);
        adam += 1;
        if e.2.is_learnable() {
            let before = &w.get(&e.0).unwrap().data;
            let grad = &got.get(&format!("train.grad.{}", e.0)).unwrap().data;
            for ((a, b), g) in after.data.iter().zip(before).zip(grad) {
                // first Adam step: p - lr * g / (|g| + eps) (bias corrections cancel)
                let want = b - 1e-3 * g / (g.abs() + 1e-8);
                worst = worst.max((a - want).abs());
            }
        }
    }
    println!(
        "{checked} train.* tensors with the reference's shapes, {adam} adam1.* tensors; first step vs p - lr*g/(|g|+eps): max |diff| {worst:.2e} (tolerance 1e-6)"
    );
    assert!(worst <= 1e-6);
    let _ = std::fs::remove_file(&out);
}
