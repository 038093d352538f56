//! Every PatchMatch and resampling kernel on the GPU against its plain Rust
//! CPU version, on small random inputs. Tolerances are stated and printed.

mod common;

use common::{Rng, gpu, max_diff};
use ddlmvs::gpu::{CommandList, Gpu, GpuTensor, Shader};
use ddlmvs::nn::Mlp;
use ddlmvs::nn::patchmatch_ops::*;
use ddlmvs::nn::resize::{Filter, Planes, Resampling, cpu_resize, record_resize_planes};

const DMIN: f32 = 0.5;
const DMAX: f32 = 0.8;

fn random_mlp(rng: &mut Rng, g: usize) -> Mlp {
    let bn = |rng: &mut Rng, n: usize| {
        [
            rng.vec(n, 0.5, 1.5),
            rng.vec(n, -0.3, 0.3),
            rng.vec(n, -0.2, 0.2),
            rng.vec(n, 0.5, 1.5),
        ]
    };
    let (w0, b0, w1, b1, w2) = (
        rng.vec(16 * g, -0.8, 0.8),
        bn(rng, 16),
        rng.vec(128, -0.5, 0.5),
        bn(rng, 8),
        rng.vec(8, -1.0, 1.0),
    );
    Mlp::fold(
        g,
        &w0,
        [&b0[0], &b0[1], &b0[2], &b0[3]],
        &w1,
        [&b1[0], &b1[1], &b1[2], &b1[3]],
        &w2,
        0.1,
    )
}

fn depths(rng: &mut Rng, n: usize) -> Vec<f32> {
    rng.vec(n, DMIN + 0.01, DMAX - 0.01)
}

/// A plausible source-from-reference warp: near identity, positive depth.
fn warp_rows(rng: &mut Rng) -> [[f32; 4]; 3] {
    [
        [
            1.0 + rng.range(-0.05, 0.05),
            rng.range(-0.02, 0.02),
            rng.range(-0.5, 0.5),
            rng.range(-1.0, 1.0),
        ],
        [
            rng.range(-0.02, 0.02),
            1.0 + rng.range(-0.05, 0.05),
            rng.range(-0.5, 0.5),
            rng.range(-1.0, 1.0),
        ],
        [rng.range(-0.002, 0.002), rng.range(-0.002, 0.002), 1.0, rng.range(-0.05, 0.05)],
    ]
}

fn check(name: &str, got: &[f32], want: &[f32], tol: f32) {
    let (abs, rel) = max_diff(got, want);
    println!("{name}: max |gpu - cpu| = {abs:.3e} (relative {rel:.3e}); tolerance {tol:.0e} relative");
    assert!(rel <= tol, "{name}: relative difference {rel:.3e} > {tol:.0e}");
}

fn up(g: &Gpu, shape: &[usize], d: &[f32]) -> GpuTensor {
    g.upload(shape, d)
}

const S: PmShape = PmShape { h: 7, w: 9, c: 32, g: 8 };

#[test]
fn hypotheses_all_modes_match_cpu() {
    let g = gpu();
    let mut rng = Rng::new(1);
    let hw = S.h * S.w;
    for (jitter, seed) in [(Some(0.5), 0u32), (None, 7)] {
        let prm = PmParams::new(DMIN, DMAX, 0.0125, jitter, seed);
        let pb = g.uniform(&prm.bytes());
        let offs = rng.vec(32 * hw, -2.0, 2.0);
        let prev = depths(&mut rng, hw);
        for (init, ns, p, pd) in [
            (true, 48usize, 16usize, 2usize),
            (true, 48, 0, 2),
            (false, 16, 16, 2),
            (false, 8, 8, 4),
            (false, 8, 0, 6),
        ] {
            let t_off = up(&g, &[2 * p.max(1), S.h, S.w], &offs[..2 * p.max(1) * hw]);
            let t_prev = up(&g, &[S.h, S.w], &prev);
            let out = g.tensor(&[ns + p, S.h, S.w]);
            let mut list = CommandList::new();
            let inputs = HypothesisInputs {
                params: &pb,
                prev_depth: (!init).then_some(&t_prev),
                prop_offsets: Some(&t_off),
                samples: ns,
                prop_dilation: pd,
            };
            record_hypotheses(&g, &mut list, &inputs, &out, S);
            g.run(&list).unwrap();
            let want = hypotheses_cpu(&prm, (!init).then_some(&prev[..]), &offs, S, ns, p, pd);
            check(
                &format!("hypotheses init={init} ns={ns} p={p} jitter={jitter:?}"),
                &g.read(&out).unwrap(),
                &want,
                1e-5,
            );
        }
    }
}

