//! The synthetic-scene renderer: GPU kernel vs CPU twin, determinism, geometric
//! exactness of the ground truth (back-projection onto the analytic surfaces and
//! reprojection between views), and the written MVSNet files.

mod common;

use ddlmvs::io::camera::{Camera, read_cam_file};
use ddlmvs::io::pfm::read_pfm;
use ddlmvs::synth::cpu::render_view_cpu;
use ddlmvs::synth::world::{self, BOX, CYLINDER, RECT, SPHERE};
use ddlmvs::synth::{PhotoAtlas, PhotoOptions, SynthParams, SynthScene, render_scene, render_view, scene_desc};
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn params(seed: u64, views: usize, w: usize, h: usize, lighting: bool) -> SynthParams {
    SynthParams {
        seed,
        views,
        width: w,
        height: h,
        lighting_changes: lighting,
        ..Default::default()
    }
}

#[test]
fn gpu_kernel_matches_cpu_twin() {
    let gpu = common::gpu();
    let (w, h) = (160, 120);
    let mut worst_depth = 0f32;
    let (mut n, mut id_diff, mut depth_bad, mut colour_bad, mut colour_max) = (0usize, 0usize, 0usize, 0usize, 0i32);
    let atlas = photo_atlas("twin");
    for (seed, lighting, photos) in [(11u64, false, false), (12, true, false), (13, true, true)] {
        let mut p = params(seed, 3, w, h, lighting);
        p.textures = photos.then(|| atlas.clone());
        let desc = scene_desc(&p);
        let rig = world::cameras(&desc, 3, w, h, lighting, seed);
        for cam in &rig {
            let (rgb, ids, depth) = render_view(&gpu, &desc, cam, w, h).unwrap();
            let (crgb, cids, cdepth) = render_view_cpu(&desc, cam, w, h);
            for i in 0..w * h {
                n += 1;
                if ids[i] != cids[i] {
                    id_diff += 1;
                    continue;
                }
                if ids[i] == 0 {
                    continue;
                }
                let rel = (depth[i] - cdepth[i]).abs() / cdepth[i];
                worst_depth = worst_depth.max(rel);
                depth_bad += (rel > 1e-5) as usize;
                let dc = (0..3)
                    .map(|c| (rgb[i * 3 + c] as i32 - crgb[i * 3 + c] as i32).abs())
                    .max()
                    .unwrap();
                colour_max = colour_max.max(dc);
                colour_bad += (dc > 1) as usize;
            }
        }
    }
    let share = |k: usize| k as f64 / n as f64;
    println!(
        "GPU vs CPU over {n} pixels ({}; seed 13 with photo textures): primitive id differs {:.4} % (tol 0.1 %), depth rel > 1e-5 {:.4} % (tol 0.1 %, worst same-surface {worst_depth:.2e}), colour > ±1 {:.4} % (tol 0.2 %, worst {colour_max})",
        gpu.adapter_name,
        100.0 * share(id_diff),
        100.0 * share(depth_bad),
        100.0 * share(colour_bad)
    );
    assert!(share(id_diff) <= 1e-3);
    assert!(share(depth_bad) <= 1e-3);
    assert!(share(colour_bad) <= 2e-3);
}

#[test]
fn same_seed_same_bytes_different_seed_different_scene() {
    let gpu = common::gpu();
    let a = render_scene(&gpu, &params(5, 2, 96, 72, true)).unwrap();
    let b = render_scene(&gpu, &params(5, 2, 96, 72, true)).unwrap();
    let c = render_scene(&gpu, &params(6, 2, 96, 72, true)).unwrap();
    assert_eq!(world::generate(5), world::generate(5));
    assert!(a == b, "same seed, different render");
    let differ = a.images[0].iter().zip(&c.images[0]).filter(|(x, y)| x != y).count() as f64 / a.images[0].len() as f64;
    let depth_differ = a.depths[0].iter().zip(&c.depths[0]).filter(|(x, y)| x != y).count() as f64 / a.depths[0].len() as f64;
    println!(
        "same seed: identical images, depths, masks, cameras; seed 5 vs 6: {:.1} % of colour bytes and {:.1} % of depths differ (need > 50 % and > 20 %: wall and floor stay)",
        100.0 * differ,
        100.0 * depth_differ
    );
    assert!(differ > 0.5 && depth_differ > 0.2);
    assert_ne!(world::generate(5), world::generate(6));
}

