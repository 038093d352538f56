//! Convolution kernels on the GPU against the CPU reference, on small random inputs.

mod common;
use common::{Rng, gpu, max_diff};
use ddlmvs::gpu::CommandList;
use ddlmvs::nn::Shaped;
use ddlmvs::nn::conv::View;
use ddlmvs::nn::{Conv2d, ConvCall, ConvKind, Layout};

fn random_conv(rng: &mut Rng, cin: usize, cout: usize, kind: ConvKind, relu: bool) -> Conv2d {
    let k = kind.ksize();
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

fn conv(k: usize, stride: usize, pad: usize, dil: usize) -> ConvKind {
    ConvKind::Conv { k, stride, pad, dil }
}

/// One layer checked against the CPU: the weights drawn from `Rng::new(weights)`,
/// the input from `Rng::new(input)`.
struct Case {
    weights: u64,
    cin: usize,
    cout: usize,
    kind: ConvKind,
    relu: bool,
    hw: (usize, usize),
    layouts: (Layout, Layout),
    input: u64,
}

fn run(c: Case) {
    let conv = random_conv(&mut Rng::new(c.weights), c.cin, c.cout, c.kind, c.relu);
    check(&conv, c.hw.0, c.hw.1, c.layouts.0, c.layouts.1, c.input);
}

const PLANAR: (Layout, Layout) = (Layout::Chw, Layout::Chw);

#[test]
fn conv3x3_matches_cpu() {
    run(Case {
        weights: 1,
        cin: 8,
        cout: 16,
        kind: conv(3, 1, 1, 1),
        relu: true,
        hw: (13, 17),
        layouts: PLANAR,
        input: 2,
    });
}

#[test]
fn conv5x5_stride2_matches_cpu() {
    run(Case {
        weights: 3,
        cin: 16,
        cout: 32,
        kind: conv(5, 2, 2, 1),
        relu: true,
        hw: (15, 21),
        layouts: PLANAR,
        input: 4,
    });
}

#[test]
fn conv_dilated_hwc_odd_channels_matches_cpu() {
    run(Case {
        weights: 5,
        cin: 16,
        cout: 18,
        kind: conv(3, 1, 4, 4),
        relu: false,
        hw: (12, 19),
        layouts: (Layout::Hwc, Layout::Chw),
        input: 6,
    });
}

#[test]
fn conv1x1_to_hwc_matches_cpu() {
    run(Case {
        weights: 7,
        cin: 64,
        cout: 32,
        kind: conv(1, 1, 0, 1),
        relu: false,
        hw: (9, 10),
        layouts: (Layout::Chw, Layout::Hwc),
        input: 8,
    });
}

#[test]
fn conv_wide_input_uses_small_blocks() {
    run(Case {
        weights: 9,
        cin: 128,
        cout: 20,
        kind: conv(3, 1, 1, 1),
        relu: true,
        hw: (6, 9),
        layouts: PLANAR,
        input: 10,
    });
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
    for kind in [conv(3, 1, 1, 1), conv(1, 1, 0, 1)] {
        let conv = random_conv(&mut rng, 16, 12, kind, true);
        let x = rng.vec(16 * h * w, -1.0, 1.0);
        let want = conv.cpu(&x, h, w, Layout::Chw, Layout::Chw);
        let (ta, tb) = (g.upload(&[6, h, w], &x[..6 * h * w]), g.upload(&[10, h, w], &x[6 * h * w..]));
        let (oh, ow) = conv.out_size(h, w);
        let out = g.tensor(&[conv.cout, oh, ow]);
        let mut list = CommandList::new();
        let call = ConvCall {
            second: Some(&tb),
            ..ConvCall::new(View::chw(&ta), (h, w), View::chw(&out))
        };
        conv.to_gpu(&g).record_call(&g, &mut list, call);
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
        (conv(3, 1, 1, 1), 12usize, 20usize, Layout::Chw, Layout::Hwc),
        (conv(5, 2, 2, 1), 8, 36, Layout::Hwc, Layout::Chw),
        (ConvKind::Transposed, 16, 12, Layout::Chw, Layout::Chw),
        (conv(3, 1, 4, 4), 16, 18, Layout::Hwc, Layout::Chw),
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
            gc.record_with(&g, &mut list, ConvCall::new(vin, (h, w), vout), *t);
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