#[test]
fn seeded_jitter_differs_between_seeds_and_stays_in_strata() {
    let s = PmShape { h: 4, w: 5, c: 8, g: 2 };
    let a = hypotheses_cpu(&PmParams::new(DMIN, DMAX, 0.025, None, 1), None, &[], s, 48, 0, 2);
    let b = hypotheses_cpu(&PmParams::new(DMIN, DMAX, 0.025, None, 2), None, &[], s, 48, 0, 2);
    let differing = a.iter().zip(&b).filter(|(x, y)| x != y).count();
    println!("seeded jitter: {differing} of {} samples differ between seeds 1 and 2", a.len());
    assert!(differing > a.len() / 2);
    // every sample k lies in its inverse-depth stratum
    let (lo, hi) = (1.0 / DMAX, 1.0 / DMIN);
    for (i, d) in a.iter().enumerate() {
        let k = (i / 20) as f32;
        let inv = 1.0 / d;
        assert!(
            inv >= lo + k / 48.0 * (hi - lo) - 1e-6 && inv <= lo + (k + 1.0) / 48.0 * (hi - lo) + 1e-6,
            "sample {i} outside its stratum"
        );
    }
}

#[test]
fn feature_weights_match_cpu() {
    let g = gpu();
    let mut rng = Rng::new(2);
    let hw = S.h * S.w;
    let feat = rng.vec(hw * S.c, -1.0, 1.0);
    let offs = rng.vec(18 * hw, -1.5, 1.5);
    let mlp = random_mlp(&mut rng, S.g);
    let out = g.tensor(&[9, S.h, S.w]);
    let mut list = CommandList::new();
    record_feature_weights(
        &g,
        &mut list,
        &up(&g, &[S.h, S.w, S.c], &feat),
        EvalOffsets {
            offsets: &up(&g, &[18, S.h, S.w], &offs),
            dilation: 3,
        },
        &mlp.to_gpu(&g),
        &out,
        S,
    );
    g.run(&list).unwrap();
    check(
        "feature weights",
        &g.read(&out).unwrap(),
        &feature_weights_cpu(&feat, &offs, &mlp, S, 3),
        1e-5,
    );
}

