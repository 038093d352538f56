//! A pinhole camera for synthetic views, shared by the tests (through
//! `common`) and the benches (through `#[path]`: a bench cannot use
//! `tests/common`).

use ddlmvs::io::camera::Camera;

/// A pinhole camera for a `w` x `h` image (focal length `w`, principal point
/// at the centre), `dx` to the side of the reference, seeing depths
/// `depth_min..depth_max`.
pub fn pinhole_camera(w: usize, h: usize, dx: f32, (depth_min, depth_max): (f32, f32)) -> Camera {
    let f = w as f32;
    Camera {
        extrinsic: [
            [1.0, 0.0, 0.0, -dx],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
        intrinsic: [[f, 0.0, w as f32 / 2.0], [0.0, f, h as f32 / 2.0], [0.0, 0.0, 1.0]],
        depth_min,
        depth_max,
    }
}

/// Rectified pinhole projections `[b, views, 4, 4]` of views side by side (baseline
/// 0.15 · view index, alternating sides), per stage (1, 2, 3) of a stage-1 size `size1`.
pub fn side_by_side(b: usize, views: usize, size1: (usize, usize)) -> Vec<Vec<f32>> {
    (1..=3)
        .map(|s| {
            let (h, w) = (size1.0 >> (s - 1), size1.1 >> (s - 1));
            let f = w as f32;
            let mut p = vec![];
            for _ in 0..b {
                for v in 0..views {
                    let tx = if v % 2 == 1 { 0.15 } else { -0.15 } * v as f32;
                    p.extend([
                        f,
                        0.0,
                        w as f32 / 2.0,
                        f * tx,
                        0.0,
                        f,
                        h as f32 / 2.0,
                        0.02 * f,
                        0.0,
                        0.0,
                        1.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        1.0,
                    ]);
                }
            }
            p
        })
        .collect()
}
