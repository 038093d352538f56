//! Convolution training kernels (src/nn/conv_train.rs): GPU against the CPU
//! twins for every kind of layer the DDL head trains, views into larger
//! buffers, accumulation, determinism and replay; the CPU twins' gradients
//! against the adjoint identity and central differences (f64).

mod common;
use common::{Rng, gpu, max_diff};
use ddlmvs::gpu::{CommandList, Gpu, KernelSpec};
use ddlmvs::nn::Shaped;
use ddlmvs::nn::conv_train::*;
use ddlmvs::nn::fmap::{Fmap, ParamSlice};

/// GPU against CPU: largest |difference| relative to the reference's largest magnitude.
const TOL_REL: f32 = 2e-5;

/// Where a test map lives: alone (dense, offset 0) or as channels
/// `c0..c0 + c` of a `ctot`-channel buffer that starts `pre` elements in.
#[derive(Clone, Copy)]
struct Place {
    pre: usize,
    c0: usize,
    extra_c: usize,
}

const DENSE: Place = Place { pre: 0, c0: 0, extra_c: 0 };

/// A map in a buffer whose other elements hold junk (kept to check for stray writes).
struct Placed {
    view: Fmap,
    junk: Vec<f32>,
}

fn place(g: &Gpu, rng: &mut Rng, data: &[f32], (b, c, h, w): (usize, usize, usize, usize), at: Place) -> Placed {
    let ctot = c + at.extra_c;
    let item = ctot * h * w;
    let mut all = rng.vec(at.pre + b * item + 5, -9.0, 9.0);
    for bi in 0..b {
        let dst = at.pre + bi * item + at.c0 * h * w;
        all[dst..dst + c * h * w].copy_from_slice(&data[bi * c * h * w..(bi + 1) * c * h * w]);
    }
    let buf = g.buffer(all.len() as u64 * 4);
    g.queue.write_buffer(buf.raw(), 0, bytemuck::cast_slice(&all));
    let view = Fmap {
        buf,
        offset: at.pre + at.c0 * h * w,
        bstride: if b > 1 { item } else { c * h * w },
        b,
        c,
        h,
        w,
    };
    Placed { view, junk: all }
}

impl Placed {
    /// The view's values; asserts that nothing outside it changed.
    fn read_checked(&self, g: &Gpu, what: &str) -> Vec<f32> {
        let all = g.read_range(&self.view.buf, 0, self.junk.len()).unwrap();
        let v = &self.view;
        let mut inside = vec![false; all.len()];
        for bi in 0..v.b {
            let s = v.offset + bi * v.bstride;
            inside[s..s + v.c * v.h * v.w].iter_mut().for_each(|x| *x = true);
        }
        let stray = all
            .iter()
            .zip(&self.junk)
            .zip(&inside)
            .filter(|((a, j), ins)| !**ins && a.to_bits() != j.to_bits())
            .count();
        assert_eq!(stray, 0, "{what}: {stray} elements outside the view changed");
        v.read(g).unwrap()
    }
}

/// A parameter slice `pre` elements into a buffer of junk.
fn param(g: &Gpu, rng: &mut Rng, data: &[f32], pre: usize) -> ParamSlice {
    let mut all = rng.vec(pre + data.len() + 3, -9.0, 9.0);
    all[pre..pre + data.len()].copy_from_slice(data);
    let buf = g.buffer(all.len() as u64 * 4);
    g.queue.write_buffer(buf.raw(), 0, bytemuck::cast_slice(&all));
    ParamSlice::new(buf, pre, data.len())
}

fn read_param(g: &Gpu, s: &ParamSlice) -> Vec<f32> {
    g.read_range(&s.buf, s.offset, s.len).unwrap()
}

fn report(what: &str, got: &[f32], want: &[f32]) -> f32 {
    let (abs, rel) = max_diff(got, want);
    println!("{what}: max |gpu - cpu| {abs:.3e}, relative to max |cpu| {rel:.3e} (tolerance {TOL_REL:.0e})");
    rel
}

/// How a case places its maps and whether backward data accumulates.
#[derive(Clone, Copy)]
struct Opts {
    x: Place,
    y: Place,
    accumulate: bool,
}

const PLAIN: Opts = Opts {
    x: DENSE,
    y: DENSE,
    accumulate: false,
};

