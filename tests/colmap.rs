//! COLMAP workspaces in and out. The temple scene (MVSNet layout) is written as a COLMAP
//! model (binary and text; points from the reference depth maps projected to 3-D and
//! subsampled, observed by every view whose own reference depth agrees), then read back:
//! cameras, derived depth ranges and pairs beside the scene's, `infer` on it against the
//! MVSNet layout, `import-colmap`, the dense output (`--format colmap`), the array format,
//! refusals of bad workspaces, and a seeded mutation fuzz of the binary and text readers.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::{Rng, fixture, share_within};
use ddlmvs::io::colmap::array::{encode_array, parse_array, read_array};
use ddlmvs::io::colmap::dense::{normals_from_depth, write_dense_workspace};
use ddlmvs::io::colmap::model::{ColmapCamera, ColmapImage, ColmapModel, ColmapPoint, Point2D};
use ddlmvs::io::colmap::views::{quaternion_to_rotation, rotation_to_quaternion};
use ddlmvs::io::colmap::{ModelFormat, binary, read_model, text, write_model};
use ddlmvs::io::pfm::read_pfm;
use ddlmvs::io::scene::Scene;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddlmvs-colmap-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn ddlmvs(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_ddlmvs")).args(args).output().expect("run ddlmvs");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout);
    assert!(!stderr.contains("panicked"), "ddlmvs panicked: {stderr}");
    (out.status.success(), stderr)
}

