//! The cloud picture of `fuse --preview` / `run`: points land where the camera projects
//! them, the nearest wins, and turning the camera keeps the pivot in place. CPU only.

use ddlmvs::fusion::PointCloud;
use ddlmvs::fusion::preview::{BACKGROUND, median_point, orbit, render_cloud};
use ddlmvs::io::camera::Camera;

fn camera() -> Camera {
    Camera {
        extrinsic: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
        intrinsic: [[50.0, 0.0, 20.0], [0.0, 50.0, 15.0], [0.0, 0.0, 1.0]],
        depth_min: 1.0,
        depth_max: 10.0,
    }
}

fn project(c: &Camera, p: [f32; 3]) -> (f32, f32) {
    let e = c.extrinsic;
    let x: [f32; 3] = [0, 1, 2].map(|i| e[i][0] * p[0] + e[i][1] * p[1] + e[i][2] * p[2] + e[i][3]);
    (
        c.intrinsic[0][0] * x[0] / x[2] + c.intrinsic[0][2],
        c.intrinsic[1][1] * x[1] / x[2] + c.intrinsic[1][2],
    )
}

#[test]
fn points_land_where_the_camera_projects_them_nearest_first() {
    let cloud = PointCloud {
        // (0.2, 0.1, 2) -> pixel (25, 17.5); a farther point behind it on the same ray; one behind the camera
        points: vec![[0.4, 0.2, 4.0], [0.2, 0.1, 2.0], [0.0, 0.0, -1.0]],
        colors: vec![[0, 0, 255], [255, 0, 0], [0, 255, 0]],
    };
    let (w, h) = (40, 30);
    let img = render_cloud(&cloud, &camera(), w, h);
    let at = |x: usize, y: usize| [img[3 * (y * w + x)], img[3 * (y * w + x) + 1], img[3 * (y * w + x) + 2]];
    println!("pixel (25, 17): {:?}", at(25, 17));
    assert_eq!(at(25, 17), [255, 0, 0], "the nearer point wins");
    assert_eq!(at(26, 18), [255, 0, 0], "points are 2x2 splats");
    assert_eq!(at(0, 0), BACKGROUND);
    let drawn = img.chunks(3).filter(|p| *p != BACKGROUND).count();
    assert_eq!(drawn, 4, "one splat: the far point is hidden, the one behind the camera not drawn");
}

#[test]
fn orbit_keeps_the_pivot_and_turns_the_rest() {
    let cam = camera();
    let pivot = [0.1, -0.2, 5.0];
    let same = orbit(&cam, pivot, 0.0);
    let d0 = same
        .extrinsic
        .iter()
        .flatten()
        .zip(cam.extrinsic.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(d0 < 1e-6, "yaw 0 changes the camera by {d0}");
    let turned = orbit(&cam, pivot, 30.0);
    let (a, b) = (project(&cam, pivot), project(&turned, pivot));
    println!("pivot at {a:?} before and {b:?} after a 30 degree turn");
    assert!((a.0 - b.0).abs() < 1e-3 && (a.1 - b.1).abs() < 1e-3);
    let q = [0.1, -0.2, 6.0]; // 1 m behind the pivot: a turn moves it sideways
    let (qa, qb) = (project(&cam, q), project(&turned, q));
    assert!((qa.0 - qb.0).abs() > 1.0, "another point moves in the image: {qa:?} -> {qb:?}");
    let cloud = PointCloud {
        points: vec![[0.0, 0.0, 1.0], [1.0, 5.0, 2.0], [2.0, 6.0, 3.0]],
        colors: vec![[0; 3]; 3],
    };
    assert_eq!(median_point(&cloud), [1.0, 5.0, 2.0]);
}
