//! One end-to-end training step of the whole DDL-MVS network from a file laid
//! out as the original code's reference (`ddlmvs train-step --full`, issue 19):
//! the backbone's step on the device ([`record_backbone_step`]), the head's step
//! ([`train_step`]) on the backbone's stage-1 depth, the whole loss, every
//! gradient under its parameter's name and, optionally, one Adam step over the
//! whole network, with the running statistics as the train-mode forward updated
//! them (one update per BatchNorm call).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer};
use crate::io::checkpoint::StateDict;
use crate::model::patchmatch::STAGES;
use crate::nn::featurenet_train::{FeatParams, tensors as featurenet_tensors};
use crate::nn::fmap::{Fmap, ParamSlice};
use crate::nn::reduce::record_fill;
use crate::tensor::HostTensor;
use crate::train::adam::{Adam, AdamConfig};
use crate::train::backbone_step::{BackboneInputs, BackboneStep, Reach, record_backbone_step};
use crate::train::head::HeadParams;
use crate::train::loss::LossConfig;
use crate::train::pm_loss::whole_loss;
use crate::train::stage_train::tensor;
use crate::train::stage_train_bwd::featurenet_named;
use crate::train::stage_train_gpu::{ParamLayout, upload_stage_params_named};
use crate::train::step::{StepInputs, StepResult, train_step};
use crate::train::whole::network_tensors;

/// A whole step's inputs: `imgs.stage_0 [B, V, 3, H, W]`, `proj.stage_{1,2,3}
/// [B, V, 4, 4]`, the depth range `[B]`, and `depth_gt` / `mask` of stages 0..3.
pub struct FullInputs {
    pub b: usize,
    pub views: usize,
    pub h: usize,
    pub w: usize,
    pub imgs: Vec<f32>,
    pub proj: [Vec<f32>; 3],
    pub depth_min: Vec<f32>,
    pub depth_max: Vec<f32>,
    /// `truth[s]`: stage `s`'s (depth_gt, mask), `[B, H/2^s, W/2^s]`.
    pub truth: [(Vec<f32>, Vec<f32>); 4],
}

fn input(sd: &StateDict, path: &Path, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
    let key = format!("train.input.{name}");
    let t = sd
        .get(&key)
        .ok_or_else(|| Error::format(path, None, format!("tensor `{key}` is missing")))?;
    if t.shape != shape {
        return Err(Error::format(
            path,
            None,
            format!("`{key}` has shape {:?}, expected {shape:?}", t.shape),
        ));
    }
    if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
        return Err(Error::format(path, None, format!("`{key}` element {i} is not finite")));
    }
    Ok(t.data.clone())
}

impl FullInputs {
    /// Reads the inputs of the reference's layout from `sd` (read from `path`);
    /// an error names the file and the tensor.
    pub fn from_state_dict(sd: &StateDict, path: &Path) -> Result<FullInputs> {
        let key = "train.input.imgs.stage_0";
        let shape = sd.get(key).map(|t| t.shape.clone()).unwrap_or_default();
        let &[b, views, 3, h, w] = &shape[..] else {
            return Err(Error::format(
                path,
                None,
                format!("`{key}` is missing or not [B, V, 3, H, W] (has {shape:?})"),
            ));
        };
        if h % 16 != 0 || w % 16 != 0 || views < 3 {
            return Err(Error::format(
                path,
                None,
                format!("{w}x{h} with {views} views: the whole network needs sizes divisible by 16 and 3 views or more"),
            ));
        }
        let proj = |s: usize| input(sd, path, &format!("proj.stage_{s}"), &[b, views, 4, 4]);
        let truth = |s: usize| -> Result<(Vec<f32>, Vec<f32>)> {
            let dims = [b, h >> s, w >> s];
            Ok((
                input(sd, path, &format!("depth_gt.stage_{s}"), &dims)?,
                input(sd, path, &format!("mask.stage_{s}"), &dims)?,
            ))
        };
        Ok(FullInputs {
            b,
            views,
            h,
            w,
            imgs: input(sd, path, "imgs.stage_0", &shape)?,
            proj: [proj(1)?, proj(2)?, proj(3)?],
            depth_min: input(sd, path, "depth_min", &[b])?,
            depth_max: input(sd, path, "depth_max", &[b])?,
            truth: [truth(0)?, truth(1)?, truth(2)?, truth(3)?],
        })
    }