#[test]
fn view_weight_warp_similarity_match_cpu() {
    let g = gpu();
    let mut rng = Rng::new(3);
    let hw = S.h * S.w;
    let nh = 12;
    let (rf, sf) = (rng.vec(hw * S.c, -1.0, 1.0), rng.vec(hw * S.c, -1.0, 1.0));
    let hyp = depths(&mut rng, nh * hw);
    let rows = warp_rows(&mut rng);
    let mlp = random_mlp(&mut rng, S.g);
    let (t_rf, t_sf, t_hyp) = (
        up(&g, &[S.h, S.w, S.c], &rf),
        up(&g, &[S.h, S.w, S.c], &sf),
        up(&g, &[nh, S.h, S.w], &hyp),
    );
    let mlp_b = mlp.to_gpu(&g);
    // view weights of two views (index 0 and 1) into one [2, H, W] tensor
    let vw = g.tensor(&[2, S.h, S.w]);
    let sims = [g.tensor(&[S.g, nh, S.h, S.w]), g.tensor(&[S.g, nh, S.h, S.w])];
    // view 0 warps the source, view 1 the reference itself
    let warps: Vec<_> = (0..2u32).map(|v| g.uniform(&warp_bytes(&rows, v, v == 0))).collect();
    let views: Vec<GpuWarpView> = (0..2)
        .map(|v| WarpView {
            warp: &warps[v],
            ref_feat: &t_rf,
            src_feat: if v == 0 { &t_sf } else { &t_rf },
            hyp: &t_hyp,
            src_size: (S.h, S.w),
        })
        .collect();
    let mut list = CommandList::new();
    for (view, sim) in views.iter().zip(&sims) {
        record_view_weight(&g, &mut list, view, &mlp_b, &vw, sim, S);
    }
    g.run(&list).unwrap();
    check(
        "stored correlations of view 0",
        &g.read(&sims[0]).unwrap(),
        &correlations_cpu(&rows, &rf, &sf, &hyp, S),
        1e-5,
    );
    let mut want = view_weight_cpu(&rows, &rf, &sf, &hyp, &mlp, S);
    want.extend(view_weight_cpu(&rows, &rf, &rf, &hyp, &mlp, S));
    let vw_host = g.read(&vw).unwrap();
    check("pixel-wise view weights", &vw_host, &want, 1e-5);

    // warp + accumulate over the two views, then similarity
    let agg = g.tensor(&[S.g, nh, S.h, S.w]);
    let mut list = CommandList::new();
    for view in &views {
        record_warp_accumulate(&g, &mut list, view, &vw, &agg, S);
    }
    let cost = g.tensor(&[nh, S.h, S.w]);
    record_similarity(&g, &mut list, &agg, &vw, &mlp_b, &cost, S);
    g.run(&list).unwrap();
    let mut agg_cpu = vec![0f32; S.g * nh * hw];
    let host = |src_feat| WarpView {
        warp: &rows,
        ref_feat: &rf[..],
        src_feat,
        hyp: &hyp[..],
        src_size: (S.h, S.w),
    };
    warp_accumulate_cpu(&host(&sf), &vw_host, 0, true, &mut agg_cpu, S);
    warp_accumulate_cpu(&host(&rf), &vw_host, 1, false, &mut agg_cpu, S);
    check(
        "warp + group correlation + weighted accumulation",
        &g.read(&agg).unwrap(),
        &agg_cpu,
        1e-5,
    );
    // the same sum from the stored correlations
    let agg2 = g.tensor(&[S.g, nh, S.h, S.w]);
    let mut list = CommandList::new();
    for v in 0..2u32 {
        record_accumulate(
            &g,
            &mut list,
            &g.uniform(&warp_bytes(&rows, v, v == 0)),
            &sims[v as usize],
            &vw,
            &agg2,
            S,
        );
    }
    g.run(&list).unwrap();
    check("weighted sum of stored correlations", &g.read(&agg2).unwrap(), &agg_cpu, 1e-5);
    check(
        "similarity MLP",
        &g.read(&cost).unwrap(),
        &similarity_cpu(&agg_cpu, &vw_host, &mlp, S, nh),
        1e-5,
    );
}

#[test]
fn warp_behind_camera_samples_zero() {
    // q_z <= 1e-3 must give a zero correlation: with t_z very negative every
    // hypothesis lands behind the source camera.
    let mut rng = Rng::new(4);
    let hw = S.h * S.w;
    let mut rows = warp_rows(&mut rng);
    rows[2][3] = -10.0;
    let (rf, sf) = (rng.vec(hw * S.c, -1.0, 1.0), rng.vec(hw * S.c, -1.0, 1.0));
    let hyp = depths(&mut rng, 2 * hw);
    let mut agg = vec![1f32; S.g * 2 * hw];
    let host = WarpView {
        warp: &rows,
        ref_feat: &rf[..],
        src_feat: &sf[..],
        hyp: &hyp[..],
        src_size: (S.h, S.w),
    };
    warp_accumulate_cpu(&host, &vec![1.0; hw], 0, true, &mut agg, S);
    assert!(agg.iter().all(|v| *v == 0.0), "behind-camera samples must be zero");
    let g = gpu();
    let out = g.tensor(&[S.g, 2, S.h, S.w]);
    let mut list = CommandList::new();
    let wb = g.uniform(&warp_bytes(&rows, 0, true));
    let (t_rf, t_sf, t_hyp, t_vw) = (
        up(&g, &[S.h, S.w, S.c], &rf),
        up(&g, &[S.h, S.w, S.c], &sf),
        up(&g, &[2, S.h, S.w], &hyp),
        up(&g, &[1, S.h, S.w], &vec![1.0; hw]),
    );
    let view = WarpView {
        warp: &wb,
        ref_feat: &t_rf,
        src_feat: &t_sf,
        hyp: &t_hyp,
        src_size: (S.h, S.w),
    };
    record_warp_accumulate(&g, &mut list, &view, &t_vw, &out, S);
    g.run(&list).unwrap();
    let got = g.read(&out).unwrap();
    println!(
        "behind-camera warp: max |agg| = {:e} (must be 0)",
        got.iter().fold(0f32, |a, v| a.max(v.abs()))
    );
    assert!(got.iter().all(|v| *v == 0.0));
}