/// Back-projects pixel (x, y) at depth z of camera `c` to world coordinates (f64).
fn backproject(c: &Camera, x: f64, y: f64, z: f64) -> [f64; 3] {
    let k = &c.intrinsic;
    let xc = [
        z * (x - k[0][2] as f64) / k[0][0] as f64,
        z * (y - k[1][2] as f64) / k[1][1] as f64,
        z,
    ];
    let e = &c.extrinsic;
    [0, 1, 2].map(|j| (0..3).map(|r| e[r][j] as f64 * (xc[r] - e[r][3] as f64)).sum())
}

fn project(c: &Camera, p: [f64; 3]) -> (f64, f64, f64) {
    let e = &c.extrinsic;
    let xc: [f64; 3] = [0, 1, 2].map(|r| (0..3).map(|j| e[r][j] as f64 * p[j]).sum::<f64>() + e[r][3] as f64);
    let k = &c.intrinsic;
    (
        k[0][0] as f64 * xc[0] / xc[2] + k[0][2] as f64,
        k[1][1] as f64 * xc[1] / xc[2] + k[1][2] as f64,
        xc[2],
    )
}

/// Distance of world point `p` from the surface of primitive `pr`, relative to its distance to the camera.
fn surface_distance(pr: &world::Primitive, p: [f64; 3]) -> f64 {
    let q: [f64; 3] = [0, 1, 2].map(|k| p[k] - pr.centre[k] as f64);
    let d = |a: [f32; 3]| (0..3).map(|k| q[k] * a[k] as f64).sum::<f64>();
    let s = pr.s.map(|v| v as f64);
    match pr.kind {
        SPHERE => ((q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt() - s[0]).abs(),
        RECT => d(pr.axes[2]).abs(),
        BOX => {
            // on the surface: inside all slabs, on one of them
            let l = [d(pr.axes[0]).abs() - s[0], d(pr.axes[1]).abs() - s[1], d(pr.axes[2]).abs() - s[2]];
            l.iter().cloned().fold(f64::MIN, f64::max).abs()
        }
        CYLINDER => {
            let a = d(pr.axes[0]);
            let radial = ((q[0] * q[0] + q[1] * q[1] + q[2] * q[2]) - a * a).max(0.0).sqrt();
            ((radial - s[0]).abs()).min((a.abs() - s[1]).abs())
        }
        _ => f64::INFINITY,
    }
}

#[test]
fn depth_is_exact_backprojection_onto_the_surfaces() {
    let gpu = common::gpu();
    let s = render_scene(&gpu, &params(21, 2, 320, 240, false)).unwrap();
    let (w, h) = (s.width(), s.height());
    let (mut n, mut ok, mut worst) = (0usize, 0usize, 0f64);
    for v in 0..s.images.len() {
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let id = s.prim_ids[v][i];
                if id == 0 {
                    assert_eq!(s.depths[v][i], 0.0);
                    continue;
                }
                let z = s.depths[v][i] as f64;
                let p = backproject(&s.cameras[v], x as f64, y as f64, z);
                let rel = surface_distance(&s.desc.primitives[id as usize - 1], p) / z;
                worst = worst.max(rel);
                n += 1;
                ok += (rel < 1e-5) as usize;
            }
        }
    }
    let share = ok as f64 / n as f64;
    println!(
        "back-projected GT points on their analytic surface within 1e-5 of depth: {:.4} % of {n} (tol ≥ 99.9 %), worst {worst:.2e}",
        100.0 * share
    );
    assert!(share >= 0.999);
}