    /// `(dmin, dmax - dmin)` per item, as the head's step takes the depth range.
    pub fn range(&self) -> Vec<f32> {
        self.depth_min
            .iter()
            .zip(&self.depth_max)
            .flat_map(|(&lo, &hi)| [lo, hi - lo])
            .collect()
    }

    /// View `v`'s images of every item, `[B, 3, H, W]`.
    pub fn view(&self, v: usize) -> Vec<f32> {
        let per = 3 * self.h * self.w;
        (0..self.b)
            .flat_map(|i| self.imgs[(i * self.views + v) * per..][..per].iter().copied())
            .collect()
    }
}

/// FeatureNet's tensors of the whole network's state dict on the device, packed
/// in [`featurenet_tensors`]'s order in the returned buffer.
pub fn upload_featurenet(gpu: &Gpu, sd: &StateDict) -> Result<(FeatParams, Arc<GpuBuffer>)> {
    let mut flat: Vec<f32> = Vec::new();
    for t in featurenet_tensors() {
        flat.extend(tensor::<f32>(sd, &t.name, t.len)?);
    }
    let buf = gpu.upload(&[flat.len()], &flat).buffer;
    Ok((FeatParams::packed(&buf, 0), buf))
}

/// The running statistics of FeatureNet and the stages after the forward, from
/// their parameter buffers, and every BatchNorm's `num_batches_tracked` counted
/// up by its calls: `adam1.<name>` (the head's come with its step).
fn backbone_running(gpu: &Gpu, sd: &StateDict, bufs: [(&Arc<GpuBuffer>, &ParamLayout); 2], out: &mut StateDict) -> Result<()> {
    for (buf, layout) in bufs {
        let n = layout.iter().map(|(_, o, l)| o + l).max().unwrap_or(0);
        let all = gpu.read_range(buf, 0, n)?;
        for (name, off, len) in layout.iter().filter(|(n, ..)| n.contains(".running_")) {
            let shape = sd.get(name).map_or_else(|| vec![*len], |t| t.shape.clone());
            out.insert(format!("adam1.{name}"), HostTensor::new(shape, all[*off..off + len].to_vec()));
        }
    }
    Ok(())
}

/// A step's images and stages 1..3's ground truth on the device.
pub struct DeviceInputs {
    pub images: Vec<Fmap>,
    pub truth: Vec<(Fmap, Fmap)>,
}

impl DeviceInputs {
    pub fn upload(gpu: &Gpu, inp: &FullInputs) -> DeviceInputs {
        let images = (0..inp.views)
            .map(|v| Fmap::upload(gpu, inp.b, 3, inp.h, inp.w, &inp.view(v)))
            .collect();
        let truth = (1..=3)
            .map(|s| {
                let (h, w) = (inp.h >> s, inp.w >> s);
                let up = |v: &[f32]| Fmap::upload(gpu, inp.b, 1, h, w, v);
                (up(&inp.truth[s].0), up(&inp.truth[s].1))
            })
            .collect();
        DeviceInputs { images, truth }
    }

    /// What [`record_backbone_step`] reads (the stratified draw at 0.5, as the reference).
    pub fn backbone<'a>(&'a self, inp: &'a FullInputs, update_running: bool, reach: Reach) -> BackboneInputs<'a> {
        BackboneInputs {
            images: &self.images,
            proj: [&inp.proj[0], &inp.proj[1], &inp.proj[2]],
            depth_min: &inp.depth_min,
            depth_max: &inp.depth_max,
            jitter: 0.5,
            truth: std::array::from_fn(|k| (&self.truth[k].0, &self.truth[k].1)),
            update_running,
            reach,
        }
    }
}

/// Runs the backbone's step; returns it with the stage-1 depth `[B, H/2, W/2]`.
fn backbone(
    gpu: &Gpu,
    (sd, inp): (&StateDict, &FullInputs),
    cfg: &LossConfig,
    running: &mut StateDict,
) -> Result<(BackboneStep, Vec<f32>)> {
    let dev = DeviceInputs::upload(gpu, inp);
    let ((feat, fbuf), (stages, sbuf, slayout)) = (upload_featurenet(gpu, sd)?, upload_stage_params_named(gpu, sd)?);
    let mut list = CommandList::new();
    let step = record_backbone_step(gpu, &mut list, (&feat, &stages), &dev.backbone(inp, true, Reach::FeatureNet), cfg)?;
    gpu.prepare(&list)?;
    gpu.run(&list)?;
    let mut at = 0;
    let flayout: ParamLayout = featurenet_tensors()
        .into_iter()
        .map(|t| {
            at += t.len;
            (t.name, at - t.len, t.len)
        })
        .collect();
    backbone_running(gpu, sd, [(&fbuf, &flayout), (&sbuf, &slayout)], running)?;
    let last = &step.tapes.last().expect("three stages").iters[0].depth;
    let mut depth = Vec::new();
    for d in last {
        depth.extend(gpu.read(d)?);
    }
    Ok((step, depth))
}