#[test]
fn score_softmax_regression_and_confidence_match_cpu() {
    let g = gpu();
    let mut rng = Rng::new(5);
    let hw = S.h * S.w;
    let prm = PmParams::new(DMIN, DMAX, 0.025, Some(0.5), 0);
    let pb = g.uniform(&prm.bytes());
    for (nh, inverse) in [(16usize, false), (8, true)] {
        let mut hyp = depths(&mut rng, nh * hw);
        // per pixel, descending depth along the hypothesis axis (as stage 1 has)
        for p in 0..hw {
            let mut col: Vec<f32> = (0..nh).map(|d| hyp[d * hw + p]).collect();
            col.sort_by(|a, b| b.total_cmp(a));
            for d in 0..nh {
                hyp[d * hw + p] = col[d];
            }
        }
        let cost = rng.vec(nh * hw, -3.0, 3.0);
        let fw = rng.vec(9 * hw, 0.05, 1.0);
        let offs = rng.vec(18 * hw, -1.5, 1.5);
        let (prob, depth) = (g.tensor(&[nh, S.h, S.w]), g.tensor(&[S.h, S.w]));
        let conf = g.tensor(&[S.h, S.w]);
        let mut list = CommandList::new();
        let t_hyp = up(&g, &[nh, S.h, S.w], &hyp);
        let (t_cost, t_fw, t_offs) = (
            up(&g, &[nh, S.h, S.w], &cost),
            up(&g, &[9, S.h, S.w], &fw),
            up(&g, &[18, S.h, S.w], &offs),
        );
        let inputs = ScoreInputs {
            hyp: &t_hyp,
            cost: &t_cost,
            fw: &t_fw,
            eval: EvalOffsets {
                offsets: &t_offs,
                dilation: 3,
            },
        };
        let reg = Regression { sigma: 0.025, inverse };
        let outputs = ScoreOutputs {
            prob: &prob,
            depth: &depth,
        };
        record_score(&g, &mut list, &pb, &inputs, reg, &outputs, S);
        record_confidence(&g, &mut list, &prob, &conf);
        g.run(&list).unwrap();
        let host = ScoreInputs {
            hyp: &hyp[..],
            cost: &cost[..],
            fw: &fw[..],
            eval: EvalOffsets {
                offsets: &offs[..],
                dilation: 3,
            },
        };
        let (p_cpu, d_cpu) = score_cpu(&prm, &host, S, reg);
        let p_gpu = g.read(&prob).unwrap();
        check(&format!("score softmax (nh={nh})"), &p_gpu, &p_cpu, 1e-4);
        check(&format!("regression inverse={inverse}"), &g.read(&depth).unwrap(), &d_cpu, 1e-5);
        check("confidence", &g.read(&conf).unwrap(), &confidence_cpu(&p_gpu, nh), 1e-5);
    }
}

