mod common;
use common::*;
use ddlmvs::gpu::CommandList;
use ddlmvs::nn::conv::View;
use ddlmvs::nn::{Conv2d, ConvKind};

#[test]
fn conv_speed() {
    let g = gpu();
    let mut rng = Rng::new(1);
    for (cin, cout, k, s, h, w) in [(16usize, 16usize, 3usize, 1usize, 240usize, 320usize), (8, 8, 3, 1, 480, 640), (3, 8, 3, 1, 480, 640), (8, 16, 5, 2, 480, 640), (64, 64, 3, 1, 60, 80)] {
        let conv = Conv2d::new("t", cin, cout, ConvKind::Conv { k, stride: s, pad: k / 2, dil: 1 }, true, rng.vec(cout * cin * k * k, -0.5, 0.5), rng.vec(cout, -0.1, 0.1));
        let (oh, ow) = conv.out_size(h, w);
        let x = g.upload(&[cin, h, w], &rng.vec(cin * h * w, -1.0, 1.0));
        let y = g.tensor(&[cout, oh, ow]);
        let gc = conv.to_gpu(&g);
        let mut list = CommandList::new();
        for _ in 0..5 { gc.record(&mut list, View::chw(&x), h, w, View::chw(&y)); }
        g.run(&list).unwrap();
        let t = std::time::Instant::now();
        g.run(&list).unwrap();
        let dt = t.elapsed().as_secs_f64();
        println!("{cin}->{cout} k{k} s{s} {w}x{h}: {:.2} GFLOP/s ({:.1} ms per conv)", 2.0 * list.total_macs() as f64 / dt / 1e9, dt * 200.0);
    }
}

#[test]
fn warp_speed() {
    use ddlmvs::gpu::KernelSpec;
    let g = gpu();
    let mut rng = Rng::new(2);
    for (h, w, c, gr, nh) in [(60usize, 80usize, 64usize, 8usize, 64usize), (240, 320, 16, 4, 8)] {
        let hw = h * w;
        let rf = g.upload(&[h, w, c], &rng.vec(hw * c, -1.0, 1.0));
        let sf = g.upload(&[h, w, c], &rng.vec(hw * c, -1.0, 1.0));
        let hyp = g.upload(&[nh, h, w], &rng.vec(hw * nh, 0.5, 0.6));
        let vw = g.upload(&[4, h, w], &rng.vec(hw * 4, 0.0, 1.0));
        let agg = g.tensor(&[gr, nh, h, w]);
        let mut wb: Vec<u8> = Vec::new();
        for f in [1.0f32, 0.01, 0.0, 2.0, -0.01, 1.0, 0.0, 1.5, 0.0, 0.0, 1.0, 0.01] { wb.extend_from_slice(&f.to_le_bytes()); }
        for u in [0u32, 1, 0, 0] { wb.extend_from_slice(&u.to_le_bytes()); }
        let warp = g.uniform(&wb);
        let mut list = CommandList::new();
        for _ in 0..10 {
            list.push("warp", KernelSpec::new("pm_warp_accumulate").u("H", h).u("W", w).u("C", c).u("G", gr).u("NH", nh),
                vec![(&warp).into(), (&rf.buffer).into(), (&sf.buffer).into(), (&hyp.buffer).into(), (&vw.buffer).into(), (&agg.buffer).into()], hw * nh, 0);
        }
        g.run(&list).unwrap();
        let t = std::time::Instant::now();
        g.run(&list).unwrap();
        let dt = t.elapsed().as_secs_f64() / 10.0;
        println!("warp {w}x{h} C{c} NH{nh}: {:.2} ms per dispatch, {:.1} M invocations/s", dt * 1e3, (hw * nh) as f64 / dt / 1e6);
    }
}