/// Forward, backward data and backward weight (and bias) of one layer on the
/// GPU against the CPU twins; returns the worst relative difference.
fn check_layer(name: &str, geom: ConvGeom, b: usize, h: usize, w: usize, o: Opts, seed: u64) -> f32 {
    let g = gpu();
    let mut rng = Rng::new(seed);
    let (oh, ow) = geom.out_size(h, w);
    let xs = (b, geom.cin, h, w);
    let ys = (b, geom.cout, oh, ow);
    let x = rng.vec(b * geom.cin * h * w, -1.0, 1.0);
    let wt = rng.vec(geom.weight_len(), -0.5, 0.5);
    let bias = rng.vec(geom.cout, -0.5, 0.5);
    let dy = rng.vec(b * geom.cout * oh * ow, -1.0, 1.0);
    let dx_old = rng.vec(x.len(), -1.0, 1.0);

    let xg = place(&g, &mut rng, &x, xs, o.x);
    let yg = place(&g, &mut rng, &vec![0.0; dy.len()], ys, o.y);
    let dyg = place(&g, &mut rng, &dy, ys, o.y);
    let dxg = place(&g, &mut rng, &dx_old, xs, o.x);
    let wg = param(&g, &mut rng, &wt, 11);
    let bg = geom.bias.then(|| param(&g, &mut rng, &bias, 3));
    let dwg = param(&g, &mut rng, &vec![7.0; wt.len()], 5);
    let dbg = geom.bias.then(|| param(&g, &mut rng, &[7.0; 64][..geom.cout], 2));

    let mut list = CommandList::new();
    geom.record_forward(
        &g,
        &mut list,
        "fwd",
        &ConvForward {
            x: &xg.view,
            weight: &wg,
            bias: bg.as_ref(),
            y: &yg.view,
        },
    );
    geom.record_backward_data(
        &g,
        &mut list,
        "bwd_data",
        &ConvBackwardData {
            dy: &dyg.view,
            weight: &wg,
            dx: &dxg.view,
            accumulate: o.accumulate,
        },
    );
    geom.record_backward_weight(
        &g,
        &mut list,
        "bwd_weight",
        &ConvBackwardWeight {
            x: &xg.view,
            dy: &dyg.view,
            dw: &dwg,
            db: dbg.as_ref(),
        },
    );
    g.run(&list).unwrap();

    let want_y = conv_forward_cpu(&geom, &x, b, h, w, &wt, geom.bias.then_some(&bias[..]));
    let mut want_dx = conv_backward_data_cpu(&geom, &dy, b, h, w, &wt);
    if o.accumulate {
        want_dx.iter_mut().zip(&dx_old).for_each(|(d, o)| *d += o);
    }
    let (want_dw, want_db) = conv_backward_weight_cpu(&geom, &x, &dy, b, h, w);

    let mut worst = 0f32;
    worst = worst.max(report(&format!("{name} forward"), &yg.read_checked(&g, "y"), &want_y));
    let acc = if o.accumulate { " (accumulated)" } else { "" };
    worst = worst.max(report(&format!("{name} backward data{acc}"), &dxg.read_checked(&g, "dx"), &want_dx));
    worst = worst.max(report(&format!("{name} backward weight"), &read_param(&g, &dwg), &want_dw));
    if let Some(dbg) = &dbg {
        worst = worst.max(report(&format!("{name} backward bias"), &read_param(&g, dbg), &want_db));
    }
    assert!(worst <= TOL_REL, "{name}: GPU and CPU differ by {worst:.3e} relative");
    worst
}

#[test]
fn conv_k3s1_odd_size_batch2_matches_cpu() {
    check_layer("k3s1 8->16 2x13x17", ConvGeom::conv(8, 16, 3, 1, 1, false), 2, 13, 17, PLAIN, 1);
}

#[test]
fn conv_k3s1_few_channels_match_cpu() {
    // conv0 (3 -> 8) and conv1 (1 -> 8) of the front end
    check_layer("k3s1 3->8 1x9x11", ConvGeom::conv(3, 8, 3, 1, 1, false), 1, 9, 11, PLAIN, 2);
    check_layer("k3s1 1->8 2x6x5", ConvGeom::conv(1, 8, 3, 1, 1, false), 2, 6, 5, PLAIN, 3);
}

