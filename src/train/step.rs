//! One training step from a file: the check of the training graph against
//! the original code's tensors (`ddlmvs train-step`).

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu};
use crate::io::checkpoint::StateDict;
use crate::nn::fmap::ParamSlice;
use crate::nn::reduce::record_fill;
use crate::tensor::HostTensor;
use crate::train::adam::{Adam, AdamConfig};
use crate::train::head::{HeadParams, OUTPUT_CHANNELS, TrainGraph};
use crate::train::loss::{LossConfig, LossTerms, read_terms};

/// The inputs of one step, batched.
pub struct StepInputs {
    /// B, and the crop's H and W.
    pub batch: usize,
    pub h: usize,
    pub w: usize,
    /// The reference image `[B, 3, H, W]`.
    pub image: Vec<f32>,
    /// The backbone's stage-1 depth `[B, 1, H/2, W/2]`.
    pub depth: Vec<f32>,
    /// Ground truth and its mask `[B, 1, H, W]`.
    pub depth_gt: Vec<f32>,
    pub mask: Vec<f32>,
    /// `(dmin, R)` per item.
    pub range: Vec<f32>,
    /// Whether the file's tensors had a leading batch axis (outputs are shaped alike).
    pub batched: bool,
}

impl StepInputs {
    /// Reads `train.input.{image, depth, depth_gt, mask}` (each with or without a
    /// leading batch axis) and the depth range from `train.input.depth_min/max`,
    /// else `eval.input.depth_min/max` (one value, or one per item).
    pub fn from_state_dict(sd: &StateDict, path: &Path) -> Result<StepInputs> {
        let image = tensor(sd, path, "train.input.image")?;
        let batched = image.shape.len() == 4;
        let (b, h, w) = match image.shape.as_slice() {
            [3, h, w] => (1, *h, *w),
            [b, 3, h, w] => (*b, *h, *w),
            s => {
                return Err(Error::format(
                    path,
                    None,
                    format!("`train.input.image` has shape {s:?}, expected [3, H, W] or [B, 3, H, W]"),
                ));
            }
        };
        if h % 8 != 0 || w % 8 != 0 {
            return Err(Error::format(path, None, format!("crop {w}x{h} is not a multiple of 8")));
        }
        let plane = |n: &str, hh: usize, ww: usize| read_plane(sd, path, n, [b, hh, ww]);
        Ok(StepInputs {
            batch: b,
            h,
            w,
            image: image.data.clone(),
            depth: plane("train.input.depth", h / 2, w / 2)?,
            depth_gt: plane("train.input.depth_gt", h, w)?,
            mask: plane("train.input.mask", h, w)?,
            range: depth_range(sd, path, b)?,
            batched,
        })
    }
}

/// The tensor `n` of `sd` (read from `path`), or an error naming both.
fn tensor<'a>(sd: &'a StateDict, path: &Path, n: &str) -> Result<&'a HostTensor> {
    sd.get(n)
        .ok_or_else(|| Error::format(path, None, format!("tensor `{n}` is missing")))
}

/// The finite values of the map `n`, shaped [b, h, w] with or without the batch axis
/// (or [b, 1, h, w]).
fn read_plane(sd: &StateDict, path: &Path, n: &str, [b, hh, ww]: [usize; 3]) -> Result<Vec<f32>> {
    let t = tensor(sd, path, n)?;
    let ok = t.shape == [hh, ww] || t.shape == [b, hh, ww] || t.shape == [b, 1, hh, ww] || (b == 1 && t.shape == [1, hh, ww]);
    if !ok {
        return Err(Error::format(
            path,
            None,
            format!(
                "`{n}` has shape {:?}, expected [{b}, {hh}, {ww}] (or without the batch axis)",
                t.shape
            ),
        ));
    }
    if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
        return Err(Error::format(path, None, format!("`{n}` element {i} is not finite")));
    }
    Ok(t.data.clone())
}