/// The backbone's outputs and gradients under the reference's names.
fn backbone_tensors(gpu: &Gpu, step: &BackboneStep, (sd, b): (&StateDict, usize), out: &mut StateDict) -> Result<()> {
    for st in &step.tapes {
        for (t, it) in st.iters.iter().enumerate() {
            let mut d = Vec::new();
            for x in &it.depth {
                d.extend(gpu.read(x)?);
            }
            let name = format!("train.output.patchmatch{}.iter{t}.depth", st.stage);
            out.insert(name, HostTensor::new(vec![b, st.h, st.w], d));
        }
    }
    let mut grads: Vec<(String, Vec<f32>)> = Vec::new();
    for s in &step.stages {
        grads.extend(s.grads.read(gpu)?);
    }
    grads.extend(featurenet_named(&step.featurenet_grads(gpu)?));
    for (name, g) in grads {
        let shape = sd.get(&name).map_or_else(|| vec![g.len()], |t| t.shape.clone());
        out.insert(format!("train.grad.{name}"), HostTensor::new(shape, g));
    }
    Ok(())
}

/// Every BatchNorm's `num_batches_tracked` after the step from its count in
/// `counters`, `adam1.<name>`: one count per train-mode call (FeatureNet once per
/// view, the similarity net once per iteration, the pixel-wise net once per
/// source view, the feature-weight net and the head once; the head's `conv3`,
/// which the DDL forward never runs, not at all).
fn batches_tracked(counters: &BTreeMap<String, i64>, views: usize, out: &mut StateDict) {
    for (name, &start) in counters.iter().filter(|(n, _)| n.ends_with(".num_batches_tracked")) {
        let name = name.strip_prefix("module.").unwrap_or(name);
        let stage = |n: &str| n.get(11..12).and_then(|c| c.parse::<usize>().ok()).filter(|s| (1..=3).contains(s));
        let calls = match name {
            n if n.starts_with("feature.") => views,
            n if n.starts_with("upsample_net.conv3.") => 0,
            n if n.starts_with("upsample_net.") => 1,
            n if n.contains(".evaluation.similarity_net.") => stage(n).map_or(0, |s| STAGES[s - 1].iterations),
            n if n.contains(".evaluation.pixel_wise_net.") => views - 1,
            n if n.contains(".feature_weight_net.") => 1,
            _ => 0,
        };
        out.insert(
            format!("adam1.{name}"),
            HostTensor::new(vec![], vec![(start + calls as i64) as f32]),
        );
    }
}

/// The running statistics of `sd` that no call updated (the head's `conv3`), unchanged.
fn unrun_statistics(sd: &StateDict, out: &mut StateDict) {
    for (name, t) in sd.iter().filter(|(n, _)| n.contains(".running_")) {
        let key = format!("adam1.{name}");
        if !out.contains(&key) {
            out.insert(key, t.clone());
        }
    }
}

/// Zero gradients for the learnable tensors no gradient reaches (the head's
/// `conv3` and `res`, which the DDL forward never uses), so that every
/// parameter has its `train.grad.<name>`.
fn unreached_gradients(sd: &StateDict, out: &mut StateDict) -> Result<()> {
    for (name, shape, role) in network_tensors(sd)? {
        let key = format!("train.grad.{name}");
        if role.is_learnable() && !out.contains(&key) {
            let n = shape.iter().product();
            out.insert(key, HostTensor::new(shape, vec![0.0; n]));
        }
    }
    Ok(())
}