#[test]
fn conv_k3s1_wide_layer_matches_cpu() {
    // 128 input channels, 20 output channels (not a multiple of 8), several column blocks
    check_layer("k3s1 128->20 1x5x27", ConvGeom::conv(128, 20, 3, 1, 1, false), 1, 5, 27, PLAIN, 4);
}

#[test]
fn conv_k5s2_matches_cpu() {
    check_layer(
        "k5s2 16->32 2x15x21 (odd)",
        ConvGeom::conv(16, 32, 5, 2, 2, false),
        2,
        15,
        21,
        PLAIN,
        5,
    );
    check_layer("k5s2 64->128 1x8x10", ConvGeom::conv(64, 128, 5, 2, 2, false), 1, 8, 10, PLAIN, 6);
}

#[test]
fn conv_k1_with_bias_matches_cpu() {
    check_layer("k1 32->6 +bias 2x10x12", ConvGeom::conv(32, 6, 1, 1, 0, true), 2, 10, 12, PLAIN, 7);
}

#[test]
fn transposed_matches_cpu() {
    check_layer("transposed 8->8 2x7x9", ConvGeom::transposed(8, 8), 2, 7, 9, PLAIN, 8);
    check_layer("transposed 24->20 1x5x12", ConvGeom::transposed(24, 20), 1, 5, 12, PLAIN, 9);
}

// Geometries not in the head, but accepted: k3 stride 2, k5 stride 1, padding
// other than "same" (one test each: each compiles its own kernel variants).
#[test]
fn k3_stride_2_matches_cpu() {
    check_layer("k3s2 8->8 2x9x10", ConvGeom::conv(8, 8, 3, 2, 1, false), 2, 9, 10, PLAIN, 10);
}

#[test]
fn k5_stride_1_matches_cpu() {
    check_layer("k5s1p2 4->8 1x7x9", ConvGeom::conv(4, 8, 5, 1, 2, false), 1, 7, 9, PLAIN, 11);
}

#[test]
fn k3_without_padding_matches_cpu() {
    check_layer("k3s1p0 8->8 1x7x12", ConvGeom::conv(8, 8, 3, 1, 0, false), 1, 7, 12, PLAIN, 12);
}

#[test]
fn channel_ranges_of_larger_buffers_match_cpu() {
    // x / dx: channels 3..11 of a 20-channel buffer 13 elements in; y / dy: channels 5..21 of a 24-channel one
    let o = Opts {
        x: Place {
            pre: 13,
            c0: 3,
            extra_c: 12,
        },
        y: Place { pre: 7, c0: 5, extra_c: 8 },
        accumulate: false,
    };
    check_layer("views k3s1 8->16 2x9x14", ConvGeom::conv(8, 16, 3, 1, 1, false), 2, 9, 14, o, 13);
    check_layer("views k5s2 8->16 2x9x14", ConvGeom::conv(8, 16, 5, 2, 2, false), 2, 9, 14, o, 14);
    check_layer("views transposed 8->16 2x5x7", ConvGeom::transposed(8, 16), 2, 5, 7, o, 15);
    let o1 = Opts {
        x: Place {
            pre: 1,
            c0: 16,
            extra_c: 16,
        },
        ..o
    };
    check_layer(
        "views k1 32->6 +bias 2x6x10",
        ConvGeom::conv(32, 6, 1, 1, 0, true),
        2,
        6,
        10,
        Opts {
            y: Place { pre: 2, c0: 1, extra_c: 3 },
            ..o1
        },
        16,
    );
}