/// (dmin, dmax - dmin) per item from `train.input.depth_min/max`, else
/// `eval.input.depth_min/max` (one value, or one per item).
fn depth_range(sd: &StateDict, path: &Path, b: usize) -> Result<Vec<f32>> {
    let scalar = |n: &str| -> Option<&HostTensor> { sd.get(&format!("train.input.{n}")).or_else(|| sd.get(&format!("eval.input.{n}"))) };
    let (Some(dmin), Some(dmax)) = (scalar("depth_min"), scalar("depth_max")) else {
        return Err(Error::format(
            path,
            None,
            "no depth range: neither `train.input.depth_min/max` nor `eval.input.depth_min/max`",
        ));
    };
    let mut range = Vec::with_capacity(2 * b);
    for i in 0..b {
        let pick = |t: &HostTensor, n: &str| -> Result<f32> {
            match t.data.len() {
                1 => Ok(t.data[0]),
                l if l == b => Ok(t.data[i]),
                l => Err(Error::format(path, None, format!("`{n}` has {l} values for a batch of {b}"))),
            }
        };
        let (lo, hi) = (pick(dmin, "depth_min")?, pick(dmax, "depth_max")?);
        if !(lo.is_finite() && hi.is_finite() && hi > lo) {
            return Err(Error::format(
                path,
                None,
                format!("depth range {lo}..{hi} of item {i} is not a finite, increasing range"),
            ));
        }
        range.extend([lo, hi - lo]);
    }
    Ok(range)
}

/// What one step produced, under the reference's names.
pub struct StepResult {
    pub terms: LossTerms,
    pub tensors: StateDict,
    /// The head's BatchNorm running statistics after the step's train-mode forward.
    pub running: Vec<(String, HostTensor)>,
}

/// Runs one train-mode forward and backward of the head `head` (PyTorch
/// names, `upsample_net.` prefix) on `inputs`; with `adam_step`, also one Adam
/// step (lr 1e-3) and the parameters and running statistics after it.
pub fn train_step(gpu: &Gpu, head: &BTreeMap<String, HostTensor>, inputs: &StepInputs, adam_step: bool) -> Result<StepResult> {
    let hp = HeadParams::upload(gpu, head)?;
    let (b, h, w) = (inputs.batch, inputs.h, inputs.w);
    let graph = TrainGraph::record(gpu, &hp, b, h, w, &LossConfig::default(), true)?;
    graph.write_inputs(gpu, &inputs.image, &inputs.depth, &inputs.depth_gt, &inputs.mask, &inputs.range)?;
    gpu.prepare(&graph.list)?;
    gpu.run(&graph.list)?;
    let terms = read_terms(gpu, &graph.terms)?;
    let running = hp.download(gpu)?.into_iter().filter(|(n, _)| n.contains(".running_")).collect();
    let mut out = StateDict::new();
    out.insert("train.loss", HostTensor::new(vec![1], vec![terms.total]));
    let shape = |batched: bool| if batched { vec![b, h, w] } else { vec![h, w] };
    let n = h * w;
    let split = |all: &[f32], channels: usize, k: usize| -> Vec<f32> {
        (0..b)
            .flat_map(|i| all[(i * channels + k) * n..(i * channels + k + 1) * n].iter().copied())
            .collect()
    };
    let outs = graph.out.read(gpu)?;
    let douts = graph.dout.read(gpu)?;
    for (k, name) in OUTPUT_CHANNELS.iter().enumerate() {
        out.insert(
            format!("train.output.{name}"),
            HostTensor::new(shape(inputs.batched), split(&outs, 8, k)),
        );
        out.insert(
            format!("train.grad_output.{name}"),
            HostTensor::new(shape(inputs.batched), split(&douts, 7, k)),
        );
    }
    out.insert("train.output.mode_mask", HostTensor::new(shape(inputs.batched), split(&outs, 8, 7)));
    for (name, t) in hp.download_grads(gpu)? {
        out.insert(format!("train.grad.{name}"), t);
    }
    if adam_step {
        let adam = Adam::new(gpu, AdamConfig::default());
        let zeros = |gpu: &Gpu, list: &mut CommandList| {
            let buf = gpu.buffer(hp.n_params as u64 * 4);
            record_fill(gpu, list, "adam", &buf, 0, hp.n_params, 0.0);
            ParamSlice::new(buf, 0, hp.n_params)
        };
        let mut list = CommandList::new();
        let (m, v) = (zeros(gpu, &mut list), zeros(gpu, &mut list));
        adam.record_step(gpu, &mut list, &hp.all_params(), &hp.all_grads(), &m, &v);
        adam.set_step(gpu, 1);
        gpu.run(&list)?;
        for (name, t) in hp.download(gpu)? {
            out.insert(format!("adam1.{name}"), t);
        }
    }
    Ok(StepResult {
        terms,
        tensors: out,
        running,
    })
}
