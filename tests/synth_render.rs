//! The synthetic-scene renderer: GPU kernel vs CPU twin, determinism, geometric
//! exactness of the ground truth (back-projection onto the analytic surfaces and
//! reprojection between views), and the written MVSNet files.

mod common;

use ddlmvs::io::camera::{Camera, read_cam_file};
use ddlmvs::io::pfm::read_pfm;
use ddlmvs::synth::cpu::render_view_cpu;
use ddlmvs::synth::world::{self, BOX, CYLINDER, RECT, SPHERE};
use ddlmvs::synth::{SynthParams, SynthScene, render_scene, render_view};

fn params(seed: u64, views: usize, w: usize, h: usize, lighting: bool) -> SynthParams {
    SynthParams {
        seed,
        views,
        width: w,
        height: h,
        lighting_changes: lighting,
    }
}

#[test]
fn gpu_kernel_matches_cpu_twin() {
    let gpu = common::gpu();
    let (w, h) = (160, 120);
    let mut worst_depth = 0f32;
    let (mut n, mut id_diff, mut depth_bad, mut colour_bad, mut colour_max) = (0usize, 0usize, 0usize, 0usize, 0i32);
    for (seed, lighting) in [(11u64, false), (12, true)] {
        let desc = world::generate(seed);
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
        "GPU vs CPU over {n} pixels ({}): primitive id differs {:.4} % (tol 0.1 %), depth rel > 1e-5 {:.4} % (tol 0.1 %, worst same-surface {worst_depth:.2e}), colour > ±1 {:.4} % (tol 0.2 %, worst {colour_max})",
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