#[test]
fn resize_kernels_match_cpu() {
    let g = gpu();
    let mut rng = Rng::new(6);
    for ((ih, iw), (oh, ow), filter) in [
        ((7, 9), (14, 18), Filter::Bilinear),
        ((7, 9), (14, 18), Filter::Nearest),
        ((13, 17), (16, 16), Filter::Bilinear),
        ((16, 24), (13, 19), Filter::Nearest),
    ] {
        let x = rng.vec(3 * ih * iw, -1.0, 1.0);
        let base = rng.vec(3 * oh * ow, -1.0, 1.0);
        let out = g.upload(&[3, oh, ow], &base);
        let mut list = CommandList::new();
        let input = up(&g, &[3, ih, iw], &x);
        let how = Resampling { filter, accumulate: true };
        record_resize_planes(&g, &mut list, Planes::of(&input, 3, (ih, iw)), &out, (oh, ow), how);
        g.run(&list).unwrap();
        let want: Vec<f32> = cpu_resize(&x, 3, (ih, iw), (oh, ow), filter)
            .iter()
            .zip(&base)
            .map(|(a, b)| a + b)
            .collect();
        check(
            &format!("resize {filter:?} {iw}x{ih} -> {ow}x{oh} (accumulate)"),
            &g.read(&out).unwrap(),
            &want,
            1e-6,
        );
    }
}

#[test]
fn nearest_and_bilinear_x2_follow_spec_formulas() {
    // SPEC 0: up2_nearest = replication; up2_bilinear source c = max(0, (o + 0.5) / 2 - 0.5).
    let x = [1.0f32, 2.0, 4.0, 8.0]; // 2x2
    let n = cpu_resize(&x, 1, (2, 2), (4, 4), Filter::Nearest);
    assert_eq!(&n[..4], &[1.0, 1.0, 2.0, 2.0]);
    let b = cpu_resize(&x, 1, (2, 2), (4, 4), Filter::Bilinear);
    // row 0: c = 0, 0.25, 0.75, 1 (clamped) -> 1, 1.25, 1.75, 2
    println!("bilinear x2 first row: {:?}", &b[..4]);
    assert_eq!(&b[..4], &[1.0, 1.25, 1.75, 2.0]);
}

#[test]
fn refinement_elementwise_kernels_match_cpu() {
    use ddlmvs::gpu::KernelSpec;
    let g = gpu();
    let mut rng = Rng::new(7);
    let (h, w) = (6, 10);
    let (dmin, range) = (0.49f32, 0.165f32);
    let coef = g.uniform(bytemuck::cast_slice(&[dmin, range, 0.0, 0.0]));
    let d = depths(&mut rng, (h / 2) * (w / 2));
    let res = rng.vec(h * w, -0.1, 0.1);
    let (dn, out) = (g.tensor(&[h / 2, w / 2]), g.tensor(&[h, w]));
    let mut list = CommandList::new();
    let td = up(&g, &[h / 2, w / 2], &d);
    list.push_shaped(
        &g,
        "refine",
        KernelSpec::new(Shader::Affine).u("N", d.len()),
        vec![(&coef).into(), (&td.buffer).into(), (&dn.buffer).into()],
        d.len(),
        0,
    );
    let tr = up(&g, &[h, w], &res);
    list.push_shaped(
        &g,
        "refine",
        KernelSpec::new(Shader::RefineOutput).plane(h, w),
        vec![(&coef).into(), (&dn.buffer).into(), (&tr.buffer).into(), (&out.buffer).into()],
        h * w,
        0,
    );
    g.run(&list).unwrap();
    let dn_cpu: Vec<f32> = d.iter().map(|v| (v - dmin) / range).collect();
    check("depth normalisation (d - dmin) / R", &g.read(&dn).unwrap(), &dn_cpu, 1e-6);
    let out_cpu: Vec<f32> = (0..h * w)
        .map(|i| (dn_cpu[(i / w / 2) * (w / 2) + (i % w) / 2] + res[i]) * range + dmin)
        .collect();
    check("residual output (up2(Dn) + r) R + dmin", &g.read(&out).unwrap(), &out_cpu, 1e-6);
}

