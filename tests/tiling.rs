//! Tiling the full-resolution refinement (issue 21): the planner's windows, halos and
//! memory estimate on the CPU, the crop / paste kernel against its CPU twin, and the
//! tiled front end + head against the same on the whole image, bit for bit.

mod common;

use common::{Rng, gpu};
use ddlmvs::gpu::{CommandList, Gpu};
use ddlmvs::model::network::{RefineInputs, TILE_LABEL, range_uniform};
use ddlmvs::model::tiling::{
    ALIGN, TileBudget, TilePlan, feature_cost, feature_halo, halo, plan_features, plan_refinement, plan_tiles, refine_cost,
};
use ddlmvs::model::{HeadKind, PatchmatchNet, Weights};
use ddlmvs::nn::rect::{PlaneSet, Rect, RectCopy, copy_rect_cpu, record_copy_rect};

const HEADS: [HeadKind; 2] = [HeadKind::PatchmatchNet, HeadKind::Ddl];

/// The bundled weights of `head` (the DDL file has no `conv3` / `res`).
fn weights_for(head: HeadKind) -> Weights {
    match head {
        HeadKind::Ddl => Weights::bundled_ddl(),
        HeadKind::PatchmatchNet => Weights::bundled_patchmatchnet(),
    }
    .unwrap()
}

/// Every output pixel in exactly one tile; every window aligned, of one size, inside the
/// image, holding its tile with `halo` pixels either side wherever the image goes on.
fn check_cover(h: usize, w: usize, tile: usize, halo: usize) -> usize {
    let tiles = plan_tiles(h, w, tile, halo);
    let mut hits = vec![0u8; h * w];
    let image = Rect::new(0, 0, h, w);
    for t in &tiles {
        assert!(image.contains(&t.src) && t.src.contains(&t.out), "{t:?} in {w}x{h}");
        assert_eq!((t.src.h, t.src.w), (tiles[0].src.h, tiles[0].src.w), "windows of one size");
        assert!(
            [t.src.y, t.src.x, t.src.h, t.src.w].iter().all(|v| v % ALIGN == 0),
            "{t:?} not aligned"
        );
        assert!(t.out.h <= tile.div_ceil(ALIGN) * ALIGN && t.out.w <= tile.div_ceil(ALIGN) * ALIGN);
        assert!(t.src.y == 0 || t.src.y + halo <= t.out.y, "{t:?}: no halo above");
        assert!(t.src.x == 0 || t.src.x + halo <= t.out.x, "{t:?}: no halo left");
        assert!(
            t.src.y + t.src.h == h || t.out.y + t.out.h + halo <= t.src.y + t.src.h,
            "{t:?}: no halo below"
        );
        assert!(
            t.src.x + t.src.w == w || t.out.x + t.out.w + halo <= t.src.x + t.src.w,
            "{t:?}: no halo right"
        );
        for y in t.out.y..t.out.y + t.out.h {
            for x in t.out.x..t.out.x + t.out.w {
                hits[y * w + x] += 1;
            }
        }
    }
    assert!(
        hits.iter().all(|&n| n == 1),
        "{w}x{h} tile {tile}: a pixel is not covered exactly once"
    );
    tiles.len()
}

#[test]
fn tiles_cover_the_image_once_with_aligned_windows_and_halos() {
    for (h, w, tile) in [
        (1200, 1600, 512),
        (360, 488, 128),
        (4000, 6000, 1024),
        (240, 320, 1000),
        (64, 96, 8),
    ] {
        for head in HEADS {
            let n = check_cover(h, w, tile, halo(head));
            println!("{w}x{h}, tile {tile}, {} head (halo {}): {n} tiles", head.name(), halo(head));
        }
    }
}

#[test]
fn halos_cover_the_receptive_field() {
    // chain of radii times input scales: DDL 50 (+8 for strided rounding), residual 9 (+2)
    // FeatureNet: 44 along conv0..conv10, 8 + 4 for the FPN's up-samplings, + 8
    let (ddl, pm, feat) = (halo(HeadKind::Ddl), halo(HeadKind::PatchmatchNet), feature_halo());
    println!("halo: ddl {ddl} px, patchmatchnet {pm} px, featurenet {feat} px");
    assert_eq!((ddl, pm, feat), (64, 16, 64));
}

