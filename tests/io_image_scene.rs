//! Image resizing against the PatchmatchNet loader's output, and scene loading.

mod common;
use common::fixture;

use std::path::{Path, PathBuf};

use ddlmvs::io::image::{RgbImage, load_rgb, resize_linear_cv, resize_linear_cv_f32, to_hwc_f32};
use ddlmvs::io::safetensors_io::load_safetensors_with_metadata;
use ddlmvs::io::scene::{Scene, check_same_size};

const VIEWS: [u32; 5] = [3, 2, 4, 13, 12];

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn resize_matches_reference_loader() {
    let (Some(refp), Some(imgdir)) = (
        fixture("reference/patchmatchnet/temple_view03_max320.safetensors"),
        fixture("data/temple/images"),
    ) else {
        return;
    };
    let (sd, meta) = load_safetensors_with_metadata(&refp).unwrap();
    println!("view_ids metadata: {:?}", meta.get("view_ids"));
    let images = sd.get("images").unwrap();
    assert_eq!(images.shape, vec![5, 3, 240, 320]);
    let (w, h) = (320usize, 240usize);
    let plane = w * h;
    let (mut n, mut exact_u8, mut exact_f32) = (0usize, 0usize, 0usize);
    let mut max_lsb_u8 = 0f32;
    let mut max_abs_f32 = 0f32;
    for (vi, id) in VIEWS.iter().enumerate() {
        let img = load_rgb(&imgdir.join(format!("{id:08}.png"))).unwrap();
        assert_eq!((img.width, img.height), (640, 480));
        let r8 = resize_linear_cv(&img, w, h);
        let rf = resize_linear_cv_f32(&to_hwc_f32(&img), 640, 480, 3, w, h);
        let refv = &images.data[vi * 3 * plane..(vi + 1) * 3 * plane];
        for c in 0..3 {
            for i in 0..plane {
                let want = refv[c * plane + i];
                let got8 = r8.data[i * 3 + c] as f32;
                let d = (got8 - want * 255.0).abs();
                max_lsb_u8 = max_lsb_u8.max(d);
                exact_u8 += (d < 1e-3) as usize;
                let gf = rf[i * 3 + c];
                max_abs_f32 = max_abs_f32.max((gf - want).abs());
                exact_f32 += (gf.to_bits() == want.to_bits()) as usize;
                n += 1;
            }
        }
    }
    let share_u8 = exact_u8 as f64 / n as f64;
    let share_f32 = exact_f32 as f64 / n as f64;
    println!(
        "uint8 resize vs reference: max |diff| = {max_lsb_u8} LSB, exact (to 1e-3 LSB) {:.2} % of {n} values",
        100.0 * share_u8
    );
    println!(
        "float resize vs reference: max |diff| = {max_abs_f32:e}, bit-exact {:.4} %",
        100.0 * share_f32
    );
    // The reference resizes float32 images (after /255), so its values are quarter-LSB
    // averages: a uint8 resize can only be within half an LSB of it.
    assert!(max_lsb_u8 <= 0.5 + 1e-3, "{max_lsb_u8}");
    assert!(share_f32 >= 0.99 && max_abs_f32 <= 1.0 / 255.0, "{share_f32} {max_abs_f32}");
    assert_eq!(exact_f32, n, "float path should reproduce the reference bit for bit");
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn scene_opens_and_loads_like_reference() {
    let (Some(root), Some(refp)) = (
        fixture("data/temple"),
        fixture("reference/patchmatchnet/temple_view03_max320.safetensors"),
    ) else {
        return;
    };
    let scene = Scene::open(&root).unwrap();
    println!("temple: {} views, {} pair entries", scene.views.len(), scene.pairs.len());
    assert_eq!(scene.views.len(), 16);
    assert_eq!(scene.pairs.len(), 16);
    assert_eq!(&scene.sources_of(3).unwrap()[..4], &VIEWS[1..]);
    assert_eq!(scene.view(0).unwrap().camera.depth_min, 0.49055f32);

    let (sd, _) = load_safetensors_with_metadata(&refp).unwrap();
    let k_ref = sd.get("intrinsics").unwrap();
    let images = sd.get("images").unwrap();
    let views = scene.load_network_views(&VIEWS, Some(320)).unwrap();
    for (vi, (t, cam)) in views.iter().enumerate() {
        assert_eq!(t.shape, vec![3, 240, 320]);
        let k: Vec<f32> = cam.intrinsic.iter().flatten().copied().collect();
        assert_eq!(&k[..], &k_ref.data[vi * 9..(vi + 1) * 9], "K of view {}", VIEWS[vi]);
        let n = 3 * 240 * 320;
        assert!(t.data == images.data[vi * n..(vi + 1) * n], "image of view {}", VIEWS[vi]);
    }
    let (img, cam) = scene.load_image(3, Some(320)).unwrap();
    assert_eq!((img.width, img.height), (320, 240));
    assert_eq!(cam.intrinsic[0][0], 1520.4f32 * 0.5);
    // No resize when the image already fits.
    let (img, cam) = scene.load_image(3, Some(640)).unwrap();
    assert_eq!((img.width, img.height), (640, 480));
    assert_eq!(cam, scene.view(3).unwrap().camera);
    // Non-integer ratio: truncation of r*W, r*H.
    let (img, cam) = scene.load_image(3, Some(333)).unwrap();
    println!("max_dim 333 -> {}x{}, fx {}", img.width, img.height, cam.intrinsic[0][0]);
    assert_eq!((img.width, img.height), (333, 249));
    assert!(scene.load_image(99, None).is_err());
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), to).unwrap();
        }
    }
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn scene_errors_name_the_missing_file() {
    let Some(root) = fixture("data/temple") else {
        return;
    };
    let tmp = std::env::temp_dir().join(format!("ddlmvs_scene_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    copy_dir(&root, &tmp);
    std::fs::remove_file(tmp.join("images/00000005.png")).unwrap();
    let e = Scene::open(&tmp).unwrap_err().to_string();
    println!("{e}");
    assert!(
        e.contains("00000005.jpg") && e.contains("00000005.png") && e.contains("view 5"),
        "{e}"
    );
    std::fs::copy(root.join("images/00000005.png"), tmp.join("images/00000005.png")).unwrap();

    std::fs::remove_file(tmp.join("cams/00000007_cam.txt")).unwrap();
    let e = Scene::open(&tmp).unwrap_err().to_string();
    println!("{e}");
    assert!(e.contains("00000007_cam.txt") && e.contains("missing"), "{e}");
    std::fs::write(tmp.join("cams/00000007_cam.txt"), "extrinsic\n1 0 0 0\n").unwrap();
    let e = Scene::open(&tmp).unwrap_err().to_string();
    println!("{e}");
    assert!(e.contains("00000007_cam.txt:3"), "{e}");
    std::fs::copy(root.join("cams/00000007_cam.txt"), tmp.join("cams/00000007_cam.txt")).unwrap();

    // A different-sized image in the set is caught when loading.
    let small = resize_linear_cv(&load_rgb(&root.join("images/00000002.png")).unwrap(), 320, 240);
    ddlmvs::io::image::write_png_atomic(&tmp.join("images/00000002.png"), small.width, small.height, &small.data).unwrap();
    let scene = Scene::open(&tmp).unwrap();
    let e = scene.load_network_views(&VIEWS, None).unwrap_err().to_string();
    println!("{e}");
    assert!(e.contains("00000002.png") && e.contains("320x240") && e.contains("640x480"), "{e}");
    // ...but with max_dim 320 both end up 320x240.
    assert!(scene.load_network_views(&VIEWS, Some(320)).is_ok());

    std::fs::write(tmp.join("pair.txt"), "1\n3\n1 2 x\n").unwrap();
    let e = Scene::open(&tmp).unwrap_err().to_string();
    println!("{e}");
    assert!(e.contains("pair.txt:3"), "{e}");
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn check_same_size_reports_first_mismatch() {
    let a = RgbImage::new(4, 3);
    let list = vec![
        (PathBuf::from("a.png"), a.width, a.height),
        (PathBuf::from("b.png"), 4, 3),
        (PathBuf::from("c.png"), 5, 3),
    ];
    let e = check_same_size(&list).unwrap_err().to_string();
    println!("{e}");
    assert!(e.contains("c.png") && e.contains("5x3") && e.contains("a.png"));
    assert!(check_same_size(&list[..2]).is_ok());
    assert!(check_same_size(&[]).is_ok());
}
