#![allow(dead_code)]
//! Synthetic scenes for the fusion tests: cameras around a tilted plane, with
//! analytic depth maps plus noise.

use std::path::Path;

use ddlmvs::fusion::DepthView;
use ddlmvs::io::camera::Camera;
use ddlmvs::io::image::write_png_atomic;
use ddlmvs::io::pfm::write_pfm;

use super::common::Rng;

/// Rotation from small angles (x, then y, then z), row-major.
fn rotation(ax: f32, ay: f32, az: f32) -> [[f32; 3]; 3] {
    let (sx, cx) = ax.sin_cos();
    let (sy, cy) = ay.sin_cos();
    let (sz, cz) = az.sin_cos();
    let rx = [[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]];
    let ry = [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]];
    let rz = [[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]];
    let m = |a: [[f32; 3]; 3], b: [[f32; 3]; 3]| {
        let mut c = [[0f32; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        c
    };
    m(rz, m(ry, rx))
}

/// A camera at `centre` (world), looking roughly along +z, for a `w`x`h` image.
pub fn camera(rng: &mut Rng, i: usize, w: usize, h: usize) -> Camera {
    let r = rotation(rng.range(-0.08, 0.08), rng.range(-0.08, 0.08), rng.range(-0.1, 0.1));
    let centre = [0.08 * (i as f32 - 2.0), 0.05 * ((i % 2) as f32 - 0.5), 0.0];
    // t = -R c
    let t: [f32; 3] = [0, 1, 2].map(|a| -(0..3).map(|k| r[a][k] * centre[k]).sum::<f32>());
    let f = 1.1 * w as f32;
    Camera {
        extrinsic: [
            [r[0][0], r[0][1], r[0][2], t[0]],
            [r[1][0], r[1][1], r[1][2], t[1]],
            [r[2][0], r[2][1], r[2][2], t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ],
        intrinsic: [[f, 0.0, 0.5 * w as f32], [0.0, f, 0.5 * h as f32], [0.0, 0.0, 1.0]],
        depth_min: 0.5,
        depth_max: 2.0,
    }
}

/// Depth of the plane `z_world = 1 + 0.2 x + 0.1 y` seen by `cam` (f64), noise
/// `±noise` relative, and some zero pixels.
pub fn plane_depth(rng: &mut Rng, cam: &Camera, w: usize, h: usize, noise: f32) -> Vec<f32> {
    let k = cam.intrinsic.map(|r| r.map(f64::from));
    let e = cam.extrinsic.map(|r| r.map(f64::from));
    let n = [-0.2f64, -0.1, 1.0];
    let hh = 1.0f64;
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            // camera ray with z = 1
            let dy = (y as f64 - k[1][2]) / k[1][1];
            let dx = (x as f64 - k[0][2] - k[0][1] * dy) / k[0][0];
            let dc = [dx, dy, 1.0];
            // X_w = R^T (dc d - t);  n . X_w = hh
            let rt = |v: [f64; 3]| [0, 1, 2].map(|a| (0..3).map(|b| e[b][a] * v[b]).sum::<f64>());
            let nd: f64 = (0..3).map(|a| n[a] * rt(dc)[a]).sum();
            let nt: f64 = (0..3).map(|a| n[a] * rt([e[0][3], e[1][3], e[2][3]])[a]).sum();
            let d = (hh + nt) / nd;
            let jitter = 1.0 + rng.range(-noise, noise);
            out.push(if rng.next_f32() < 0.03 { 0.0 } else { (d as f32) * jitter });
        }
    }
    out
}

/// `n` synthetic views; view `i` is `sizes[i]` (w, h).
pub fn views(seed: u64, sizes: &[(usize, usize)], noise: f32) -> Vec<DepthView> {
    let mut rng = Rng::new(seed);
    sizes
        .iter()
        .enumerate()
        .map(|(i, &(w, h))| {
            let camera = camera(&mut rng, i, w, h);
            let depth = plane_depth(&mut rng, &camera, w, h, noise);
            let confidence = rng.vec(w * h, 0.0, 1.0);
            let colors = (0..3 * w * h).map(|_| (rng.next_f32() * 256.0) as u8).collect();
            DepthView {
                name: format!("synthetic view {i}"),
                camera,
                width: w,
                height: h,
                depth,
                confidence,
                colors,
            }
        })
        .collect()
}

pub fn cam_text(c: &Camera) -> String {
    let mut s = String::from("extrinsic\n");
    for r in &c.extrinsic {
        s += &format!("{} {} {} {}\n", r[0], r[1], r[2], r[3]);
    }
    s += "\nintrinsic\n";
    for r in &c.intrinsic {
        s += &format!("{} {} {}\n", r[0], r[1], r[2]);
    }
    s += &format!("\n{} {}\n", c.depth_min, c.depth_max);
    s
}

/// Writes an MVSNet scene (images, cams, pair.txt: every view against all others)
/// and a PatchmatchNet depth folder `root/out` for the views.
pub fn write_scene(root: &Path, views: &[DepthView]) {
    for sub in ["images", "cams", "out/depth_est", "out/confidence"] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
    }
    let n = views.len();
    let mut pair = format!("{n}\n");
    for (i, v) in views.iter().enumerate() {
        let name = format!("{i:08}");
        write_png_atomic(&root.join("images").join(format!("{name}.png")), v.width, v.height, &v.colors).unwrap();
        // the camera text round-trips through f32 parsing
        std::fs::write(root.join("cams").join(format!("{name}_cam.txt")), cam_text(&v.camera)).unwrap();
        write_pfm(&root.join("out/depth_est").join(format!("{name}.pfm")), v.width, v.height, &v.depth).unwrap();
        write_pfm(
            &root.join("out/confidence").join(format!("{name}.pfm")),
            v.width,
            v.height,
            &v.confidence,
        )
        .unwrap();
        let srcs: Vec<usize> = (0..n).filter(|&j| j != i).collect();
        pair += &format!("{i}\n{}", srcs.len());
        for j in srcs {
            pair += &format!(" {j} 1.0");
        }
        pair += "\n";
    }
    std::fs::write(root.join("pair.txt"), pair).unwrap();
}