#[test]
fn planner_tiles_only_what_does_not_fit() {
    let default = TileBudget {
        binding: 128 << 20,
        memory: 2 << 30,
    };
    for head in HEADS {
        let c = refine_cost(head);
        println!(
            "{}: {:.1} B/px per window, largest buffer {:.1} B/px, full-size outputs {:.1} B/px",
            head.name(),
            c.bytes_per_px,
            c.largest_per_px,
            c.output_per_px
        );
        assert_eq!(plan_refinement(head, (1200, 1600), default, None), Ok(TilePlan::Whole));
        // the DDL mixture [6, H, W] stays one full-size buffer: 24 B/px, so up to 5.5 MP
        let sizes: &[(usize, usize)] = match head {
            HeadKind::Ddl => &[(1800, 2400), (2000, 2664)],
            HeadKind::PatchmatchNet => &[(3000, 4000), (4000, 6000)],
        };
        for &(h, w) in sizes {
            let Ok(TilePlan::Tiled { tile, tiles }) = plan_refinement(head, (h, w), default, None) else {
                panic!("{w}x{h} should be tiled")
            };
            let win = tiles[0].src.area() as f64;
            println!(
                "  {w}x{h}: tile {tile}, {} windows of {}x{}",
                tiles.len(),
                tiles[0].src.w,
                tiles[0].src.h
            );
            assert!(c.largest_per_px * win <= default.binding as f64);
            assert!(c.bytes_per_px * win + c.output_per_px * (h * w) as f64 <= default.memory as f64);
        }
        if head == HeadKind::Ddl {
            let err = plan_refinement(head, (3000, 4000), default, None).expect_err("the 12 MP mixture is over 128 MiB");
            println!("  4000x3000: {err:?}");
            assert!(err.largest > default.binding);
        }
        let tight = TileBudget {
            memory: 8 << 20,
            ..default
        };
        let err = plan_refinement(head, (3000, 4000), tight, None).expect_err("8 MiB cannot hold 12 MP outputs");
        println!("  4000x3000 in 8 MiB: {err:?}");
        assert!(err.memory > tight.memory);
    }
}

#[test]
fn copy_rect_matches_cpu() {
    let g = gpu();
    let (sh, sw, dh, dw, c) = (13, 21, 9, 11, 3);
    let src = Rng::new(3).vec(c * sh * sw, -1.0, 1.0);
    let mut want = Rng::new(4).vec(c * dh * dw, -1.0, 1.0);
    let s = g.upload(&[c, sh, sw], &src);
    let d = g.upload(&[c, dh, dw], &want);
    let from = Rect::new(2, 5, 6, 7);
    let mut list = CommandList::new();
    let copy = RectCopy {
        src: PlaneSet::of(&s, (sh, sw)),
        from,
        dst: PlaneSet::of(&d, (dh, dw)),
        to: (3, 4),
        c,
    };
    record_copy_rect(&g, &mut list, TILE_LABEL, copy);
    g.run(&list).unwrap();
    copy_rect_cpu(&src, (sh, sw), from, &mut want, (dh, dw), (3, 4), c);
    let got = g.read(&d).unwrap();
    let differ = got.iter().zip(&want).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
    println!(
        "copy_rect: {differ} of {} values differ from the CPU twin (tolerance: none)",
        want.len()
    );
    assert_eq!(differ, 0);
}

/// A view's refinement on the whole image and in tiles of `tile`: the number of output
/// values whose bits differ, and how many there are.
fn tiled_vs_whole(g: &Gpu, net: &PatchmatchNet, (h, w): (usize, usize), tile: usize) -> (usize, usize, usize) {
    let mut rng = Rng::new((h * w) as u64);
    let image = g.upload(&[3, h, w], &rng.vec(3 * h * w, 0.0, 1.0));
    let depth1 = g.upload(&[h / 2, w / 2], &rng.vec(h * w / 4, 2.0, 6.0));
    let cam = ddlmvs::io::camera::Camera {
        extrinsic: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
        intrinsic: [[500.0, 0.0, w as f32 / 2.0], [0.0, 500.0, h as f32 / 2.0], [0.0, 0.0, 1.0]],
        depth_min: 1.5,
        depth_max: 7.0,
    };
    let range = range_uniform(g, &cam);
    let x = RefineInputs {
        image: &image,
        depth1: &depth1,
        range: &range,
    };
    let run = |plan: &TilePlan| {
        let mut list = CommandList::new();
        let submit = |l: &CommandList| g.submit(l);
        let (d, m) = net.record_refinement(g, &mut list, &x, plan, Some(&submit)).unwrap();
        g.submit(&list).unwrap();
        let mut v = g.read(&d).unwrap();
        if let Some(m) = m {
            v.extend(g.read(&m.mixture).unwrap());
            v.extend(g.read(&m.mode).unwrap());
        }
        v
    };
    let whole = run(&TilePlan::Whole);
    let Ok(plan) = plan_refinement(net.head_kind(), (h, w), TileBudget { binding: 0, memory: 0 }, Some(tile)) else {
        unreachable!("a forced tile always plans")
    };
    let TilePlan::Tiled { tiles, .. } = &plan else { unreachable!() };
    let tiled = run(&plan);
    let differ = whole.iter().zip(&tiled).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
    (differ, whole.len(), tiles.len())
}

