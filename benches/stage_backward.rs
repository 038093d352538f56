//! Benchmark: the three PatchMatch stages in train mode on the device, forward
//! (src/train/stage_train_gpu.rs) and backward (src/train/stage_train_gpu_bwd.rs),
//! at the reference training step's size: a batch of two 320x240 views with four
//! sources each (stage 1 160x120), the bundled DDL-MVS weights, random features
//! and depth gradients. Fastest of `RUNS` warm runs of each list.
//! Run: `cargo bench --bench stage_backward`.

use ddlmvs::gpu::{CommandList, Gpu, GpuTensor};
use ddlmvs::io::checkpoint::StateDict;
use ddlmvs::model::Weights;
use ddlmvs::model::patchmatch::STAGES;
use ddlmvs::nn::fmap::Fmap;
use ddlmvs::train::rng::Rng;
use ddlmvs::train::stage_train::StageBatch;
use ddlmvs::train::stage_train_gpu::{record_patchmatch_forward, upload_stage_params};
use ddlmvs::train::stage_train_gpu_bwd::record_patchmatch_backward;

// shared with the shapes bench, which uses its other helper
#[allow(dead_code)]
#[path = "../tests/common/pinhole.rs"]
mod pinhole;

const RUNS: usize = 2;
const B: usize = 2;
const VIEWS: usize = 5;
const SIZE1: (usize, usize) = (120, 160);

fn random(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| 2.0 * rng.uniform_f32() - 1.0).collect()
}

/// Fastest of `RUNS` runs of `list` after one warm-up (pipeline compilation), in seconds.
fn fastest(gpu: &Gpu, list: &CommandList) -> f64 {
    gpu.run(list).expect("warm-up run");
    (0..RUNS)
        .map(|_| {
            let t = std::time::Instant::now();
            gpu.run(list).expect("run");
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let gpu = Gpu::new().expect("no GPU adapter");
    let mut sd = StateDict::new();
    for (name, t) in Weights::bundled_ddl().expect("bundled weights").tensors {
        sd.insert(name, t);
    }
    let mut rng = Rng::new(7);
    let feats: Vec<[Fmap; 3]> = (0..VIEWS)
        .map(|_| {
            std::array::from_fn(|s| {
                let (c, h, w) = (STAGES[s].channels, SIZE1.0 >> s, SIZE1.1 >> s);
                Fmap::upload(&gpu, B, c, h, w, &random(&mut rng, B * c * h * w))
            })
        })
        .collect();
    let proj = pinhole::side_by_side(B, VIEWS, SIZE1);
    let inp = StageBatch {
        b: B,
        views: VIEWS,
        features: &feats,
        proj: [&proj[0], &proj[1], &proj[2]],
        depth_min: &[1.0, 1.2],
        depth_max: &[2.0, 2.5],
        jitter: 0.5,
        size1: SIZE1,
    };
    let params = upload_stage_params(&gpu, &sd).expect("stage parameters");
    let mut fwd = CommandList::new();
    let tapes = record_patchmatch_forward(&gpu, &mut fwd, &params, &inp, false).expect("forward");
    let t_fwd = fastest(&gpu, &fwd);
    let ddepth: Vec<Vec<GpuTensor>> = tapes
        .iter()
        .flat_map(|st| st.iters.iter().map(move |_| st))
        .map(|st| (0..B).map(|_| gpu.upload(&[st.h, st.w], &random(&mut rng, st.h * st.w))).collect())
        .collect();
    let mut bwd = CommandList::new();
    record_patchmatch_backward(&gpu, &mut bwd, &params, &inp, &tapes, &ddepth).expect("backward");
    let t_bwd = fastest(&gpu, &bwd);
    println!(
        "three PatchMatch stages in train mode, B = {B}, {} sources, stage 1 {}x{} on {}: forward {:.3} s, backward {:.3} s (fastest of {RUNS} warm runs)",
        VIEWS - 1,
        SIZE1.1,
        SIZE1.0,
        gpu.adapter_name,
        t_fwd,
        t_bwd
    );
}
