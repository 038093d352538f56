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