fn s(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// COLMAP name of temple view `id`.
fn colmap_name(id: u32) -> String {
    format!("IMG_{id:04}.png")
}

struct DepthMap {
    w: usize,
    h: usize,
    depth: Vec<f32>,
    confidence: Vec<f32>,
}

fn f64m(c: &ddlmvs::io::camera::Camera) -> ([[f64; 3]; 3], [[f64; 3]; 3], [f64; 3]) {
    let k = c.intrinsic.map(|r| r.map(|v| v as f64));
    let e = c.extrinsic.map(|r| r.map(|v| v as f64));
    let r = [0, 1, 2].map(|i| [e[i][0], e[i][1], e[i][2]]);
    (k, r, [e[0][3], e[1][3], e[2][3]])
}

/// The temple scene as a COLMAP model: PINHOLE cameras, image id = view id + 1, and points
/// sampled every `stride` pixels (confidence > 0.5) of each reference depth map, observed by
/// the view itself and by every other view where the point lands within 1 % of that view's
/// own reference depth.
fn temple_model(scene: &Scene, refdir: &Path, stride: usize, views: &[u32]) -> ColmapModel {
    let maps: BTreeMap<u32, DepthMap> = views
        .iter()
        .map(|&id| {
            let (w, h, depth) = read_pfm(&refdir.join(format!("depth_est/{id:08}.pfm"))).unwrap();
            let (_, _, confidence) = read_pfm(&refdir.join(format!("confidence/{id:08}.pfm"))).unwrap();
            (id, DepthMap { w, h, depth, confidence })
        })
        .collect();
    let mut model = ColmapModel::default();
    for &id in views {
        let v = scene.view(id).unwrap();
        let (k, r, t) = f64m(&v.camera);
        let m = &maps[&id];
        model.cameras.insert(
            id + 1,
            ColmapCamera {
                id: id + 1,
                model_id: 1,
                width: m.w as u64,
                height: m.h as u64,
                params: vec![k[0][0], k[1][1], k[0][2], k[1][2]],
            },
        );
        model.images.insert(
            id + 1,
            ColmapImage {
                id: id + 1,
                qvec: rotation_to_quaternion(&r),
                tvec: t,
                camera_id: id + 1,
                name: colmap_name(id),
                points2d: vec![],
            },
        );
    }
    let mut next = 1u64;
    for &id in views {
        let m = &maps[&id];
        let (k, r, t) = f64m(&scene.view(id).unwrap().camera);
        for y in (stride / 2..m.h).step_by(stride) {
            for x in (stride / 2..m.w).step_by(stride) {
                let (d, c) = (m.depth[y * m.w + x] as f64, m.confidence[y * m.w + x]);
                if !(d > 0.0 && c > 0.5) {
                    continue;
                }
                let cam = [d * (x as f64 - k[0][2]) / k[0][0], d * (y as f64 - k[1][2]) / k[1][1], d];
                let q = [cam[0] - t[0], cam[1] - t[1], cam[2] - t[2]];
                let world = [0, 1, 2].map(|j| r[0][j] * q[0] + r[1][j] * q[1] + r[2][j] * q[2]);
                let mut obs = vec![(id, [x as f64, y as f64])];
                for &o in views.iter().filter(|&&o| o != id) {
                    let (ko, ro, to) = f64m(&scene.view(o).unwrap().camera);
                    let pc = [0, 1, 2].map(|i| ro[i][0] * world[0] + ro[i][1] * world[1] + ro[i][2] * world[2] + to[i]);
                    if pc[2] <= 0.0 {
                        continue;
                    }
                    let (u, vv) = (ko[0][0] * pc[0] / pc[2] + ko[0][2], ko[1][1] * pc[1] / pc[2] + ko[1][2]);
                    let mo = &maps[&o];
                    let (ui, vi) = (u.round(), vv.round());
                    if ui < 0.0 || vi < 0.0 || ui >= mo.w as f64 || vi >= mo.h as f64 {
                        continue;
                    }
                    let dm = mo.depth[vi as usize * mo.w + ui as usize] as f64;
                    if dm > 0.0 && ((pc[2] - dm) / dm).abs() < 0.01 {
                        obs.push((o, [u, vv]));
                    }
                }
                if obs.len() < 2 {
                    continue;
                }
                let mut track = Vec::new();
                for (o, xy) in obs {
                    let img = model.images.get_mut(&(o + 1)).unwrap();
                    track.push((o + 1, img.points2d.len() as u32));
                    img.points2d.push(Point2D {
                        xy,
                        point3d_id: Some(next),
                    });
                }
                model.points.insert(
                    next,
                    ColmapPoint {
                        id: next,
                        xyz: world,
                        color: [200, 180, 160],
                        error: 0.5,
                        track,
                    },
                );
                next += 1;
            }
        }
    }
    model
}

/// COLMAP 4.x's extra files for `model`: one rig per camera, one frame per image.
fn write_rigs_frames(model: &ColmapModel, dir: &Path, format: ModelFormat) {
    match format {
        ModelFormat::Binary => {
            let mut rigs = (model.cameras.len() as u64).to_le_bytes().to_vec();
            for c in model.cameras.values() {
                rigs.extend(c.id.to_le_bytes());
                rigs.extend(1u32.to_le_bytes());
                rigs.extend(1i32.to_le_bytes()); // SensorType::CAMERA
                rigs.extend(c.id.to_le_bytes());
            }
            let mut frames = (model.images.len() as u64).to_le_bytes().to_vec();
            for i in model.images.values() {
                frames.extend(i.id.to_le_bytes());
                frames.extend(i.camera_id.to_le_bytes());
                for v in i.qvec.iter().chain(&i.tvec) {
                    frames.extend(v.to_le_bytes());
                }
                frames.extend(1u32.to_le_bytes());
                frames.extend(1i32.to_le_bytes());
                frames.extend(i.camera_id.to_le_bytes());
                frames.extend((i.id as u64).to_le_bytes());
            }
            std::fs::write(dir.join("rigs.bin"), rigs).unwrap();
            std::fs::write(dir.join("frames.bin"), frames).unwrap();
        }
        ModelFormat::Text => {
            let rigs: String = model.cameras.values().map(|c| format!("{} 1 CAMERA {}\n", c.id, c.id)).collect();
            let frames: String = model
                .images
                .values()
                .map(|i| {
                    format!(
                        "{} {} {} {} {} {} {} {} {} 1 CAMERA {} {}\n",
                        i.id, i.camera_id, i.qvec[0], i.qvec[1], i.qvec[2], i.qvec[3], i.tvec[0], i.tvec[1], i.tvec[2], i.camera_id, i.id
                    )
                })
                .collect();
            std::fs::write(dir.join("rigs.txt"), format!("# Rig calib list\n{rigs}")).unwrap();
            std::fs::write(dir.join("frames.txt"), format!("# Frame list\n{frames}")).unwrap();
        }
    }
}

/// A COLMAP workspace of `model` in `root`: images linked from the temple scene under their
/// COLMAP names, the model in `model_dir` (relative to root) in `format`, with 4.x files.
fn write_workspace(root: &Path, temple: &Path, model: &ColmapModel, model_dir: &str, format: ModelFormat) {
    std::fs::create_dir_all(root.join("images")).unwrap();
    for img in model.images.values() {
        let src = temple.join(format!("images/{:08}.png", img.id - 1));
        let dst = root.join("images").join(&img.name);
        if !dst.exists() {
            std::fs::copy(src, dst).unwrap();
        }
    }
    let dir = root.join(model_dir);
    write_model(model, &dir, format).unwrap();
    write_rigs_frames(model, &dir, format);
}

struct Temple {
    temple: PathBuf,
    refdir: PathBuf,
    scene: Scene,
}

fn temple() -> Option<Temple> {
    let (temple, refdir) = (fixture("data/temple")?, fixture("reference/fusion/temple")?);
    let scene = Scene::open(&temple).unwrap();
    Some(Temple { temple, refdir, scene })
}

fn all_views() -> Vec<u32> {
    (0..16).collect()
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn binary_and_text_models_round_trip_and_agree() {
    let Some(t) = temple() else { return };
    let model = temple_model(&t.scene, &t.refdir, 24, &all_views());
    let obs: usize = model.images.values().map(|i| i.points2d.len()).sum();
    let dir = tmp("roundtrip");
    for format in [ModelFormat::Binary, ModelFormat::Text] {
        let loc = write_model(&model, &dir.join(format.ext()), format).unwrap();
        let back = read_model(&loc).unwrap();
        println!(
            "{:?}: {} cameras, {} images, {} points, {obs} observations read back identical",
            format,
            back.cameras.len(),
            back.images.len(),
            back.points.len()
        );
        assert_eq!(
            back, model,
            "{format:?} model must read back exactly (shortest round-trip numbers in text)"
        );
    }
    // quaternion <-> rotation: orthonormal round trip
    let mut worst = 0f64;
    for v in &t.scene.views {
        let (_, r, _) = f64m(&v.camera);
        let back = quaternion_to_rotation(rotation_to_quaternion(&r)).unwrap();
        worst = worst.max((0..9).map(|i| (back[i / 3][i % 3] - r[i / 3][i % 3]).abs()).fold(0.0, f64::max));
    }
    println!(
        "rotation -> quaternion -> rotation: max |diff| {worst:.2e} over 16 cam.txt rotations (tolerance 1e-6, cam.txt has 10 decimals)"
    );
    assert!(worst < 1e-6);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn workspace_gives_the_scene_cameras_ranges_and_pairs() {
    let Some(t) = temple() else { return };
    let model = temple_model(&t.scene, &t.refdir, 16, &all_views());
    let dir = tmp("derive");
    // binary in sparse/, text in sparse/0/: both layouts and formats, 4.x files alongside
    write_workspace(&dir.join("bin"), &t.temple, &model, "sparse", ModelFormat::Binary);
    write_workspace(&dir.join("txt"), &t.temple, &model, "sparse/0", ModelFormat::Text);
    std::fs::copy(t.temple.join("images/00000000.png"), dir.join("bin/images/not_registered.png")).unwrap();
    let a = Scene::open(&dir.join("bin")).unwrap();
    let b = Scene::open(&dir.join("txt")).unwrap();
    assert_eq!((a.views.len(), b.views.len()), (16, 16));
    for (va, vb) in a.views.iter().zip(&b.views) {
        assert_eq!(
            (va.id, &va.name, va.camera),
            (vb.id, &vb.name, vb.camera),
            "binary and text models must give the same scene"
        );
    }
    assert_eq!(a.pairs, b.pairs);
    println!("notes: {:?}", a.notes);
    assert!(
        a.notes.len() == 1 && a.notes[0].contains("not_registered.png"),
        "an unregistered image is skipped with a note"
    );
    assert!(b.notes.is_empty());

    println!("view  name      depth range: derived (cam.txt)         sources: derived | pair.txt");
    let mut worst_e = 0f32;
    for v in &a.views {
        let m = t.scene.view(v.id - 1).unwrap();
        assert_eq!(v.name, format!("IMG_{:04}", v.id - 1), "outputs are named after the image stem");
        assert_eq!(v.camera.intrinsic, m.camera.intrinsic, "K must be the cam.txt K exactly");
        for i in 0..4 {
            for j in 0..4 {
                worst_e = worst_e.max((v.camera.extrinsic[i][j] - m.camera.extrinsic[i][j]).abs());
            }
        }
        let derived: Vec<u32> = a.sources_of(v.id).unwrap().iter().map(|s| s - 1).collect();
        let listed = t.scene.sources_of(v.id - 1).unwrap();
        println!(
            "{:>4}  {}  {:.4}..{:.4} ({:.4}..{:.4})   {:?} | {:?}",
            v.id - 1,
            v.name,
            v.camera.depth_min,
            v.camera.depth_max,
            m.camera.depth_min,
            m.camera.depth_max,
            &derived[..4.min(derived.len())],
            &listed[..4]
        );
        // The derived range holds the view's own reference depths (it sees its own points).
        let (_, _, d) = read_pfm(&t.refdir.join(format!("depth_est/{:08}.pfm", v.id - 1))).unwrap();
        let mut ds: Vec<f32> = d.into_iter().filter(|x| *x > 0.0).collect();
        ds.sort_by(f32::total_cmp);
        let (p5, p95) = (ds[ds.len() / 20], ds[ds.len() * 19 / 20]);
        assert!(
            v.camera.depth_min < p5 && v.camera.depth_max > p95,
            "view {}: derived range must hold the 5-95 % depths {p5}..{p95}",
            v.id
        );
        // The scene ranks by the angle at the box centre alone, the workspace by angles at
        // shared points: the best two derived sources are among the scene's best three.
        assert!(
            derived[..2].iter().all(|s| listed[..3].contains(s)),
            "view {}: best two sources {:?} vs {:?}",
            v.id - 1,
            &derived[..2],
            &listed[..3]
        );
    }
    println!("extrinsics vs cam.txt: max |diff| {worst_e:.2e} (tolerance 1e-6: quaternion round trip in f64, then f32)");
    assert!(worst_e <= 1e-6);

    // import-colmap writes the same cameras and pairs in the MVSNet layout
    let imported = dir.join("imported");
    let (ok, out) = ddlmvs(&["import-colmap", &s(&dir.join("bin")), &s(&imported)]);
    println!("import-colmap: {}", out.trim());
    assert!(ok && out.contains("not_registered.png"));
    let c = Scene::open(&imported).unwrap();
    for (va, vc) in a.views.iter().zip(&c.views) {
        assert_eq!(vc.id, va.id - 1);
        assert_eq!(vc.camera, va.camera, "imported cam.txt must read back as the same f32 camera");
        let s_a: Vec<u32> = a.sources_of(va.id).unwrap().iter().map(|x| x - 1).collect();
        assert_eq!(c.sources_of(vc.id).unwrap(), &s_a[..]);
    }
    println!("import-colmap: 16 cams bit-identical to the workspace's, pair.txt = derived pairs");
    let _ = std::fs::remove_dir_all(&dir);
}

fn expect_err(root: &Path, must: &[&str]) -> String {
    let e = Scene::open(root).expect_err("must be refused").to_string();
    println!("refused: {e}");
    for m in must {
        assert!(e.contains(m), "error should mention `{m}`: {e}");
    }
    e
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn bad_workspaces_are_refused_naming_the_file() {
    let Some(t) = temple() else { return };
    let views = [0u32, 1, 9];
    let model = temple_model(&t.scene, &t.refdir, 32, &views);
    let dir = tmp("refuse");
    let ws = dir.join("ws");
    write_workspace(&ws, &t.temple, &model, "sparse", ModelFormat::Binary);
    assert!(Scene::open(&ws).is_ok());

    // a camera with lens distortion
    let mut m = model.clone();
    let c = m.cameras.get_mut(&2).unwrap();
    c.model_id = 2; // SIMPLE_RADIAL: f cx cy k
    c.params = vec![c.params[0], c.params[2], c.params[3], 0.01];
    write_model(&m, &ws.join("sparse"), ModelFormat::Binary).unwrap();
    expect_err(&ws, &["cameras.bin", "SIMPLE_RADIAL", "image_undistorter"]);
    write_model(&m, &ws.join("sparse"), ModelFormat::Text).unwrap();
    std::fs::remove_file(ws.join("sparse/cameras.bin")).unwrap();
    std::fs::remove_file(ws.join("sparse/images.bin")).unwrap();
    std::fs::remove_file(ws.join("sparse/points3D.bin")).unwrap();
    expect_err(&ws, &["cameras.txt", "image_undistorter"]);
    for f in ["cameras", "images", "points3D"] {
        std::fs::remove_file(ws.join(format!("sparse/{f}.txt"))).unwrap();
    }
    write_model(&model, &ws.join("sparse"), ModelFormat::Binary).unwrap();

    // an image missing from images/
    std::fs::rename(ws.join("images/IMG_0001.png"), dir.join("moved.png")).unwrap();
    expect_err(&ws, &["IMG_0001.png", "missing"]);
    std::fs::rename(dir.join("moved.png"), ws.join("images/IMG_0001.png")).unwrap();

    // a view that sees no 3-D point
    let mut m = model.clone();
    for p in m.images.get_mut(&10).unwrap().points2d.iter_mut() {
        p.point3d_id = None;
    }
    write_model(&m, &ws.join("sparse"), ModelFormat::Binary).unwrap();
    expect_err(&ws, &["points3D.bin", "image 10", "point_triangulator"]);
    // a view whose points are not in points3D
    let mut m = model.clone();
    let first = *m.points.keys().next().unwrap();
    m.points.remove(&first);
    write_model(&m, &ws.join("sparse"), ModelFormat::Binary).unwrap();
    expect_err(&ws, &["points3D.bin", &format!("point {first}")]);
    write_model(&model, &ws.join("sparse"), ModelFormat::Binary).unwrap();

    // corrupt binary files: truncated, wrong counts, trailing bytes
    for f in ["cameras", "images", "points3D"] {
        let p = ws.join(format!("sparse/{f}.bin"));
        let good = std::fs::read(&p).unwrap();
        let cases: Vec<(&str, Vec<u8>)> = vec![
            ("truncated", good[..good.len() * 2 / 3].to_vec()),
            ("count + 1", {
                let mut b = good.clone();
                let n = u64::from_le_bytes(b[..8].try_into().unwrap());
                b[..8].copy_from_slice(&(n + 1).to_le_bytes());
                b
            }),
            ("count - 1", {
                let mut b = good.clone();
                let n = u64::from_le_bytes(b[..8].try_into().unwrap());
                b[..8].copy_from_slice(&(n - 1).to_le_bytes());
                b
            }),
            ("count 2^60", {
                let mut b = good.clone();
                b[..8].copy_from_slice(&(1u64 << 60).to_le_bytes());
                b
            }),
            ("empty", vec![]),
        ];
        for (what, bytes) in cases {
            std::fs::write(&p, &bytes).unwrap();
            print!("{f}.bin {what}: ");
            expect_err(&ws, &[&format!("{f}.bin")]);
        }
        std::fs::write(&p, &good).unwrap();
    }
    // corrupt text files
    write_model(&model, &ws.join("sparse/0"), ModelFormat::Text).unwrap();
    for f in ["cameras", "images", "points3D"] {
        std::fs::remove_file(ws.join(format!("sparse/{f}.bin"))).unwrap();
    }
    assert!(Scene::open(&ws).is_ok(), "the text model in sparse/0 is found");
    let p = ws.join("sparse/0/images.txt");
    let good = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, good.replacen(" 1 IMG_0000.png", " 1 ../IMG_0000.png", 1)).unwrap();
    expect_err(&ws, &["images.txt", "plain relative path"]);
    std::fs::write(&p, good.replacen("IMG_0001.png\n", "IMG_0001.png\n1.5 2.5\n", 1)).unwrap();
    expect_err(&ws, &["images.txt:", "multiple of 3"]);
    std::fs::write(&p, &good).unwrap();
    let p = ws.join("sparse/0/cameras.txt");
    let good = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, good.replace(" PINHOLE ", " OPENCV ")).unwrap();
    expect_err(&ws, &["cameras.txt:", "OPENCV model has 8 parameters"]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// One random mutation of `b`: flip bytes, truncate, insert, delete, duplicate a slice, or
/// overwrite 8 bytes with a random (often huge) count.
fn mutate(rng: &mut Rng, b: &[u8]) -> Vec<u8> {
    let mut v = b.to_vec();
    let r = |rng: &mut Rng, n: usize| ((rng.next_f32() as f64) * n as f64) as usize % n.max(1);
    for _ in 0..1 + r(rng, 3) {
        let n = v.len().max(1);
        match r(rng, 6) {
            0 => {
                for _ in 0..1 + r(rng, 8) {
                    let i = r(rng, n);
                    if i < v.len() {
                        v[i] = (rng.next_f32() * 256.0) as u8;
                    }
                }
            }
            1 => v.truncate(r(rng, n)),
            2 => {
                let i = r(rng, n);
                let extra: Vec<u8> = (0..1 + r(rng, 16)).map(|_| (rng.next_f32() * 256.0) as u8).collect();
                v.splice(i.min(v.len())..i.min(v.len()), extra);
            }
            3 => {
                let i = r(rng, n).min(v.len());
                let j = (i + 1 + r(rng, 32)).min(v.len());
                v.drain(i..j);
            }
            4 => {
                let i = r(rng, n).min(v.len());
                let j = (i + 1 + r(rng, 64)).min(v.len());
                let dup = v[i..j].to_vec();
                v.splice(i..i, dup);
            }
            _ => {
                let i = r(rng, n);
                let val: u64 = match r(rng, 3) {
                    0 => u64::MAX - r(rng, 4) as u64,
                    1 => 1u64 << (20 + r(rng, 40)),
                    _ => r(rng, 1000) as u64,
                };
                for (k, byte) in val.to_le_bytes().iter().enumerate() {
                    if i + k < v.len() {
                        v[i + k] = *byte;
                    }
                }
            }
        }
    }
    v
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn fuzzed_model_files_never_panic() {
    let Some(t) = temple() else { return };
    let model = temple_model(&t.scene, &t.refdir, 80, &[0, 1, 9]);
    let bins = [
        binary::encode_cameras(&model),
        binary::encode_images(&model),
        binary::encode_points(&model),
    ];
    let texts = [
        text::format_cameras(&model),
        text::format_images(&model),
        text::format_points(&model),
    ];
    println!(
        "fuzz seeds: binary {} / {} / {} bytes, text {} / {} / {} bytes",
        bins[0].len(),
        bins[1].len(),
        bins[2].len(),
        texts[0].len(),
        texts[1].len(),
        texts[2].len()
    );
    let p = Path::new("fuzz.bin");
    let mut rng = Rng::new(20240611);
    let (mut cases, mut ok, mut panics) = (0usize, 0usize, 0usize);
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    for round in 0..1200 {
        for k in 0..3 {
            let b = mutate(&mut rng, &bins[k]);
            let tx = mutate(&mut rng, texts[k].as_bytes());
            let tx = String::from_utf8_lossy(&tx).into_owned();
            let res = std::panic::catch_unwind(|| match k {
                0 => (binary::parse_cameras(&b, p).is_ok(), text::parse_cameras(&tx, p).is_ok()),
                1 => (binary::parse_images(&b, p).is_ok(), text::parse_images(&tx, p).is_ok()),
                _ => (binary::parse_points(&b, p).is_ok(), text::parse_points(&tx, p).is_ok()),
            });
            cases += 2;
            match res {
                Ok((a, b)) => ok += a as usize + b as usize,
                Err(_) => {
                    panics += 1;
                    eprintln!("panic in round {round}, file {k}");
                }
            }
        }
    }
    std::panic::set_hook(hook);
    println!(
        "fuzz: {cases} mutated files parsed, {ok} accepted, {} refused, {panics} panics (tolerance 0)",
        cases - ok - 2 * panics
    );
    assert_eq!(panics, 0);
    assert!(cases >= 6000);
}

#[test]
fn array_format_matches_a_hand_made_file() {
    // 3 wide, 2 high, 2 channels: channel 0 rows (1 2 3) (4 5 6), channel 1 rows (-1 -2 -3) (-4 -5 -6)
    let vals = [1f32, 2., 3., 4., 5., 6., -1., -2., -3., -4., -5., -6.];
    let mut bytes = b"3&2&2&".to_vec();
    for v in vals {
        bytes.extend(v.to_le_bytes());
    }
    let p = Path::new("hand.bin");
    let a = parse_array(&bytes, p).unwrap();
    assert_eq!((a.width, a.height, a.channels), (3, 2, 2));
    assert_eq!(
        (a.get(0, 2, 0), a.get(1, 0, 0), a.get(1, 2, 1)),
        (3.0, 4.0, -6.0),
        "(row, col, channel) at channel*W*H + row*W + col"
    );
    assert_eq!(
        encode_array(3, 2, 2, &vals).unwrap(),
        bytes,
        "writer must produce the hand-made bytes"
    );
    let dir = tmp("array");
    ddlmvs::io::colmap::array::write_array(&dir.join("a.bin"), 3, 2, 2, &vals).unwrap();
    assert_eq!(read_array(&dir.join("a.bin")).unwrap(), a);
    for (what, bad) in [
        ("short data", bytes[..bytes.len() - 1].to_vec()),
        ("long data", [bytes.clone(), vec![0]].concat()),
        ("no header", vals.iter().flat_map(|v| v.to_le_bytes()).collect()),
        ("zero width", [b"0&2&2&".to_vec(), bytes[6..].to_vec()].concat()),
        ("huge dims", b"99999999999&99999999999&9&".to_vec()),
    ] {
        let e = parse_array(&bad, p).expect_err(what).to_string();
        println!("{what}: {e}");
        assert!(e.contains("hand.bin"));
    }
    println!("array format: header `3&2&2&` + 12 planar little-endian f32, read and written byte for byte");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn normals_of_a_plane_are_exact_and_face_the_camera() {
    // plane n·X = c with n = (0.3, -0.2, -1)/|.|, seen through K; depth from the ray-plane hit
    let k = [[200.0f32, 0.0, 40.0], [0.0, 210.0, 30.0], [0.0, 0.0, 1.0]];
    let (w, h) = (80usize, 60usize);
    let n = [0.3f64, -0.2, -1.0];
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    let n = n.map(|v| v / len);
    let c = -2.0 * n[2].abs();
    let mut depth = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let ray = [(x as f64 - 40.0) / 200.0, (y as f64 - 30.0) / 210.0, 1.0];
            let t = c / (n[0] * ray[0] + n[1] * ray[1] + n[2] * ray[2]);
            depth[y * w + x] = t as f32;
        }
    }
    depth[5 * w + 7] = 0.0; // an invalid pixel
    let normals = normals_from_depth(&depth, w, h, &k);
    let mut worst = 0f64;
    for (i, nn) in normals.iter().enumerate() {
        if i == 5 * w + 7 {
            assert_eq!(*nn, [0.0; 3], "invalid depth gives a zero normal");
            continue;
        }
        let d: f64 = (0..3).map(|a| nn[a] as f64 * n[a]).sum();
        worst = worst.max(1.0 - d);
    }
    println!("plane normals: max 1 - cos(angle to the true normal) {worst:.2e} (tolerance 1e-5), all facing the camera");
    assert!(worst < 1e-5);
    // normals at masked pixels only are the same values
    let mask: Vec<u8> = (0..w * h).map(|i| (i % 7 == 0) as u8 * 255).collect();
    let some = ddlmvs::io::colmap::dense::normals_at(&depth, w, h, &k, &mask);
    let want: Vec<[f32; 3]> = normals.iter().zip(&mask).filter(|(_, m)| **m != 0).map(|(n, _)| *n).collect();
    assert_eq!(some, want);
    // a depth step: the tangent takes the neighbour on the same side, so the normal stays the plane's
    let mut step = vec![1.0f32; w * h];
    for v in step.iter_mut().skip(w * h / 2) {
        *v = 2.0;
    }
    let n_step = normals_from_depth(&step, w, h, &k);
    let edge = n_step[(h / 2) * w + 10];
    println!("fronto-parallel step: normal at the edge row {edge:?}");
    assert!(edge[2] < -0.9999, "no normal across a depth edge");
}

/// Infers views with `engine` and returns the depth map of reference `r`.
fn infer_one(engine: &ddlmvs::engine::Engine, scene: &Scene, r: u32, srcs: &[u32], out: &Path) -> (usize, usize, Vec<f32>) {
    let plan = vec![(r, srcs.to_vec())];
    let summary = ddlmvs::cli::infer::run_plan(engine, scene, &plan, Some(320), out, false).unwrap();
    println!("  {summary}");
    read_pfm(&out.join(format!("depth_est/{}.pfm", scene.view(r).unwrap().name))).unwrap()
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn infer_on_a_workspace_matches_the_mvsnet_layout_and_writes_colmap_dense() {
    let Some(t) = temple() else { return };
    let Some(weights) = fixture("weights/patchmatchnet/params_000007.ckpt") else {
        return;
    };
    let model = temple_model(&t.scene, &t.refdir, 16, &all_views());
    let dir = tmp("infer");
    let ws = dir.join("ws");
    write_workspace(&ws, &t.temple, &model, "sparse", ModelFormat::Binary);
    let scene = Scene::open(&ws).unwrap();
    let (r, srcs) = (1u32, scene.sources_of(1).unwrap()[..4].to_vec());
    let mvs_srcs: Vec<u32> = srcs.iter().map(|x| x - 1).collect();
    println!("reference IMG_0000 (COLMAP id 1, MVSNet view 0), sources {mvs_srcs:?} (MVSNet ids)");

    // The CLI on the workspace, with the COLMAP dense output.
    let out = dir.join("out");
    let (ok, log) = ddlmvs(&[
        "infer",
        &s(&ws),
        "--weights",
        &s(&weights),
        "--out",
        &s(&out),
        "--views",
        "1",
        "--max-dim",
        "320",
        "--format",
        "colmap",
    ]);
    println!(
        "ddlmvs infer --format colmap: {}",
        log.lines().filter(|l| !l.contains("XDG")).collect::<Vec<_>>().join(" | ")
    );
    assert!(ok);
    let (w, h, colmap_depth) = read_pfm(&out.join("depth_est/IMG_0000.pfm")).unwrap();
    assert_eq!((w, h), (320, 240));

    let engine = ddlmvs::engine::Engine::with_gpu(
        common::gpu(),
        &ddlmvs::model::Weights::load(&weights).unwrap(),
        ddlmvs::engine::EngineConfig::default(),
    )
    .unwrap();
    // The MVSNet layout with its own depth range (cam.txt), same sources.
    let (_, _, mvs_depth) = infer_one(&engine, &t.scene, 0, &mvs_srcs, &dir.join("mvs"));
    // The workspace with cam.txt's depth ranges substituted for the derived ones.
    let mut same_range = scene.clone();
    for v in same_range.views.iter_mut() {
        let m = t.scene.view(v.id - 1).unwrap().camera;
        (v.camera.depth_min, v.camera.depth_max) = (m.depth_min, m.depth_max);
    }
    let (_, _, sub_depth) = infer_one(&engine, &same_range, r, &srcs, &dir.join("sub"));

    let cam = t.scene.view(0).unwrap().camera;
    let range = cam.depth_max - cam.depth_min;
    let derived = scene.view(1).unwrap().camera;
    let sub_01 = share_within(&sub_depth, &mvs_depth, 1e-3 * range);
    println!(
        "same depth range (cam.txt {:.4}..{:.4}): workspace vs MVSNet layout {:.3} % of pixels within 0.1 % of the range (tolerance >= 99.5 %)",
        cam.depth_min,
        cam.depth_max,
        100.0 * sub_01
    );
    assert!(
        sub_01 >= 0.995,
        "with the same depth range the workspace must give the MVSNet layout's depth map"
    );
    // With the derived (wider) range the maps differ where PatchMatch settles differently;
    // both must be as accurate against the full-size reference depth map (confident pixels).
    let d_1 = share_within(&colmap_depth, &mvs_depth, 1e-2 * range);
    let (_, _, full) = read_pfm(&t.refdir.join("depth_est/00000000.pfm")).unwrap();
    let (_, _, fconf) = read_pfm(&t.refdir.join("confidence/00000000.pfm")).unwrap();
    let px: Vec<(usize, f32)> = (0..w * h)
        .map(|i| (i, 2 * (i / w) * 640 + 2 * (i % w)))
        .filter(|(_, j)| fconf[*j] > 0.5)
        .map(|(i, j)| (i, full[j]))
        .collect();
    let err = |d: &[f32]| {
        let mut e: Vec<f32> = px.iter().map(|(i, t)| (d[*i] - t).abs() / t).collect();
        e.sort_by(f32::total_cmp);
        (e[e.len() / 2], e[e.len() * 9 / 10])
    };
    let ((m_ws, p_ws), (m_mvs, p_mvs)) = (err(&colmap_depth), err(&mvs_depth));
    println!(
        "derived depth range {:.4}..{:.4}: {:.1} % of pixels within 1 % of the cam.txt range of the MVSNet layout's map; \
         against the full-size reference ({} confident pixels) median / p90 relative error {:.3} % / {:.2} % (MVSNet layout {:.3} % / {:.2} %; \
         tolerance: median <= 1.25 x + 0.1 %, p90 <= 1.5 x + 1 %)",
        derived.depth_min,
        derived.depth_max,
        100.0 * d_1,
        px.len(),
        100.0 * m_ws,
        100.0 * p_ws,
        100.0 * m_mvs,
        100.0 * p_mvs
    );
    assert!(
        m_ws <= 1.25 * m_mvs + 1e-3 && p_ws <= 1.5 * p_mvs + 1e-2,
        "the derived range must not cost accuracy"
    );

    // The dense workspace: maps equal the PFM, normals unit and facing the camera, cfg files.
    let photo = read_array(&out.join("stereo/depth_maps/IMG_0000.png.photometric.bin")).unwrap();
    let geo = read_array(&out.join("stereo/depth_maps/IMG_0000.png.geometric.bin")).unwrap();
    let (_, _, conf) = read_pfm(&out.join("confidence/IMG_0000.pfm")).unwrap();
    assert_eq!((photo.width, photo.height, photo.channels), (320, 240, 1));
    assert_eq!(photo.data, colmap_depth);
    let masked = geo.data.iter().zip(&conf).all(|(g, c)| if *c > 0.5 { *g > 0.0 } else { *g == 0.0 });
    assert!(masked, "geometric depth = depth where confidence > 0.5, else 0");
    let normals = read_array(&out.join("stereo/normal_maps/IMG_0000.png.geometric.bin")).unwrap();
    assert_eq!(normals.channels, 3);
    let k = ddlmvs::io::scene::scale_camera(&derived, 640, 480, w, h).intrinsic;
    let (mut unit, mut valid) = (0usize, 0usize);
    for i in 0..w * h {
        let n = [normals.data[i], normals.data[w * h + i], normals.data[2 * w * h + i]];
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        let ray = [((i % w) as f32 - k[0][2]) / k[0][0], ((i / w) as f32 - k[1][2]) / k[1][1], 1.0];
        if l > 0.0 {
            valid += 1;
            let ok = (l - 1.0).abs() < 1e-5 && n[0] * ray[0] + n[1] * ray[1] + n[2] * ray[2] < 0.0;
            unit += ok as usize;
        }
    }
    println!("normal map: {valid} valid normals, {unit} unit length and facing the camera (n . ray < 0; tolerance: all)");
    assert!(valid > w * h / 4 && unit == valid);
    let pm = std::fs::read_to_string(out.join("stereo/patch-match.cfg")).unwrap();
    let want_srcs: Vec<String> = srcs.iter().map(|x| colmap_name(x - 1)).collect();
    assert_eq!(pm, format!("IMG_0000.png\n{}\n", want_srcs.join(", ")));
    assert_eq!(std::fs::read_to_string(out.join("stereo/fusion.cfg")).unwrap(), "IMG_0000.png\n");
    for f in [
        "sparse/cameras.bin",
        "sparse/images.bin",
        "sparse/points3D.bin",
        "sparse/rigs.bin",
        "images/IMG_0005.png",
    ] {
        assert!(out.join(f).exists(), "dense workspace lacks {f}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Share of `points` within `tol` of some point of `reference` (grid of cells `tol` wide).
fn share_near(points: &[[f32; 3]], reference: &[[f32; 3]], tol: f32) -> f64 {
    let key = |p: &[f32; 3]| p.map(|v| (v / tol).floor() as i64);
    let mut grid: std::collections::HashMap<[i64; 3], Vec<[f32; 3]>> = std::collections::HashMap::new();
    for p in reference {
        grid.entry(key(p)).or_default().push(*p);
    }
    let near = points
        .iter()
        .filter(|p| {
            let k = key(p);
            (-1..=1).any(|dx| {
                (-1..=1).any(|dy| {
                    (-1..=1).any(|dz| {
                        grid.get(&[k[0] + dx, k[1] + dy, k[2] + dz])
                            .is_some_and(|v| v.iter().any(|q| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f32>() <= tol * tol))
                    })
                })
            })
        })
        .count();
    near as f64 / points.len().max(1) as f64
}

/// `colmap stereo_fusion` through pycolmap on a dense workspace, if pycolmap is installed.
fn pycolmap_fusion(ws: &Path, ply: &Path) -> Option<Result<String, String>> {
    let probe = Command::new("python3").args(["-c", "import pycolmap"]).output().ok()?;
    if !probe.status.success() {
        return None;
    }
    let script = format!(
        "import pycolmap\nopts = pycolmap.StereoFusionOptions()\nopts.min_num_pixels = 3\n\
         rec = pycolmap.stereo_fusion({:?}, {:?}, workspace_format='COLMAP', input_type='geometric', options=opts, output_type='PLY')\n\
         print('pycolmap', pycolmap.__version__, 'fused', rec.num_points3D(), 'points')\n",
        s(ply),
        s(ws)
    );
    let out = Command::new("python3").args(["-c", &script]).output().ok()?;
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    Some(if out.status.success() {
        Ok(stdout.lines().last().unwrap_or("").to_string())
    } else {
        Err(stdout + &String::from_utf8_lossy(&out.stderr))
    })
}

/// COLMAP's own fusion (pycolmap, where installed) of the dense workspace our depth maps
/// make: the same geometry as our fusion of those maps.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn colmap_fuses_our_dense_workspace_into_the_same_geometry() {
    let Some(t) = temple() else { return };
    if Command::new("python3")
        .args(["-c", "import pycolmap"])
        .output()
        .map(|o| !o.status.success())
        .unwrap_or(true)
    {
        println!("skipped: COLMAP fusion check (pycolmap is not installed; `pip install pycolmap`)");
        return;
    }
    let dir = tmp("colmap-fusion");
    let plan: Vec<(u32, Vec<u32>)> = t.scene.pairs.iter().map(|(r, s)| (*r, s[..4].to_vec())).collect();
    let normals = ddlmvs::cli::infer::voxel_normals(&t.scene, &t.refdir, &plan, 0.5).unwrap();
    println!(
        "{}",
        write_dense_workspace(&t.scene, &plan, &t.refdir, &dir, 0.5, &normals).unwrap()
    );
    match pycolmap_fusion(&dir, &dir.join("colmap_fused.ply")) {
        None => unreachable!("pycolmap was found above"),
        Some(Ok(out)) => {
            let (cloud, normals) = ddlmvs::fusion::ply::read_ply_normals(&dir.join("colmap_fused.ply")).unwrap();
            let reference = ddlmvs::fusion::ply::read_ply(&t.refdir.join("fused.ply")).unwrap();
            let near = share_near(&cloud.points, &reference.points, 2e-3);
            println!(
                "{out}: {} points (normals: {}), {:.2} % within 2 mm of PatchmatchNet's fused cloud of the same depth maps (tolerance >= 95 %)",
                cloud.len(),
                normals.is_some(),
                100.0 * near
            );
            assert!(
                cloud.len() > 10_000 && normals.is_some(),
                "COLMAP's fusion of our maps should give a real cloud"
            );
            assert!(
                near >= 0.95,
                "COLMAP must see the same geometry: cameras, poses and pixel convention agree"
            );
        }
        Some(Err(e)) => panic!("pycolmap stereo_fusion failed: {e}"),
    }
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn mvsnet_scene_depths_become_a_colmap_dense_workspace_and_fuse_with_normals() {
    let Some(t) = temple() else { return };
    let dir = tmp("dense");
    let plan: Vec<(u32, Vec<u32>)> = t.scene.pairs.iter().map(|(r, s)| (*r, s[..4].to_vec())).collect();
    let normals = ddlmvs::cli::infer::voxel_normals(&t.scene, &t.refdir, &plan, 0.5).unwrap();
    let summary = write_dense_workspace(&t.scene, &plan, &t.refdir, &dir, 0.5, &normals).unwrap();
    println!("{summary}");
    assert_eq!(summary.views, 16);
    assert!(summary.sparse_points > 1000);
    // the sparse model written for the MVSNet scene reads back with the scene's cameras
    let back = read_model(&ddlmvs::io::colmap::ModelLocation {
        dir: dir.join("sparse"),
        format: ModelFormat::Text,
    })
    .unwrap();
    let mut shared = 0usize;
    for v in &t.scene.views {
        let img = &back.images[&(v.id + 1)];
        assert_eq!(img.name, format!("{:08}.png", v.id));
        let r = quaternion_to_rotation(img.qvec).unwrap();
        let (_, r0, _) = f64m(&v.camera);
        let d = (0..9).map(|i| (r[i / 3][i % 3] - r0[i / 3][i % 3]).abs()).fold(0.0, f64::max);
        assert!(d < 1e-6, "view {}: rotation differs by {d}", v.id);
        shared += img.points2d.len();
    }
    println!(
        "sparse model: {} points, {shared} observations; rotations within 1e-6 of cam.txt",
        back.points.len()
    );
    // our own depth maps through the COLMAP array files: the photometric one is the PFM
    let a = read_array(&dir.join("stereo/depth_maps/00000003.png.photometric.bin")).unwrap();
    let (_, _, d) = read_pfm(&t.refdir.join("depth_est/00000003.pfm")).unwrap();
    assert_eq!(a.data, d);

    // `fuse --normals` on a COLMAP workspace (the reference depth maps renamed to the stems)
    let model = temple_model(&t.scene, &t.refdir, 16, &all_views());
    let ws = dir.join("ws");
    write_workspace(&ws, &t.temple, &model, "sparse", ModelFormat::Binary);
    let depths = dir.join("depths");
    for sub in ["depth_est", "confidence"] {
        std::fs::create_dir_all(depths.join(sub)).unwrap();
        for id in 0..16 {
            std::fs::copy(
                t.refdir.join(format!("{sub}/{id:08}.pfm")),
                depths.join(format!("{sub}/IMG_{id:04}.pfm")),
            )
            .unwrap();
        }
    }
    let ply = dir.join("fused.ply");
    let (ok, log) = ddlmvs(&[
        "fuse",
        &s(&ws),
        "--depths",
        &s(&depths),
        "--out",
        &s(&ply),
        "--normals",
        "--geo-views",
        "2",
    ]);
    println!(
        "ddlmvs fuse --normals: {}",
        log.lines().filter(|l| !l.contains("XDG")).collect::<Vec<_>>().join(" | ")
    );
    assert!(ok);
    let (cloud, normals) = ddlmvs::fusion::ply::read_ply_normals(&ply).unwrap();
    let normals = normals.expect("--normals writes nx ny nz");
    assert_eq!(normals.len(), cloud.len());
    assert!(
        dir.join("mask/IMG_0000_final.png").exists(),
        "masks are named after the image stems"
    );
    // every normal is unit length and faces the camera of the view that produced the point
    let mut facing = 0usize;
    let centers: Vec<[f64; 3]> = t
        .scene
        .views
        .iter()
        .map(|v| {
            let (_, r, tt) = f64m(&v.camera);
            [0, 1, 2].map(|j| -(r[0][j] * tt[0] + r[1][j] * tt[1] + r[2][j] * tt[2]))
        })
        .collect();
    let mut unit = 0usize;
    for (p, n) in cloud.points.iter().zip(&normals) {
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        unit += ((l - 1.0).abs() < 1e-4) as usize;
        // some temple camera sees the point from the normal's side
        facing += centers
            .iter()
            .any(|c| (0..3).map(|a| (c[a] - p[a] as f64) * n[a] as f64).sum::<f64>() > 0.0) as usize;
    }
    println!(
        "fused {} points with normals: {unit} unit length, {facing} facing a camera (tolerance: all)",
        cloud.len()
    );
    assert!(cloud.len() > 100_000 && unit == cloud.len() && facing == cloud.len());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A normal estimator: view id, the view, the depth map to fit (its own or the consensus).
type NormalFn<'a> = &'a dyn Fn(u32, &ddlmvs::fusion::DepthView, &[f32]) -> Vec<[f32; 3]>;

/// An image-space estimator: depth map, width, height, intrinsics.
type ImageNormals = fn(&[f32], usize, usize, &[[f32; 3]; 3]) -> Vec<[f32; 3]>;

/// An image-space estimator as a [`NormalFn`].
fn image_space(f: ImageNormals) -> impl Fn(u32, &ddlmvs::fusion::DepthView, &[f32]) -> Vec<[f32; 3]> {
    move |_, v, shape| f(shape, v.width, v.height, &v.camera.intrinsic)
}

/// Share of geometrically consistent pixel pairs whose normals also agree, as COLMAP's
/// fusion checks them (defaults: reprojection error < 2 px, relative depth error < 1 %,
/// normals within 10°), over reference view `r` and its first 4 sources.
fn normal_agreement(scene: &Scene, refdir: &Path, r: u32, normals: NormalFn, consensus: bool) -> (usize, usize) {
    use ddlmvs::fusion::{DepthView, FusionParams, consensus_depth, load::DepthDir};
    let mut dir = DepthDir::new(scene, refdir);
    let mut load = |id: u32| {
        let v: DepthView = dir.reference(id).unwrap();
        let shape = if consensus {
            let srcs: Vec<DepthView> = scene
                .sources_of(id)
                .unwrap()
                .iter()
                .map(|&s| (*dir.source(s).unwrap()).clone())
                .collect();
            let refs: Vec<&DepthView> = srcs.iter().collect();
            consensus_depth(&v, &refs, &FusionParams::default()).unwrap()
        } else {
            v.depth.clone()
        };
        let n = normals(id, &v, &shape);
        (v.width, v.height, v.depth, v.camera, n)
    };
    let world = |cam: &ddlmvs::io::camera::Camera, x: f64, y: f64, d: f64| {
        let (k, rot, t) = f64m(cam);
        let yn = (y - k[1][2]) / k[1][1];
        let xn = (x - k[0][2] - k[0][1] * yn) / k[0][0];
        let c = [xn * d - t[0], yn * d - t[1], d - t[2]];
        [0, 1, 2].map(|j| (0..3).map(|i| rot[i][j] * c[i]).sum::<f64>())
    };
    let project = |cam: &ddlmvs::io::camera::Camera, p: [f64; 3]| {
        let (k, rot, t) = f64m(cam);
        let c: [f64; 3] = [0, 1, 2].map(|i| (0..3).map(|j| rot[i][j] * p[j]).sum::<f64>() + t[i]);
        let q: [f64; 3] = [0, 1, 2].map(|i| (0..3).map(|j| k[i][j] * c[j]).sum::<f64>());
        (q[0] / q[2], q[1] / q[2], c[2])
    };
    let to_world = |cam: &ddlmvs::io::camera::Camera, n: [f32; 3]| {
        let (_, rot, _) = f64m(cam);
        [0, 1, 2].map(|j| (0..3).map(|i| rot[i][j] * n[i] as f64).sum::<f64>())
    };
    let (w, h, d, cam, n) = load(r);
    let (mut geometric, mut both) = (0, 0);
    for &s in &scene.sources_of(r).unwrap()[..4] {
        let (sw, sh, sd, scam, sn) = load(s);
        for y in 0..h {
            for x in 0..w {
                let (dr, nr) = (d[y * w + x] as f64, n[y * w + x]);
                if dr.is_nan() || dr <= 0.0 || nr == [0.0; 3] {
                    continue;
                }
                let p = world(&cam, x as f64, y as f64, dr);
                let (u, v, z) = project(&scam, p);
                let (ui, vi) = (u.round(), v.round());
                if z <= 0.0 || ui < 0.0 || vi < 0.0 || ui >= sw as f64 || vi >= sh as f64 {
                    continue;
                }
                let j = vi as usize * sw + ui as usize;
                let ds = sd[j] as f64;
                if ds.is_nan() || ds <= 0.0 || sn[j] == [0.0; 3] || (ds - z).abs() >= 0.01 * ds {
                    continue;
                }
                let (bx, by, _) = project(&cam, world(&scam, ui, vi, ds));
                if ((bx - x as f64).powi(2) + (by - y as f64).powi(2)).sqrt() >= 2.0 {
                    continue;
                }
                geometric += 1;
                let (a, b) = (to_world(&cam, nr), to_world(&scam, sn[j]));
                let cos = (0..3).map(|i| a[i] * b[i]).sum::<f64>();
                if cos > 10f64.to_radians().cos() {
                    both += 1;
                }
            }
        }
    }
    (geometric, both)
}

/// The normals `--format colmap` writes agree across views the way COLMAP's fusion checks
/// them. On the temple's PatchmatchNet depth maps (real photographs) the share of
/// geometrically consistent pixel pairs whose normals are within 10° is measured for one-pixel
/// finite differences of each view's own depth (what was written first), the 7×7 plane fit
/// to the multi-view consensus depth (what was written next) and the normals of the scene's
/// depth in 3-D (voxel grid, what is written now). The last must be at least 60 % and above
/// the plane fit (measured 11.7 %, 42.8 % and 73.4 % over views 0, 5 and 10). On exact
/// depth (a synthetic scene's ground truth) the check itself passes on at least 90 % of
/// pairs (measured 93.7 % at 160×120, the misses at depth edges), so the measure is sound.
/// And they are no less accurate: on a synthetic scene's PatchmatchNet depth their median
/// angle to the exact-depth normals must not exceed the plane fit's (measured 8.1° and 13.6°).
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn scene_normals_pass_colmaps_normal_check_across_views() {
    let Some(t) = temple() else { return };
    use ddlmvs::fusion::{load::DepthDir, voxel_normals::SceneNormals};
    use ddlmvs::io::colmap::dense::finite_difference_normals;
    let plan: Vec<(u32, Vec<u32>)> = t.scene.pairs.iter().map(|(r, s)| (*r, s[..4].to_vec())).collect();
    let grid = SceneNormals::build(&mut DepthDir::new(&t.scene, &t.refdir), &plan, 0.5).unwrap();
    let voxel = |id: u32, _: &ddlmvs::fusion::DepthView, _: &[f32]| grid.normals(id).unwrap().0;
    let (fd_fn, fit_fn) = (image_space(finite_difference_normals), image_space(normals_from_depth));
    let mut sums = [(0, 0); 3];
    for r in [0u32, 5, 10] {
        let got = [
            normal_agreement(&t.scene, &t.refdir, r, &fd_fn, false),
            normal_agreement(&t.scene, &t.refdir, r, &fit_fn, true),
            normal_agreement(&t.scene, &t.refdir, r, &voxel, true),
        ];
        let pc = |x: (usize, usize)| 100.0 * x.1 as f64 / x.0 as f64;
        println!(
            "view {r}: {} consistent pairs; normals within 10°: finite differences {:.1} %, plane fit to the consensus {:.1} %, voxel grid {:.1} %",
            got[0].0,
            pc(got[0]),
            pc(got[1]),
            pc(got[2])
        );
        for (s, g) in sums.iter_mut().zip(got) {
            *s = (s.0 + g.0, s.1 + g.1);
        }
    }
    let [s_fd, s_fit, s_voxel] = sums.map(|x| x.1 as f64 / x.0 as f64);
    println!(
        "all: finite differences {:.1} %, consensus plane fit {:.1} %, voxel grid {:.1} % (tolerance: voxel >= 60 % and > plane fit)",
        100.0 * s_fd,
        100.0 * s_fit,
        100.0 * s_voxel
    );
    assert!(s_voxel >= 0.6 && s_voxel > s_fit && s_fit > s_fd);
    // the measure on exact depth
    let root = tmp("normals_gt");
    let p = ddlmvs::synth::SynthParams {
        seed: 3,
        views: 6,
        width: 160,
        height: 120,
        lighting_changes: false,
        ..Default::default()
    };
    ddlmvs::synth::render_scene(&common::gpu(), &p)
        .unwrap()
        .write_mvsnet(&root)
        .unwrap();
    std::fs::create_dir_all(root.join("gt")).unwrap();
    std::os::unix::fs::symlink(root.join("depth_gt"), root.join("gt/depth_est")).unwrap();
    std::os::unix::fs::symlink(root.join("depth_gt"), root.join("gt/confidence")).unwrap();
    let scene = Scene::open(&root).unwrap();
    let g = normal_agreement(&scene, &root.join("gt"), 0, &image_space(normals_from_depth), false);
    println!(
        "exact depth: normals within 10° on {:.1} % of {} consistent pairs (tolerance >= 90 %)",
        100.0 * g.1 as f64 / g.0 as f64,
        g.0
    );
    assert!(g.1 as f64 >= 0.9 * g.0 as f64);
    let (voxel_err, fit_err) = normal_errors_against_exact_depth(&root);
    println!(
        "synthetic seed 3, 6 views of 320x240, PatchmatchNet depth: median angle to the exact-depth normals: voxel grid {voxel_err:.1} deg, \
         consensus plane fit {fit_err:.1} deg (tolerance: voxel <= plane fit)"
    );
    assert!(voxel_err <= fit_err);
}

/// Median angle (degrees) between the normals of the network's depth and those of the exact
/// depth (plane fit), over view 0's pixels of a synthetic scene where both exist: for the
/// voxel-grid normals and for the plane fit to the consensus depth. Renders its own scene.
fn normal_errors_against_exact_depth(dir: &Path) -> (f64, f64) {
    use ddlmvs::fusion::{DepthView, FusionParams, consensus_depth, load::DepthDir, voxel_normals::SceneNormals};
    let scene_dir = dir.join("n320");
    let (ok, log) = ddlmvs(&["synth", &s(&scene_dir), "--seed", "3", "--views", "6", "--size", "320x240"]);
    assert!(ok, "{log}");
    let net = scene_dir.join("net");
    let (ok, log) = ddlmvs(&["infer", &s(&scene_dir), "--out", &s(&net)]);
    assert!(ok, "{log}");
    let scene = Scene::open(&scene_dir).unwrap();
    let plan: Vec<(u32, Vec<u32>)> = scene.pairs.iter().map(|(r, s)| (*r, s[..4.min(s.len())].to_vec())).collect();
    let mut dir = DepthDir::new(&scene, &net);
    let grid = SceneNormals::build(&mut dir, &plan, 0.5).unwrap();
    let v = dir.reference(0).unwrap();
    let srcs: Vec<DepthView> = plan[0].1.iter().map(|&s| (*dir.source(s).unwrap()).clone()).collect();
    let consensus = consensus_depth(&v, &srcs.iter().collect::<Vec<_>>(), &FusionParams::default()).unwrap();
    let fit = normals_from_depth(&consensus, v.width, v.height, &v.camera.intrinsic);
    let voxel = grid.normals(0).unwrap().0;
    let (_, _, gt) = read_pfm(&scene_dir.join("depth_gt/00000000.pfm")).unwrap();
    let exact = normals_from_depth(&gt, v.width, v.height, &v.camera.intrinsic);
    let angle = |a: [f32; 3], b: [f32; 3]| {
        (a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>() as f64)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    };
    let (mut ev, mut ef) = (Vec::new(), Vec::new());
    for p in 0..gt.len() {
        if v.confidence[p] > 0.5 && exact[p] != [0.0; 3] && voxel[p] != [0.0; 3] && fit[p] != [0.0; 3] {
            ev.push(angle(voxel[p], exact[p]));
            ef.push(angle(fit[p], exact[p]));
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    (median(&mut ev), median(&mut ef))
}
