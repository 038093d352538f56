//! Convolution kernels on the GPU against the CPU reference, on small random inputs.

mod common;
use common::{Rng, gpu, max_diff};
use ddlmvs::gpu::CommandList;
use ddlmvs::nn::conv::View;
use ddlmvs::nn::{Conv2d, ConvKind, Layout};

fn random_conv(rng: &mut Rng, cin: usize, cout: usize, kind: ConvKind, relu: bool) -> Conv2d {
    let k = match kind {
        ConvKind::Conv { k, .. } => k,
        ConvKind::Transposed => 3,
    };
    let mut c = Conv2d::new(
        "test",
        cin,
        cout,
        kind,
        relu,
        rng.vec(cout * cin * k * k, -0.5, 0.5),
        vec![0.0; cout],
    );
    let (g, b, m, v) = (
        rng.vec(cout, 0.5, 1.5),
        rng.vec(cout, -0.2, 0.2),
        rng.vec(cout, -0.1, 0.1),
        rng.vec(cout, 0.5, 1.5),
    );
    c.fold_batchnorm(&g, &b, &m, &v);
    c
}

fn check(conv: &Conv2d, h: usize, w: usize, lin: Layout, lout: Layout, seed: u64) {
    let g = gpu();
    let mut rng = Rng::new(seed);
    let x = rng.vec(conv.cin * h * w, -1.0, 1.0);
    let want = conv.cpu(&x, h, w, lin, lout);
    let (oh, ow) = conv.out_size(h, w);
    let pad_in = 7; // exercise element offsets
    let mut xin = vec![0f32; pad_in];
    xin.extend_from_slice(&x);
    let tin = g.upload(&[xin.len()], &xin);
    let tout = g.tensor(&[conv.cout * oh * ow + 5]);
    let gc = conv.to_gpu(&g);
    let mut list = CommandList::new();
    let vin = View {
        tensor: &tin,
        offset: pad_in,
        layout: lin,
    };
    let vout = View {
        tensor: &tout,
        offset: 5,
        layout: lout,
    };
    gc.record(&g, &mut list, vin, h, w, vout);
    g.run(&list).unwrap();
    let got = g.read(&tout).unwrap()[5..].to_vec();
    let (abs, rel) = max_diff(&got, &want);
    println!(
        "{:?} {}->{} {h}x{w} {lin:?}->{lout:?}: max |gpu-cpu| = {abs:.3e} (rel {rel:.3e}), tolerance 1e-4 rel",
        conv.kind, conv.cin, conv.cout
    );
    assert!(rel < 1e-4, "conv mismatch: rel {rel}");
}

#[test]
fn conv3x3_matches_cpu() {
    let mut rng = Rng::new(1);
    let c = random_conv(
        &mut rng,
        8,
        16,
        ConvKind::Conv {
            k: 3,
            stride: 1,
            pad: 1,
            dil: 1,
        },
        true,
    );
    check(&c, 13, 17, Layout::Chw, Layout::Chw, 2);
}

#[test]
fn conv5x5_stride2_matches_cpu() {
    let mut rng = Rng::new(3);
    let c = random_conv(
        &mut rng,
        16,
        32,
        ConvKind::Conv {
            k: 5,
            stride: 2,
            pad: 2,
            dil: 1,
        },
        true,
    );
    check(&c, 15, 21, Layout::Chw, Layout::Chw, 4);
}

#[test]
fn conv_dilated_hwc_odd_channels_matches_cpu() {
    let mut rng = Rng::new(5);
    let c = random_conv(
        &mut rng,
        16,
        18,
        ConvKind::Conv {
            k: 3,
            stride: 1,
            pad: 4,
            dil: 4,
        },
        false,
    );
    check(&c, 12, 19, Layout::Hwc, Layout::Chw, 6);
}

#[test]
fn conv1x1_to_hwc_matches_cpu() {
    let mut rng = Rng::new(7);
    let c = random_conv(
        &mut rng,
        64,
        32,
        ConvKind::Conv {
            k: 1,
            stride: 1,
            pad: 0,
            dil: 1,
        },
        false,
    );
    check(&c, 9, 10, Layout::Chw, Layout::Hwc, 8);
}

#[test]
fn conv_wide_input_uses_small_blocks() {
    let mut rng = Rng::new(9);
    let c = random_conv(
        &mut rng,
        128,
        20,
        ConvKind::Conv {
            k: 3,
            stride: 1,
            pad: 1,
            dil: 1,
        },
        true,
    );
    check(&c, 6, 9, Layout::Chw, Layout::Chw, 10);
}

#[test]
fn transposed_conv_matches_cpu() {
    let mut rng = Rng::new(11);
    let c = random_conv(&mut rng, 8, 8, ConvKind::Transposed, true);
    check(&c, 7, 9, Layout::Chw, Layout::Chw, 12);
    let c = random_conv(&mut rng, 64, 16, ConvKind::Transposed, false);
    check(&c, 5, 6, Layout::Chw, Layout::Chw, 13);
}