#[test]
fn aligned_maps_match_cpu() {
    // widths and offsets that are multiples of 4: the kernels read rows as aligned vec4s
    let views = Opts {
        x: Place { pre: 8, c0: 2, extra_c: 3 },
        y: Place { pre: 4, c0: 1, extra_c: 2 },
        accumulate: false,
    };
    check_layer(
        "aligned k3s1 16->24 2x10x20",
        ConvGeom::conv(16, 24, 3, 1, 1, false),
        2,
        10,
        20,
        PLAIN,
        41,
    );
    check_layer(
        "aligned views k3s1 8->8 2x9x12",
        ConvGeom::conv(8, 8, 3, 1, 1, false),
        2,
        9,
        12,
        views,
        42,
    );
    check_layer(
        "aligned k5s2 16->32 2x16x24",
        ConvGeom::conv(16, 32, 5, 2, 2, false),
        2,
        16,
        24,
        PLAIN,
        43,
    );
    check_layer(
        "aligned views k5s2 8->16 2x12x16",
        ConvGeom::conv(8, 16, 5, 2, 2, false),
        2,
        12,
        16,
        views,
        44,
    );
    check_layer(
        "aligned k1 +bias 32->6 2x8x16",
        ConvGeom::conv(32, 6, 1, 1, 0, true),
        2,
        8,
        16,
        views,
        45,
    );
    check_layer("aligned transposed 16->8 2x6x8", ConvGeom::transposed(16, 8), 2, 6, 8, views, 46);
    check_layer(
        "aligned transposed 8->8 1x3x4 (4 wide)",
        ConvGeom::transposed(8, 8),
        1,
        3,
        4,
        PLAIN,
        47,
    );
    check_layer(
        "aligned k3s1 8->8 1x5x4 (4 wide)",
        ConvGeom::conv(8, 8, 3, 1, 1, false),
        1,
        5,
        4,
        PLAIN,
        48,
    );
    check_layer(
        "aligned k3s2 8->8 2x8x12",
        ConvGeom::conv(8, 8, 3, 2, 1, false),
        2,
        8,
        12,
        PLAIN,
        49,
    );
    let acc = Opts { accumulate: true, ..views };
    check_layer(
        "aligned accumulate k3s1 8->16 2x8x8",
        ConvGeom::conv(8, 16, 3, 1, 1, false),
        2,
        8,
        8,
        acc,
        50,
    );
}

#[test]
fn backward_data_accumulates() {
    let o = Opts { accumulate: true, ..PLAIN };
    check_layer("k3s1 8->8 2x8x9", ConvGeom::conv(8, 8, 3, 1, 1, false), 2, 8, 9, o, 17);
    check_layer("k5s2 16->32 1x11x12", ConvGeom::conv(16, 32, 5, 2, 2, false), 1, 11, 12, o, 18);
    check_layer("transposed 16->8 2x4x6", ConvGeom::transposed(16, 8), 2, 4, 6, o, 19);
}

/// Runs the three passes of a layer and returns the bits of (y, dx, dw).
fn run_bits(geom: ConvGeom, b: usize, h: usize, w: usize, seed: u64) -> (Vec<u32>, Vec<u32>, Vec<u32>) {
    let g = gpu();
    let mut rng = Rng::new(seed);
    let (oh, ow) = geom.out_size(h, w);
    let x = Fmap::upload(&g, b, geom.cin, h, w, &rng.vec(b * geom.cin * h * w, -1.0, 1.0));
    let dy = Fmap::upload(&g, b, geom.cout, oh, ow, &rng.vec(b * geom.cout * oh * ow, -1.0, 1.0));
    let y = Fmap::new(&g, b, geom.cout, oh, ow);
    let dx = Fmap::new(&g, b, geom.cin, h, w);
    let wv = rng.vec(geom.weight_len(), -0.5, 0.5);
    let wt = param(&g, &mut rng, &wv, 0);
    let dw = param(&g, &mut rng, &vec![0.0; geom.weight_len()], 0);
    let mut list = CommandList::new();
    geom.record_forward(
        &g,
        &mut list,
        "fwd",
        &ConvForward {
            x: &x,
            weight: &wt,
            bias: None,
            y: &y,
        },
    );
    geom.record_backward_data(
        &g,
        &mut list,
        "bwd_data",
        &ConvBackwardData {
            dy: &dy,
            weight: &wt,
            dx: &dx,
            accumulate: false,
        },
    );
    geom.record_backward_weight(
        &g,
        &mut list,
        "bwd_weight",
        &ConvBackwardWeight {
            x: &x,
            dy: &dy,
            dw: &dw,
            db: None,
        },
    );
    g.run(&list).unwrap();
    let bits = |v: Vec<f32>| v.into_iter().map(f32::to_bits).collect::<Vec<_>>();
    (bits(y.read(&g).unwrap()), bits(dx.read(&g).unwrap()), bits(read_param(&g, &dw)))
}