fn assert_tiled_equals_whole(head: HeadKind, size: (usize, usize), tile: usize) {
    let g = gpu();
    let net = PatchmatchNet::load_with_head(&weights_for(head), &g, Some(head)).unwrap();
    let t = std::time::Instant::now();
    let (differ, n, tiles) = tiled_vs_whole(&g, &net, size, tile);
    println!(
        "{} head at {}x{}, {tiles} tiles of at most {tile} px (halo {}): {differ} of {n} output values differ \
         from the untiled run (tolerance: none, bit-identical) [{:.1} s]",
        head.name(),
        size.1,
        size.0,
        halo(head),
        t.elapsed().as_secs_f64()
    );
    assert_eq!(differ, 0);
}

/// One test per head and size: forced tiling at a size that is not a multiple of the
/// tile and at 1600x1200, each against the untiled run.
macro_rules! tiled_equals_whole {
    ($($name:ident: $head:ident, $size:expr, $tile:expr;)*) => {$(
        #[test]
        fn $name() {
            assert_tiled_equals_whole(HeadKind::$head, $size, $tile);
        }
    )*};
}

tiled_equals_whole! {
    tiled_ddl_head_is_bit_identical_at_a_size_not_a_multiple_of_the_tile: Ddl, (360, 488), 128;
    tiled_residual_head_is_bit_identical_at_a_size_not_a_multiple_of_the_tile: PatchmatchNet, (360, 488), 104;
    tiled_residual_head_is_bit_identical_at_1600x1200: PatchmatchNet, (1200, 1600), 512;
    tiled_ddl_head_is_bit_identical_at_1600x1200: Ddl, (1200, 1600), 800;
}

/// Bytes `held` by a recorded window against the planner's `estimate`: at least the
/// estimate and at most 20 % more (the pool's size classes round each buffer up by up to
/// 12.5 %; uniforms).
fn assert_estimate(what: &str, held: u64, estimate: f64) {
    let ratio = held as f64 / estimate;
    println!(
        "{what}: {:.2} MiB allocated, estimate {:.2} MiB (ratio {ratio:.3}; tolerance 1.0..1.2)",
        held as f64 / 1048576.0,
        estimate / 1048576.0
    );
    assert!((1.0..=1.2).contains(&ratio));
}

/// The planner's bytes per window pixel against what recording one window allocates
/// (every tensor stays bound by the list, so all of them are live at the end).
#[test]
fn memory_estimate_matches_what_a_window_allocates() {
    let g = gpu();
    for head in HEADS {
        let net = PatchmatchNet::load_with_head(&weights_for(head), &g, Some(head)).unwrap();
        let (h, w) = (360, 488);
        let range = g.uniform(&[0u8; 16]);
        let before = g.live_bytes();
        let (image, depth1) = (g.tensor(&[3, h, w]), g.tensor(&[h / 2, w / 2]));
        let x = RefineInputs {
            image: &image,
            depth1: &depth1,
            range: &range,
        };
        let mut list = CommandList::new();
        let out = net.record_refinement(&g, &mut list, &x, &TilePlan::Whole, None).unwrap();
        let held = g.live_bytes() - before;
        assert_estimate(
            &format!("{} head, {w}x{h} window", head.name()),
            held,
            refine_cost(head).bytes_per_px * (h * w) as f64,
        );
        drop((out, list));
    }
}

