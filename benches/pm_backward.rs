//! Benchmark: the PatchMatch training backward kernels (src/nn/patchmatch_train.rs)
//! at the sizes of the reference training step (320x240 input; stage 3 is
//! 40x30 with 48 hypotheses at its first iteration, stage 2 80x60 with 16,
//! stage 1 160x120 with 8), for one source view of one item: time of each
//! kernel group (run_timed's labels), fastest of `RUNS` warm runs.
//! Run: `cargo bench --bench pm_backward`.

use ddlmvs::gpu::{CommandList, Gpu};
use ddlmvs::nn::patchmatch_train::*;

#[path = "../tests/common/pm_train.rs"]
mod pm_train;

const RUNS: usize = 2;

/// (stage, width, height, hypotheses, channels, groups, evaluation dilation)
const STAGES: [(usize, usize, usize, usize, usize, usize, usize); 3] =
    [(3, 40, 30, 48, 64, 8, 1), (2, 80, 60, 16, 32, 8, 3), (1, 160, 120, 8, 16, 4, 5)];

fn fill(n: usize, seed: u32, lo: f32, hi: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2654435761) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            lo + (hi - lo) * (s >> 8) as f32 / 16777216.0
        })
        .collect()
}

/// One stage's backward kernels; `want_vw`: the view weights' gradient too (the
/// graph wants it at stage 3's first iteration only).
fn stage_list(gpu: &Gpu, (w, h, nh, c, g, ed): (usize, usize, usize, usize, usize, usize), want_vw: bool) -> CommandList {
    let hw = w * h;
    let up = |n: usize, seed: u32, lo: f32, hi: f32| gpu.upload(&[n], &fill(n, seed, lo, hi));
    let rows = [[1.01, 0.01, -0.5, 2.0], [-0.01, 0.99, 0.4, -1.0], [0.0, 0.0, 1.0, 0.01]];
    let (hyp, src, dwf) = (up(nh * hw, 1, 0.5, 0.8), up(c * hw, 2, -1.0, 1.0), up(c * nh * hw, 3, -1.0, 1.0));
    let (wf, dsrc) = (gpu.tensor(&[c * nh * hw]), gpu.tensor(&[c * hw]));
    let shape = WarpShape { w, h, nh, c };
    let mut list = CommandList::new();
    let fwd = WarpTrain {
        rows,
        src: &src,
        hyp: &hyp,
        shape,
    };
    record_warp_train(gpu, &mut list, &fwd, &wf).expect("warp forward");
    let bwd = WarpBwd {
        rows,
        hyp: &hyp,
        dwf: &dwf,
        dsrc: &dsrc,
        shape,
        accumulate: false,
    };
    record_warp_bwd(gpu, &mut list, &bwd).expect("warp backward");
    let (dagg, agg, vw, dfr, dvw) = (
        up(g * nh * hw, 4, -1.0, 1.0),
        up(g * nh * hw, 5, -1.0, 1.0),
        up(4 * hw, 6, 0.1, 1.0),
        gpu.tensor(&[c * hw]),
        gpu.tensor(&[4 * hw]),
    );
    let corr = CorrelationBwd {
        dagg: &dagg,
        agg: &agg,
        vw: &vw,
        wf: &wf,
        fr: &src,
        dwf: &dwf,
        dfr: &dfr,
        dvw: &dvw,
        shape: CorrShape { hw, nh, c, g, nv: 4 },
        view: 0,
        first: true,
        want_vw,
    };
    record_correlation_bwd(gpu, &mut list, &corr).expect("correlation backward");
    let (cost, fw, off, dscore) = (
        up(nh * hw, 7, -2.0, 2.0),
        up(9 * hw, 8, 0.2, 1.0),
        up(18 * hw, 9, -1.0, 1.0),
        up(nh * hw, 10, -1.0, 1.0),
    );
    let shape = AggShape {
        w,
        h,
        nh,
        ed,
        inv_dmax: 1.0 / 0.8,
        inv_dmin: 1.0 / 0.5,
        sigma: 0.025,
    };
    pm_train::record_aggregate(gpu, &mut list, [&hyp, &cost, &fw, &off, &dscore], shape);
    list
}

fn main() {
    let gpu = Gpu::new().expect("gpu");
    println!("PatchMatch training backward, one source view of one item, fastest of {RUNS} warm runs");
    for (stage, w, h, nh, c, g, ed) in STAGES {
        let list = stage_list(&gpu, (w, h, nh, c, g, ed), stage == 3);
        gpu.run(&list).expect("warm-up");
        let mut best: Vec<(&str, f64)> = Vec::new();
        for _ in 0..RUNS {
            let t = gpu.run_timed(&list).expect("timed run");
            for (i, (label, secs, _)) in t.iter().enumerate() {
                match best.get_mut(i) {
                    Some(b) => b.1 = b.1.min(*secs),
                    None => best.push((label, *secs)),
                }
            }
        }
        let sorts = list.dispatches.iter().filter(|d| d.label == "tap_sort").count();
        println!("stage {stage}: {w}x{h}, {nh} hypotheses, {c} channels; {sorts} tap-sort dispatches in all");
        for (label, secs) in best {
            println!("  {label:24} {:8.2} ms", secs * 1e3);
        }
    }
}