#[test]
fn two_runs_give_identical_bits() {
    for (name, geom, h, w) in [
        ("k3s1 32->32 2x24x40", ConvGeom::conv(32, 32, 3, 1, 1, false), 24, 40),
        ("k5s2 16->32 2x32x40", ConvGeom::conv(16, 32, 5, 2, 2, false), 32, 40),
        ("transposed 32->16 2x12x20", ConvGeom::transposed(32, 16), 12, 20),
    ] {
        let a = run_bits(geom, 2, h, w, 21);
        let b = run_bits(geom, 2, h, w, 21);
        let differ = |p: &[u32], q: &[u32]| p.iter().zip(q).filter(|(x, y)| x != y).count();
        let (dy, dx, dw) = (differ(&a.0, &b.0), differ(&a.1, &b.1), differ(&a.2, &b.2));
        println!(
            "{name}: elements whose bits differ between two runs: y {dy}, dx {dx}, dw {dw} of {} weights (tolerance 0)",
            a.2.len()
        );
        assert_eq!((dy, dx, dw), (0, 0, 0), "{name}: runs differ");
    }
}

#[test]
fn replayed_list_follows_new_weights() {
    // the optimizer rewrites the parameters between replays of one recorded list
    let g = gpu();
    let geom = ConvGeom::conv(8, 8, 3, 1, 1, true);
    let (b, h, w) = (1, 6, 10);
    let mut rng = Rng::new(22);
    let x = rng.vec(b * 8 * h * w, -1.0, 1.0);
    let xg = Fmap::upload(&g, b, 8, h, w, &x);
    let y = Fmap::new(&g, b, 8, h, w);
    let w1 = rng.vec(geom.weight_len(), -0.5, 0.5);
    let b1 = rng.vec(8, -0.5, 0.5);
    let ws = param(&g, &mut rng, &w1, 4);
    let bs = param(&g, &mut rng, &b1, 1);
    let mut list = CommandList::new();
    geom.record_forward(
        &g,
        &mut list,
        "fwd",
        &ConvForward {
            x: &xg,
            weight: &ws,
            bias: Some(&bs),
            y: &y,
        },
    );
    let mut worst = 0f32;
    for step in 0..3 {
        let wn = rng.vec(geom.weight_len(), -0.5, 0.5);
        let bn = rng.vec(8, -0.5, 0.5);
        g.queue.write_buffer(ws.buf.raw(), ws.offset as u64 * 4, bytemuck::cast_slice(&wn));
        g.queue.write_buffer(bs.buf.raw(), bs.offset as u64 * 4, bytemuck::cast_slice(&bn));
        g.run(&list).unwrap();
        let want = conv_forward_cpu(&geom, &x, b, h, w, &wn, Some(&bn));
        worst = worst.max(report(&format!("replay step {step}"), &y.read(&g).unwrap(), &want));
    }
    assert!(worst <= TOL_REL);
}

/// The kernel instances recording every supported geometry gives, on maps
/// whose rows are aligned to 4 elements (width 8) and on maps that are not (width 7).
fn recorded_specs() -> Vec<KernelSpec> {
    let g = gpu();
    // 8 and 16 channels: 8 or 16 grid channels per weight-gradient invocation
    let mut geoms = vec![
        ConvGeom::transposed(8, 8),
        ConvGeom::transposed(16, 16),
        ConvGeom::conv(16, 16, 3, 1, 1, false),
    ];
    for k in [1, 3, 5] {
        for pad in 0..k {
            geoms.push(ConvGeom::conv(8, 8, k, 1, pad, k == 1));
        }
    }
    geoms.push(ConvGeom::conv(8, 8, 3, 2, 1, false));
    geoms.push(ConvGeom::conv(8, 16, 5, 2, 2, false));
    let mut specs: Vec<KernelSpec> = Vec::new();
    for geom in geoms {
        for w in [8, 7] {
            let h = 6;
            let (oh, ow) = geom.out_size(h, w);
            let x = Fmap::new(&g, 1, geom.cin, h, w);
            let dx = Fmap::new(&g, 1, geom.cin, h, w);
            let y = Fmap::new(&g, 1, geom.cout, oh, ow);
            let dy = Fmap::new(&g, 1, geom.cout, oh, ow);
            let mut rng = Rng::new(1);
            let wt = param(&g, &mut rng, &vec![0.0; geom.weight_len()], 0);
            let b = geom.bias.then(|| param(&g, &mut rng, &vec![0.0; geom.cout], 0));
            let mut list = CommandList::new();
            geom.record_forward(
                &g,
                &mut list,
                "v",
                &ConvForward {
                    x: &x,
                    weight: &wt,
                    bias: b.as_ref(),
                    y: &y,
                },
            );
            geom.record_backward_data(
                &g,
                &mut list,
                "v",
                &ConvBackwardData {
                    dy: &dy,
                    weight: &wt,
                    dx: &dx,
                    accumulate: true,
                },
            );
            geom.record_backward_weight(
                &g,
                &mut list,
                "v",
                &ConvBackwardWeight {
                    x: &x,
                    dy: &dy,
                    dw: &wt,
                    db: b.as_ref(),
                },
            );
            for d in list.dispatches {
                if !specs.contains(&d.kernel) {
                    specs.push(d.kernel);
                }
            }
        }
    }
    specs
}