/// The whole network through the engine on the bundled demo scene (320x240, 1 source),
/// with FeatureNet and the refinement in forced tiles of 160 px (4 windows each) and
/// untiled: the same bits in every map. The DDL head only (the residual head's tiles are
/// checked above); its mixture maps come through the engine's read-back.
#[test]
fn engine_with_forced_tiles_gives_the_untiled_maps() {
    let g = gpu();
    let scene = ddlmvs::io::scene::Scene::open(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/demo"))).unwrap();
    let load = |id| {
        let (image, camera) = scene.load_network_image(id, None).unwrap();
        ddlmvs::engine::ImageInput { image, camera }
    };
    let (r, srcs) = (load(0), [load(1)]);
    let head = HeadKind::Ddl;
    let weights = weights_for(head);
    let run = |tile: Option<usize>| {
        let mut cfg = ddlmvs::engine::EngineConfig {
            head: Some(head),
            ..Default::default()
        };
        cfg.network.tiling.tile = tile;
        let e = ddlmvs::engine::Engine::with_gpu(g.clone(), &weights, cfg).unwrap();
        let v = e.infer(&r, &srcs).unwrap();
        let mut maps = vec![v.depth.data, v.confidence.data];
        if let Some(m) = v.mixture {
            maps.extend(m.named().iter().map(|(_, t)| t.data.clone()));
        }
        (maps.concat(), v.peak_gpu_bytes)
    };
    let ((whole, peak_whole), (tiled, peak_tiled)) = (run(None), run(Some(160)));
    let differ = whole.iter().zip(&tiled).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
    println!(
        "{} head, demo view 0 at 320x240, tiles of 160 px: {differ} of {} values differ (tolerance: none); \
         peak {:.1} MiB untiled, {:.1} MiB tiled",
        head.name(),
        whole.len(),
        peak_whole as f64 / 1048576.0,
        peak_tiled as f64 / 1048576.0
    );
    assert_eq!((differ, whole.len()), (0, tiled.len()));
}

/// FeatureNet on the whole image and window by window: (differing values, values, tiles).
fn features_tiled_vs_whole(g: &Gpu, net: &PatchmatchNet, (h, w): (usize, usize), tile: usize) -> (usize, usize, usize) {
    let image = g.upload(&[3, h, w], &Rng::new(7 + h as u64).vec(3 * h * w, 0.0, 1.0));
    let read =
        |maps: &ddlmvs::model::featurenet::FeatureMaps| -> Vec<f32> { maps.levels.iter().flat_map(|t| g.read(t).unwrap()).collect() };
    let mut list = CommandList::new();
    let whole = net.feature.record(g, &mut list, &image);
    g.submit(&list).unwrap();
    let whole = read(&whole);
    let none = TileBudget { binding: 0, memory: 0 };
    let Ok(TilePlan::Tiled { tiles, .. }) = plan_features((h, w), none, Some(tile)) else {
        unreachable!("a forced tile always plans")
    };
    let mut list = CommandList::new();
    let submit = |l: &CommandList| g.submit(l);
    let tiled = net.feature.record_tiled(g, &mut list, &image, &tiles, Some(&submit)).unwrap();
    g.submit(&list).unwrap();
    let tiled = read(&tiled);
    let differ = whole.iter().zip(&tiled).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
    (differ, whole.len(), tiles.len())
}

fn assert_features_tiled_equal_whole(size: (usize, usize), tile: usize) {
    let g = gpu();
    let net = PatchmatchNet::load_with_head(&Weights::bundled_patchmatchnet().unwrap(), &g, None).unwrap();
    let t = std::time::Instant::now();
    let (differ, n, tiles) = features_tiled_vs_whole(&g, &net, size, tile);
    println!(
        "featurenet at {}x{}, {tiles} tiles of at most {tile} px (halo {}): {differ} of {n} feature values differ \
         from the untiled run (tolerance: none, bit-identical) [{:.1} s]",
        size.1,
        size.0,
        feature_halo(),
        t.elapsed().as_secs_f64()
    );
    assert_eq!(differ, 0);
}

#[test]
fn tiled_featurenet_is_bit_identical_at_a_size_not_a_multiple_of_the_tile() {
    assert_features_tiled_equal_whole((360, 488), 128);
}

#[test]
fn tiled_featurenet_is_bit_identical_at_1600x1200() {
    assert_features_tiled_equal_whole((1200, 1600), 800);
}

/// FeatureNet's bytes per pixel against what recording it on one window allocates.
#[test]
fn feature_memory_estimate_matches_what_a_window_allocates() {
    let g = gpu();
    let net = PatchmatchNet::load_with_head(&Weights::bundled_patchmatchnet().unwrap(), &g, None).unwrap();
    let (h, w) = (360, 488);
    let before = g.live_bytes();
    let image = g.tensor(&[3, h, w]);
    let mut list = CommandList::new();
    let maps = net.feature.record(&g, &mut list, &image);
    let held = g.live_bytes() - before;
    assert_estimate(
        &format!("featurenet, {w}x{h} window"),
        held,
        feature_cost().bytes_per_px * (h * w) as f64,
    );
    drop((maps, list));
}

/// Buffers the pool keeps for reuse are given back to the device on request (the
/// planners do so when live and pooled buffers together exceed the memory budget).
#[test]
fn pooled_buffers_are_released() {
    // a device of its own: tests on threads share `gpu()` and its pool
    let g = Gpu::new().unwrap();
    let before = g.created_bytes();
    drop(g.tensor(&[1 << 20]));
    let pooled = g.created_bytes() - before;
    let freed = g.release_pooled();
    println!(
        "a 4 MiB tensor dropped: {pooled} bytes pooled, {freed} released, {} bytes still created",
        g.created_bytes()
    );
    assert!(pooled >= 4 << 20 && freed >= pooled && g.created_bytes() <= before);
}