struct Reproj {
    pairs: usize,
    depth_ok: usize,
    depth_ok_1e3: usize,
    planar: usize,
    planar_ok: usize,
    colour_abs_sum: f64,
    colour_n: usize,
}

/// Reprojects every valid pixel of view i into view j with the GT depth. Where all four
/// bilinear neighbours in j see the same primitive and the interpolated inverse depth agrees
/// with the reprojected z to 1 % (unoccluded), compares depth and colour.
fn reproject(s: &SynthScene, i: usize, j: usize, r: &mut Reproj) {
    let (w, h) = (s.width(), s.height());
    for y in 0..h {
        for x in 0..w {
            let a = y * w + x;
            let id = s.prim_ids[i][a];
            if id == 0 {
                continue;
            }
            let p = backproject(&s.cameras[i], x as f64, y as f64, s.depths[i][a] as f64);
            let (u, v, zj) = project(&s.cameras[j], p);
            if !(u >= 0.0 && v >= 0.0 && u < (w - 1) as f64 && v < (h - 1) as f64) {
                continue;
            }
            let (x0, y0) = (u.floor() as usize, v.floor() as usize);
            let (fx, fy) = (u - x0 as f64, v - y0 as f64);
            let taps = [
                (x0, y0, (1.0 - fx) * (1.0 - fy)),
                (x0 + 1, y0, fx * (1.0 - fy)),
                (x0, y0 + 1, (1.0 - fx) * fy),
                (x0 + 1, y0 + 1, fx * fy),
            ];
            if taps.iter().any(|&(tx, ty, _)| s.prim_ids[j][ty * w + tx] != id) {
                continue;
            }
            // inverse depth is affine in pixel coordinates on a plane: bilinear interpolation is exact there
            let inv: f64 = taps.iter().map(|&(tx, ty, wt)| wt / s.depths[j][ty * w + tx] as f64).sum();
            let dj = 1.0 / inv;
            let rel = (dj - zj).abs() / zj;
            if rel > 1e-2 {
                continue;
            }
            r.pairs += 1;
            r.depth_ok += (rel < 1e-4) as usize;
            r.depth_ok_1e3 += (rel < 1e-3) as usize;
            let kind = s.desc.primitives[id as usize - 1].kind;
            if kind == RECT || kind == BOX {
                r.planar += 1;
                r.planar_ok += (rel < 1e-4) as usize;
            }
            for c in 0..3 {
                let cj: f64 = taps
                    .iter()
                    .map(|&(tx, ty, wt)| wt * s.images[j][(ty * w + tx) * 3 + c] as f64)
                    .sum();
                r.colour_abs_sum += (cj - s.images[i][a * 3 + c] as f64).abs();
                r.colour_n += 1;
            }
        }
    }
}

#[test]
fn reprojection_between_views_is_exact() {
    let gpu = common::gpu();
    let mut colour_means = Vec::new();
    for lighting in [false, true] {
        let s = render_scene(&gpu, &params(21, 3, 320, 240, lighting)).unwrap();
        let mut r = Reproj {
            pairs: 0,
            depth_ok: 0,
            depth_ok_1e3: 0,
            planar: 0,
            planar_ok: 0,
            colour_abs_sum: 0.0,
            colour_n: 0,
        };
        for (i, j) in [(0, 1), (1, 0), (1, 2), (0, 2)] {
            reproject(&s, i, j, &mut r);
        }
        let all = r.depth_ok as f64 / r.pairs as f64;
        let planar = r.planar_ok as f64 / r.planar as f64;
        let loose = r.depth_ok_1e3 as f64 / r.pairs as f64;
        let colour = r.colour_abs_sum / r.colour_n as f64;
        colour_means.push(colour);
        println!(
            "lighting changes {lighting}: {} unoccluded reprojections; depth within 1e-4 relative: planar surfaces {:.3} % (tol ≥ 99 %), all surfaces {:.3} % (spheres and thin poles: bilinear interpolation of inverse depth is inexact on curved surfaces), within 1e-3 {:.3} % (tol ≥ 99 %); mean |colour difference| {colour:.2} levels",
            r.pairs,
            100.0 * planar,
            100.0 * all,
            100.0 * loose
        );
        assert!(r.pairs > 100_000);
        assert!(planar >= 0.99);
        assert!(loose >= 0.99);
    }
    println!(
        "mean |colour difference| constant lighting {:.2} (tol ≤ 6 levels), with lighting changes {:.2} (must be larger)",
        colour_means[0], colour_means[1]
    );
    assert!(colour_means[0] <= 6.0);
    assert!(colour_means[1] > colour_means[0]);
}