#[test]
fn every_kernel_variant_validates() {
    use ddlmvs::gpu::registry::parse_and_validate;
    // through naga's SPIR-V writer too (Vulkan): it has failed on WGSL that validates
    let spirv = |s: &KernelSpec| -> Result<(), String> {
        let module = parse_and_validate(&s.source())?;
        let info = ddlmvs::gpu::registry::validator().validate(&module).map_err(|e| e.to_string())?;
        let opts = naga::back::spv::Options::default();
        std::panic::catch_unwind(|| {
            naga::back::spv::write_vec(&module, &info, &opts, None)
                .map(|_| ())
                .map_err(|e| e.to_string())
        })
        .unwrap_or_else(|_| Err("naga's SPIR-V writer panicked".into()))
    };
    let specs = recorded_specs();
    let failures: Vec<String> = specs
        .iter()
        .filter_map(|s| spirv(s).err().map(|e| format!("{}: {e}", s.key())))
        .collect();
    println!(
        "{} kernel instances validated and written as SPIR-V, {} failures",
        specs.len(),
        failures.len()
    );
    assert!(
        specs.len() > 20,
        "expected the aligned and unaligned variants of every kind, got {}",
        specs.len()
    );
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

// ---- the CPU twins' gradients (f64) ----

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn rand64(rng: &mut Rng, n: usize) -> Vec<f64> {
    (0..n).map(|_| rng.range(-1.0, 1.0) as f64).collect()
}

/// The geometries of the head, small.
fn twin_cases() -> Vec<(&'static str, ConvGeom, usize, usize, usize)> {
    vec![
        ("k3s1 3->5", ConvGeom::conv(3, 5, 3, 1, 1, false), 2, 6, 7),
        ("k5s2 4->6 (odd size)", ConvGeom::conv(4, 6, 5, 2, 2, false), 2, 7, 9),
        ("k1 +bias 5->3", ConvGeom::conv(5, 3, 1, 1, 0, true), 2, 4, 5),
        ("transposed 4->3", ConvGeom::transposed(4, 3), 2, 3, 5),
    ]
}

#[test]
fn cpu_twins_satisfy_the_adjoint_identity() {
    // <conv(x), dy> = <x, bwd_data(dy)> = <w, bwd_weight(x, dy)> (no bias: the map is bilinear)
    let mut rng = Rng::new(31);
    for (name, mut geom, b, h, w) in twin_cases() {
        geom.bias = false;
        let (oh, ow) = geom.out_size(h, w);
        let x = rand64(&mut rng, b * geom.cin * h * w);
        let wt = rand64(&mut rng, geom.weight_len());
        let dy = rand64(&mut rng, b * geom.cout * oh * ow);
        let a = dot(&conv_forward_f64(&geom, &x, b, h, w, &wt, None), &dy);
        let bd = dot(&x, &conv_backward_data_f64(&geom, &dy, b, h, w, &wt));
        let cw = dot(&wt, &conv_backward_weight_f64(&geom, &x, &dy, b, h, w).0);
        let err = ((a - bd).abs()).max((a - cw).abs()) / a.abs().max(1e-30);
        println!("{name}: <conv(x), dy> = {a:.12}, <x, dx> = {bd:.12}, <w, dw> = {cw:.12}; relative gap {err:.2e} (tolerance 1e-12)");
        assert!(err < 1e-12, "{name}: adjoint identity off by {err:e}");
    }
}

#[test]
fn cpu_twin_gradients_match_central_differences() {
    // L = <conv(x; w, bias), dy>; dL/dw, dL/dx, dL/dbias by central differences in f64
    let mut rng = Rng::new(32);
    let eps = 1e-3;
    for (name, geom, b, h, w) in twin_cases() {
        let (oh, ow) = geom.out_size(h, w);
        let x = rand64(&mut rng, b * geom.cin * h * w);
        let wt = rand64(&mut rng, geom.weight_len());
        let bias = rand64(&mut rng, geom.cout);
        let dy = rand64(&mut rng, b * geom.cout * oh * ow);
        let bias_opt = geom.bias.then_some(&bias[..]);
        let loss = |x: &[f64], wt: &[f64], bias: Option<&[f64]>| dot(&conv_forward_f64(&geom, x, b, h, w, wt, bias), &dy);
        let (dw, db) = conv_backward_weight_f64(&geom, &x, &dy, b, h, w);
        let dx = conv_backward_data_f64(&geom, &dy, b, h, w, &wt);
        let mut worst = 0f64;
        let mut check = |analytic: f64, plus: f64, minus: f64| {
            let fd = (plus - minus) / (2.0 * eps);
            worst = worst.max((fd - analytic).abs() / analytic.abs().max(1.0));
        };
        for _ in 0..6 {
            let i = (rng.next_f32() * wt.len() as f32) as usize % wt.len();
            let (mut p, mut m) = (wt.clone(), wt.clone());
            p[i] += eps;
            m[i] -= eps;
            check(dw[i], loss(&x, &p, bias_opt), loss(&x, &m, bias_opt));
            let j = (rng.next_f32() * x.len() as f32) as usize % x.len();
            let (mut p, mut m) = (x.clone(), x.clone());
            p[j] += eps;
            m[j] -= eps;
            check(dx[j], loss(&p, &wt, bias_opt), loss(&m, &wt, bias_opt));
        }
        if geom.bias {
            for o in 0..geom.cout {
                let (mut p, mut m) = (bias.clone(), bias.clone());
                p[o] += eps;
                m[o] -= eps;
                check(db[o], loss(&x, &wt, Some(&p)), loss(&x, &wt, Some(&m)));
            }
        }
        println!("{name}: worst |central difference - gradient| / max(1, |gradient|) = {worst:.2e} (tolerance 1e-8)");
        assert!(worst < 1e-8, "{name}: gradient off by {worst:e}");
    }
}

// ---- bad input ----

fn bad_setup(cin: usize) -> (std::sync::Arc<Gpu>, Fmap, Fmap, ParamSlice) {
    let g = gpu();
    let x = Fmap::new(&g, 1, cin, 6, 8);
    let y = Fmap::new(&g, 1, 8, 6, 8);
    let mut rng = Rng::new(40);
    let w = param(&g, &mut rng, &vec![0.0; 8 * 4 * 9], 0);
    (g, x, y, w)
}

/// Records `geom`'s forward on [`bad_setup`]'s maps (which must panic).
fn forward_on_bad_setup(g: &Gpu, geom: ConvGeom, x: &Fmap, w: &ParamSlice, y: &Fmap) {
    let op = ConvForward {
        x,
        weight: w,
        bias: None,
        y,
    };
    geom.record_forward(g, &mut CommandList::new(), "bad", &op);
}

#[test]
#[should_panic(expected = "expected a [1, 4, 6, 8] map")]
fn wrong_input_channels_panic() {
    let (g, x, y, w) = bad_setup(5);
    forward_on_bad_setup(&g, ConvGeom::conv(4, 8, 3, 1, 1, false), &x, &w, &y);
}

#[test]
#[should_panic(expected = "expected a [1, 8, 3, 4] map")]
fn wrong_output_size_panics() {
    let (g, x, y, w) = bad_setup(4);
    forward_on_bad_setup(&g, ConvGeom::conv(4, 8, 3, 2, 1, false), &x, &w, &y);
}

#[test]
#[should_panic(expected = "the layer needs 288")]
fn short_weight_slice_panics() {
    let (g, x, _, w) = bad_setup(4);
    let dw = ParamSlice { len: 287, ..w };
    let dy = Fmap::new(&g, 1, 8, 6, 8);
    let op = ConvBackwardWeight {
        x: &x,
        dy: &dy,
        dw: &dw,
        db: None,
    };
    ConvGeom::conv(4, 8, 3, 1, 1, false).record_backward_weight(&g, &mut CommandList::new(), "bad", &op);
}

#[test]
#[should_panic(expected = "unsupported geometry")]
fn unsupported_geometry_panics() {
    let (g, x, y, w) = bad_setup(4);
    forward_on_bad_setup(&g, ConvGeom::conv(4, 8, 3, 2, 0, false), &x, &w, &y);
}