/// One Adam step (lr 1e-3) over every learnable tensor of `sd` from the
/// gradients in `out` (`train.grad.<name>`; zero where none is given): `adam1.<name>`.
fn whole_adam(gpu: &Gpu, sd: &StateDict, out: &mut StateDict) -> Result<()> {
    let layout = network_tensors(sd)?;
    let tensors: BTreeMap<String, HostTensor> = sd.iter().map(|(n, t)| (n.to_string(), t.clone())).collect();
    let prm = HeadParams::upload_layout(gpu, &tensors, layout)?;
    let n = prm.n_params;
    let mut grads = vec![0f32; n];
    for e in prm.entries.iter().filter(|e| e.learnable()) {
        if let Some(g) = out
            .get(&format!("train.grad.{}", e.name))
            .filter(|g| g.data.len() == e.range().len())
        {
            grads[e.range()].copy_from_slice(&g.data);
        }
    }
    gpu.queue.write_buffer(prm.grads.raw(), 0, bytemuck::cast_slice(&grads));
    let adam = Adam::new(gpu, AdamConfig::default());
    let mut list = CommandList::new();
    let zeros = |list: &mut CommandList| {
        let buf = gpu.buffer(4 * n as u64);
        record_fill(gpu, list, "adam", &buf, 0, n, 0.0);
        ParamSlice::new(buf, 0, n)
    };
    let (m, v) = (zeros(&mut list), zeros(&mut list));
    adam.record_step(gpu, &mut list, &prm.all_params(), &prm.all_grads(), &m, &v);
    adam.set_step(gpu, 1);
    gpu.run(&list)?;
    let params = gpu.read_range(&prm.params, 0, n)?;
    for e in prm.entries.iter().filter(|e| e.learnable()) {
        let shape = sd.get(&e.name).map(|t| t.shape.clone()).unwrap_or_else(|| vec![e.range().len()]);
        out.insert(format!("adam1.{}", e.name), HostTensor::new(shape, params[e.range()].to_vec()));
    }
    Ok(())
}

/// One end-to-end step of the whole network `sd` (names without `module.`) on
/// `inp`: `train.loss` (the whole loss), `train.output.*` (the five PatchMatch
/// depths and the head's maps), `train.grad.<param>` for every parameter and,
/// with `adam_step`, `adam1.<name>` for every tensor: the learnable ones after
/// one Adam step, the running statistics as the train-mode forward updated them
/// and the `num_batches_tracked` of `counters` (the starting counts) counted up.
/// The terms are the head's, with `total` and `depth` the whole loss's.
pub fn full_step(gpu: &Gpu, (sd, counters): (&StateDict, &BTreeMap<String, i64>), inp: &FullInputs, adam_step: bool) -> Result<StepResult> {
    let cfg = LossConfig::default();
    let mut running = StateDict::new();
    let (step, depth1) = backbone(gpu, (sd, inp), &cfg, &mut running)?;
    let head: BTreeMap<String, HostTensor> = sd
        .iter()
        .filter(|(n, _)| n.starts_with("upsample_net."))
        .map(|(n, t)| (n.to_string(), t.clone()))
        .collect();
    let range = inp.range();
    let hi = StepInputs {
        batch: inp.b,
        h: inp.h,
        w: inp.w,
        image: inp.view(0),
        depth: depth1,
        depth_gt: inp.truth[0].0.clone(),
        mask: inp.truth[0].1.clone(),
        range,
        batched: true,
    };
    let StepResult {
        mut terms,
        mut tensors,
        running: head_running,
    } = train_step(gpu, &head, &hi, false)?;
    let pm = gpu.read_range(&step.terms, 0, 5)?;
    (terms.total, terms.depth) = whole_loss(&cfg, &terms, &pm);
    tensors.insert("train.loss", HostTensor::new(vec![1], vec![terms.total]));
    // the whole network's file names the mixture weight of mode 0 `pi`
    for kind in ["output", "grad_output"] {
        if let Some(t) = tensors.remove(&format!("train.{kind}.pi0")) {
            tensors.insert(format!("train.{kind}.pi"), t);
        }
    }
    backbone_tensors(gpu, &step, (sd, inp.b), &mut tensors)?;
    unreached_gradients(sd, &mut tensors)?;
    if adam_step {
        whole_adam(gpu, sd, &mut tensors)?;
        for (name, t) in head_running {
            running.insert(format!("adam1.{name}"), t);
        }
        batches_tracked(counters, inp.views, &mut running);
        unrun_statistics(sd, &mut running);
        for (name, t) in running.into_vec() {
            tensors.insert(name, t);
        }
    }
    Ok(StepResult {
        terms,
        tensors,
        running: Vec::new(),
    })
}