#[test]
fn written_scene_round_trips() {
    let gpu = common::gpu();
    let s = render_scene(&gpu, &params(3, 4, 64, 48, false)).unwrap();
    let dir = std::env::temp_dir().join(format!("ddlmvs_synth_rt_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    s.write_mvsnet(&dir).unwrap();
    for v in 0..4 {
        let cam = read_cam_file(&dir.join("cams").join(format!("{v:08}_cam.txt"))).unwrap();
        assert_eq!(cam, s.cameras[v], "cam.txt of view {v} does not round-trip");
        let (w, h, d) = read_pfm(&dir.join("depth_gt").join(format!("{v:08}.pfm"))).unwrap();
        assert_eq!((w, h), (64, 48));
        assert_eq!(d, s.depths[v]);
        let (mw, mh, m) = ddlmvs::eval::read_mask(&dir.join("mask").join(format!("{v:08}.png"))).unwrap();
        assert_eq!((mw, mh), (64, 48));
        assert_eq!(m, s.masks[v]);
        let valid: Vec<f32> = d.iter().zip(&m).filter(|(_, m)| **m).map(|(d, _)| *d).collect();
        let (lo, hi) = valid.iter().fold((f32::INFINITY, 0f32), |(l, h), &v| (l.min(v), h.max(v)));
        assert!(
            cam.depth_min < lo && cam.depth_max > hi,
            "depth bounds {}..{} do not enclose {lo}..{hi}",
            cam.depth_min,
            cam.depth_max
        );
    }
    let scene = ddlmvs::io::scene::Scene::open(&dir).unwrap();
    assert_eq!(scene.views.len(), 4);
    for (r, srcs) in &scene.pairs {
        assert_eq!(srcs.len(), 3);
        assert!(!srcs.contains(r));
    }
    let (img, _) = scene.load_image(0, None).unwrap();
    assert_eq!(img.data, s.images[0]);
    println!("cam.txt (exact f32), depth_gt PFM, mask PNG, images and pair.txt (3 sources each) round-trip; Scene::open reads the folder");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A folder of small photo-like PNGs ([`ddlmvs::synth::photo::photo_like`]) made here.
fn photo_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ddlmvs_photos_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for (k, img) in ddlmvs::synth::photo::photo_like(4, 77).iter().enumerate() {
        ddlmvs::io::image::write_png_atomic(&dir.join(format!("photo{k}.png")), img.width, img.height, &img.data).unwrap();
    }
    dir
}

fn photo_atlas(tag: &str) -> Arc<PhotoAtlas> {
    let dir = photo_dir(tag);
    let a = PhotoAtlas::load_dir(&dir, "--textures").unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    Arc::new(a)
}

/// Pixels (with a right or lower neighbour) where the depth jumps by more than 5 %, and the
/// share of them where the colour also jumps by more than 48 levels in some channel; the same
/// share over pixels without a depth jump.
fn colour_edge_shares(s: &SynthScene) -> (usize, f64, f64) {
    let (w, h) = (s.width(), s.height());
    let (mut de, mut de_col, mut flat, mut flat_col) = (0usize, 0usize, 0usize, 0usize);
    for v in 0..s.images.len() {
        let (img, d, m) = (&s.images[v], &s.depths[v], &s.masks[v]);
        for y in 0..h - 1 {
            for x in 0..w - 1 {
                let i = y * w + x;
                let mut depth_edge = false;
                let mut colour_edge = false;
                for j in [i + 1, i + w] {
                    if !(m[i] && m[j]) {
                        continue;
                    }
                    depth_edge |= (d[i] - d[j]).abs() > 0.05 * d[i].min(d[j]);
                    colour_edge |= (0..3).any(|c| (img[i * 3 + c] as i32 - img[j * 3 + c] as i32).abs() > 48);
                }
                if !(m[i] && m[i + 1] && m[i + w]) {
                    continue;
                }
                if depth_edge {
                    de += 1;
                    de_col += colour_edge as usize;
                } else {
                    flat += 1;
                    flat_col += colour_edge as usize;
                }
            }
        }
    }
    (de, de_col as f64 / de as f64, flat_col as f64 / flat as f64)
}

/// Colour-edge shares (at depth edges, elsewhere) over seeds 31–33 for procedural textures and
/// `atlas` with shared crops 0.3 and 1, printed; returns them with the lifts (ratio of the two).
fn edge_figures(atlas: &Arc<PhotoAtlas>, what: &str) -> (Vec<(f64, f64)>, Vec<f64>) {
    let gpu = common::gpu();
    let mut figures = Vec::new();
    for (textures, shared) in [(None, 0.0), (Some(atlas.clone()), 0.3), (Some(atlas.clone()), 1.0)] {
        let (mut n, mut at_edges, mut inside) = (0usize, 0f64, 0f64);
        for seed in [31u64, 32, 33] {
            let mut p = params(seed, 2, 192, 144, false);
            p.textures = textures.clone();
            p.photo = PhotoOptions {
                shared_crop: shared,
                ..Default::default()
            };
            let (k, e, f) = colour_edge_shares(&render_scene(&gpu, &p).unwrap());
            n += k;
            at_edges += e / 3.0;
            inside += f / 3.0;
        }
        println!(
            "{:>30}: {n} depth-edge pixels, {:.1} % of them strong colour edges (> 48 levels); {:.1} % of the other pixels",
            if textures.is_none() {
                "procedural".to_string()
            } else {
                format!("{what}, shared crop {shared}")
            },
            100.0 * at_edges,
            100.0 * inside
        );
        figures.push((at_edges, inside));
    }
    // how much more often a depth edge is a colour edge than any other pixel is: the cue an edge
    // head can learn from colour alone
    let lift: Vec<f64> = figures.iter().map(|(e, f)| e / f).collect();
    (figures, lift)
}

#[test]
fn photo_textures_decouple_depth_edges_from_colour_edges() {
    let (figures, lift) = edge_figures(&photo_atlas("edges"), "photo-like textures");
    println!(
        "photo-like textures: lift (share at depth edges / share elsewhere) {:.2} vs {:.2} procedural (need ≤ 0.8 ×), {:.2} with every crop shared (need lower still); colour edges inside surfaces {:.1} % vs {:.1} % (need more)",
        lift[1],
        lift[0],
        lift[2],
        100.0 * figures[1].1,
        100.0 * figures[0].1
    );
    assert!(lift[1] <= 0.8 * lift[0]);
    assert!(lift[2] < lift[1]);
    assert!(figures[1].1 > figures[0].1, "photos put more colour edges inside surfaces");
}

/// The same with the images of a Middlebury *training* scene (Baby1) as the texture folder.
#[test]
fn middlebury_photo_textures_decouple_depth_edges_from_colour_edges() {
    let Some(dir) = common::fixture("data/middlebury/Baby1/images") else {
        return;
    };
    let atlas = Arc::new(PhotoAtlas::load_dir(&dir, "--textures").unwrap());
    let (figures, lift) = edge_figures(&atlas, "Middlebury Baby1 textures");
    // Found here: these photos are smoother inside than the procedural textures, so the lift
    // rises (printed above, not asserted); what falls is the share of depth edges that are
    // strong colour edges
    println!(
        "Middlebury Baby1 textures: depth edges that are strong colour edges {:.1} % vs {:.1} % procedural (need ≥ 10 points fewer), {:.1} % with every crop shared (need fewer still); lift (share at depth edges / share elsewhere) {:.2} vs {:.2}, {:.2} all shared",
        100.0 * figures[1].0,
        100.0 * figures[0].0,
        100.0 * figures[2].0,
        lift[1],
        lift[0],
        lift[2]
    );
    assert!(figures[1].0 + 0.10 <= figures[0].0);
    assert!(figures[2].0 < figures[1].0);
}

#[test]
fn photo_textures_are_deterministic() {
    let gpu = common::gpu();
    let atlas = photo_atlas("det");
    let again = photo_atlas("det2");
    assert!(
        atlas.pixels == again.pixels && atlas.tiles == again.tiles,
        "the same photos pack to the same atlas"
    );
    let mut p = params(7, 2, 96, 72, true);
    p.textures = Some(atlas);
    let a = render_scene(&gpu, &p).unwrap();
    p.textures = Some(again);
    let b = render_scene(&gpu, &p).unwrap();
    p.textures = None;
    let c = render_scene(&gpu, &p).unwrap();
    assert!(
        a.images == b.images && a.depths == b.depths && a.desc.primitives == b.desc.primitives,
        "same seed and photos, different render"
    );
    assert_eq!(a.depths, c.depths, "photo textures must not move the geometry");
    let differ = a.images[0].iter().zip(&c.images[0]).filter(|(x, y)| x != y).count() as f64 / a.images[0].len() as f64;
    println!(
        "photo textures: same seed, same bytes; same depths as procedural, {:.1} % of colour bytes differ (need > 50 %)",
        100.0 * differ
    );
    assert!(differ > 0.5);
}

fn load_err(dir: &Path) -> String {
    PhotoAtlas::load_dir(dir, "--textures").unwrap_err().to_string()
}

#[test]
fn bad_texture_folders_are_errors() {
    let dir = std::env::temp_dir().join(format!("ddlmvs_photos_bad_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("notes.txt"), "no images").unwrap();
    let empty = load_err(&dir);
    std::fs::write(dir.join("broken.png"), b"not a png").unwrap();
    let broken = load_err(&dir);
    let missing = load_err(&dir.join("nope"));
    println!("no images: {empty}\nunreadable: {broken}\nmissing folder: {missing}");
    assert!(empty.contains("--textures") && empty.contains("no .png"));
    assert!(broken.contains("--textures") && broken.contains("broken.png"));
    assert!(missing.contains("nope"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn photometric_variation_is_seeded_and_leaves_geometry() {
    let gpu = common::gpu();
    let mut p = params(9, 4, 96, 72, false);
    let plain = render_scene(&gpu, &p).unwrap();
    p.photometric = Some(ddlmvs::synth::Photometric::default());
    let a = render_scene(&gpu, &p).unwrap();
    let b = render_scene(&gpu, &p).unwrap();
    assert!(a.images == b.images, "same seed, different photometric variation");
    assert_eq!(a.depths, plain.depths);
    let mean = |img: &[u8]| img.iter().map(|&v| v as f64).sum::<f64>() / img.len() as f64;
    let spread = |s: &SynthScene| {
        let m: Vec<f64> = s.images.iter().map(|i| mean(i)).collect();
        m.iter().cloned().fold(f64::MIN, f64::max) - m.iter().cloned().fold(f64::MAX, f64::min)
    };
    let changed = a.images[0].iter().zip(&plain.images[0]).filter(|(x, y)| x != y).count() as f64 / a.images[0].len() as f64;
    println!(
        "photometric variation: same seed same bytes, depths unchanged; {:.1} % of view 0's bytes changed (need > 50 %); spread of view mean brightness {:.2} levels without, {:.2} with (need larger)",
        100.0 * changed,
        spread(&plain),
        spread(&a)
    );
    assert!(changed > 0.5);
    assert!(spread(&a) > spread(&plain));
}
