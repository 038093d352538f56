//! Packed parameter vectors of the training layers (src/nn/mlp_train.rs's
//! `MlpTensor` lists: the MLP blocks, FeatureNet): random values by kind,
//! the learnable part and the running statistics.

use ddlmvs::nn::mlp_train::MlpTensor;

use super::Rng;

/// Every tensor of `ts` packed one after another, with values of its kind.
pub fn random_params(rng: &mut Rng, ts: &[MlpTensor]) -> Vec<f32> {
    let mut flat = Vec::new();
    for t in ts {
        let (lo, hi) = match t.name.rsplit('.').next().unwrap() {
            "running_mean" => (-0.5, 0.5),
            "running_var" => (0.5, 2.0),
            "bias" => (-0.3, 0.3),
            _ if t.name.contains(".bn.") => (0.5, 1.5),
            _ => (-0.7, 0.7),
        };
        flat.extend(rng.vec(t.len, lo, hi));
    }
    flat
}

/// The learnable tensors of a packed vector, packed (the gradients' layout).
pub fn learnable_part(ts: &[MlpTensor], flat: &[f32]) -> Vec<f32> {
    parts(ts, flat, |t| t.learnable).concat()
}

/// (running mean, running var) of each BatchNorm layer of a packed vector, in order.
pub fn running_part(ts: &[MlpTensor], flat: &[f32]) -> Vec<Vec<f32>> {
    parts(ts, flat, |t| t.name.contains("running"))
}

fn parts(ts: &[MlpTensor], flat: &[f32], keep: impl Fn(&MlpTensor) -> bool) -> Vec<Vec<f32>> {
    let mut out = Vec::new();
    let mut at = 0;
    for t in ts {
        if keep(t) {
            out.push(flat[at..at + t.len].to_vec());
        }
        at += t.len;
    }
    out
}

/// The bit patterns (for same-bits checks).
pub fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Running statistics `[mean0, var0, mean1, var1, ...]` after one train-mode
/// call whose layer `i` had batch mean `m`, biased variance `v` over `n`
/// values (`calls[i] = (m, v, n)`; momentum 0.1, unbiased variance).
pub fn update_running(stats: &mut [Vec<f32>], calls: &[(&[f32], &[f32], usize)]) {
    use ddlmvs::nn::batchnorm::{BN_MOMENTUM, bn_running_update_cpu};
    for (i, &(m, v, n)) in calls.iter().enumerate() {
        let (rm, rv) = stats.split_at_mut(2 * i + 1);
        bn_running_update_cpu(&mut rm[2 * i], &mut rv[0], m, v, n, BN_MOMENTUM);
    }
}