/// A source of its own size (a crop, when a view runs in windows): the warp samples it with
/// its own bounds, on the GPU as on the CPU twin.
#[test]
fn warp_of_a_source_of_another_size_matches_cpu() {
    let mut rng = Rng::new(11);
    let hw = S.h * S.w;
    let (sh, sw) = (S.h + 4, S.w - 3);
    let rows = warp_rows(&mut rng);
    let (rf, sf) = (rng.vec(hw * S.c, -1.0, 1.0), rng.vec(sh * sw * S.c, -1.0, 1.0));
    let nh = 3;
    let hyp = depths(&mut rng, nh * hw);
    let vw = rng.vec(hw, 0.2, 1.0);
    let mut want = vec![0f32; S.g * nh * hw];
    let host = WarpView {
        warp: &rows,
        ref_feat: &rf[..],
        src_feat: &sf[..],
        hyp: &hyp[..],
        src_size: (sh, sw),
    };
    warp_accumulate_cpu(&host, &vw, 0, true, &mut want, S);
    let g = gpu();
    let out = g.tensor(&[S.g, nh, S.h, S.w]);
    let wb = g.uniform(&warp_bytes(&rows, 0, true));
    let (t_rf, t_sf, t_hyp, t_vw) = (
        up(&g, &[S.h, S.w, S.c], &rf),
        up(&g, &[sh, sw, S.c], &sf),
        up(&g, &[nh, S.h, S.w], &hyp),
        up(&g, &[1, S.h, S.w], &vw),
    );
    let view = WarpView {
        warp: &wb,
        ref_feat: &t_rf,
        src_feat: &t_sf,
        hyp: &t_hyp,
        src_size: (sh, sw),
    };
    let mut list = CommandList::new();
    record_warp_accumulate(&g, &mut list, &view, &t_vw, &out, S);
    g.run(&list).unwrap();
    let got = g.read(&out).unwrap();
    let nonzero = want.iter().filter(|v| **v != 0.0).count();
    println!(
        "source {sw}x{sh} against a {}x{} reference: {nonzero} of {} sums non-zero",
        S.w,
        S.h,
        want.len()
    );
    assert!(nonzero > want.len() / 4, "the warp should land inside the source");
    check("warp of a source of another size", &got, &want, 1e-5);
    // the same source read as if it had the reference's size gives other sums
    let mut same = vec![0f32; S.g * nh * hw];
    warp_accumulate_cpu(
        &WarpView {
            src_size: (S.h, S.w),
            ..host
        },
        &vw,
        0,
        true,
        &mut same,
        S,
    );
    assert!(same != want, "the source size must matter");
}

/// Seeded draws of a window of a larger view are the whole view's at the same pixels (the
/// window's corner and the view's width in `PmParams`), on the GPU as on the CPU twin.
#[test]
fn seeded_draws_of_a_window_are_the_whole_views() {
    let g = gpu();
    let (whole, win) = (PmShape { h: 9, w: 13, c: 8, g: 2 }, PmShape { h: 4, w: 6, c: 8, g: 2 });
    let (x0, y0, ns) = (5usize, 3usize, 48usize);
    let run = |prm: &PmParams, s: PmShape| {
        let pb = g.uniform(&prm.bytes());
        let out = g.tensor(&[ns, s.h, s.w]);
        let mut list = CommandList::new();
        let inputs = HypothesisInputs {
            params: &pb,
            prev_depth: None,
            prop_offsets: None,
            samples: ns,
            prop_dilation: 2,
        };
        record_hypotheses(&g, &mut list, &inputs, &out, s);
        g.run(&list).unwrap();
        g.read(&out).unwrap()
    };
    let base = PmParams::new(DMIN, DMAX, 0.025, None, 9);
    let a = run(&base, whole);
    let prm = base.in_window(Some((x0 as u32, y0 as u32, whole.w as u32)));
    let b = run(&prm, win);
    assert_eq!(b, hypotheses_cpu(&prm, None, &[], win, ns, 0, 2), "GPU and CPU twin");
    let mut same = 0;
    for k in 0..ns {
        for y in 0..win.h {
            for x in 0..win.w {
                same += (b[(k * win.h + y) * win.w + x] == a[(k * whole.h + y + y0) * whole.w + x + x0]) as usize;
            }
        }
    }
    let unkeyed = run(&base, win);
    let moved = unkeyed.iter().zip(&b).filter(|(u, v)| u != v).count();
    println!(
        "window draws equal to the whole view's: {same} of {} (tolerance all); without the window key {moved} differ",
        b.len()
    );
    assert_eq!(same, b.len());
    assert!(moved > b.len() / 2, "the window key must matter");
}