#[test]
fn transposed_conv_wide_matches_cpu() {
    // The DDL head's decoder shapes: 128 -> 64, 128 -> 32, 64 -> 16, odd sizes.
    let mut rng = Rng::new(17);
    for (cin, cout, h, w, seed) in [
        (128usize, 64usize, 3usize, 5usize, 18u64),
        (128, 32, 4, 3, 19),
        (64, 16, 6, 7, 20),
        (3, 5, 1, 1, 21),
    ] {
        let c = random_conv(&mut rng, cin, cout, ConvKind::Transposed, true);
        check(&c, h, w, Layout::Chw, Layout::Chw, seed);
    }
}

#[test]
fn conv_on_two_part_concatenation_matches_cpu() {
    // input = concat(a [6, H, W], b [10, H, W]) without a concatenated copy
    let g = gpu();
    let mut rng = Rng::new(21);
    let (h, w) = (11, 14);
    for kind in [
        ConvKind::Conv {
            k: 3,
            stride: 1,
            pad: 1,
            dil: 1,
        },
        ConvKind::Conv {
            k: 1,
            stride: 1,
            pad: 0,
            dil: 1,
        },
    ] {
        let conv = random_conv(&mut rng, 16, 12, kind, true);
        let x = rng.vec(16 * h * w, -1.0, 1.0);
        let want = conv.cpu(&x, h, w, Layout::Chw, Layout::Chw);
        let (ta, tb) = (g.upload(&[6, h, w], &x[..6 * h * w]), g.upload(&[10, h, w], &x[6 * h * w..]));
        let (oh, ow) = conv.out_size(h, w);
        let out = g.tensor(&[conv.cout, oh, ow]);
        let mut list = CommandList::new();
        conv.to_gpu(&g)
            .record_concat(&g, &mut list, "conv", View::chw(&ta), Some(&tb), h, w, View::chw(&out));
        g.run(&list).unwrap();
        let (abs, rel) = max_diff(&g.read(&out).unwrap(), &want);
        println!("{kind:?} on concat(6 + 10 channels): max |gpu-cpu| = {abs:.3e} (rel {rel:.3e}), tolerance 1e-4 rel");
        assert!(rel < 1e-4);
    }
}

/// The layers whose every tiling is checked: the tuner's candidates (pixels x
/// channels per invocation, weights shared through subgroups or loaded per
/// lane) must compute the same layer; odd sizes and channel counts exercise
/// the partial blocks. One test per layer, so that their compiles run side by side.
fn tiling_layers() -> [(ConvKind, usize, usize, Layout, Layout); 4] {
    [
        (
            ConvKind::Conv {
                k: 3,
                stride: 1,
                pad: 1,
                dil: 1,
            },
            12usize,
            20usize,
            Layout::Chw,
            Layout::Hwc,
        ),
        (
            ConvKind::Conv {
                k: 5,
                stride: 2,
                pad: 2,
                dil: 1,
            },
            8,
            36,
            Layout::Hwc,
            Layout::Chw,
        ),
        (ConvKind::Transposed, 16, 12, Layout::Chw, Layout::Chw),
        (
            ConvKind::Conv {
                k: 3,
                stride: 1,
                pad: 4,
                dil: 4,
            },
            16,
            18,
            Layout::Hwc,
            Layout::Chw,
        ),
    ]
}

#[test]
fn every_tiling_of_a_3x3_conv_matches_cpu() {
    every_tiling_matches_cpu(0);
}

#[test]
fn every_tiling_of_a_strided_5x5_conv_matches_cpu() {
    every_tiling_matches_cpu(1);
}

#[test]
fn every_tiling_of_a_transposed_conv_matches_cpu() {
    every_tiling_matches_cpu(2);
}

#[test]
fn every_tiling_of_a_dilated_conv_matches_cpu() {
    every_tiling_matches_cpu(3);
}

fn every_tiling_matches_cpu(layer: usize) {
    let g = gpu();
    // the same random draws for each layer as when the four ran in one test
    let mut rng = Rng::new(31);
    let layers = tiling_layers();
    let (h, w) = (9, 21);
    for (i, (kind, cin, cout, lin, lout)) in layers.into_iter().enumerate() {
        let conv = random_conv(&mut rng, cin, cout, kind, true);
        let x = rng.vec(cin * h * w, -1.0, 1.0);
        if i != layer {
            continue;
        }
        let want = conv.cpu(&x, h, w, lin, lout);
        let (oh, ow) = conv.out_size(h, w);
        let tin = g.upload(&[x.len()], &x);
        let gc = conv.to_gpu(&g);
        let candidates = ddlmvs::nn::conv_tune::candidates(&g, &gc);
        assert!(candidates.len() >= 4, "{kind:?}: only {} candidates", candidates.len());
        let mut worst = 0f32;
        for t in &candidates {
            let tout = g.tensor(&[cout * oh * ow]);
            let mut list = CommandList::new();
            let vin = View {
                layout: lin,
                ..View::chw(&tin)
            };
            let vout = View {
                layout: lout,
                ..View::chw(&tout)
            };
            gc.record_with(&g, &mut list, "conv", vin, None, (h, w), vout, *t);
            g.run(&list).unwrap();
            let (_, rel) = max_diff(&g.read(&tout).unwrap(), &want);
            assert!(rel < 1e-4, "{kind:?} with {t:?}: rel {rel}");
            worst = worst.max(rel);
        }
        println!(
            "{kind:?} {cin}->{cout} {lin:?}->{lout:?}: {} tilings, worst rel |gpu-cpu| {worst:.3e}, tolerance 1e-4",
            candidates.len()
        );
    }
}
