//! `ddlmvs import-colmap WORKSPACE OUT`: a COLMAP workspace written out in the MVSNet
//! layout, with the cameras, depth ranges and view selection [`super::open_scene`] derives:
//!
//! ```text
//! OUT/images/{id:08}.jpg|png     the registered images (hard links where possible, else copies)
//! OUT/cams/{id:08}_cam.txt       extrinsic, intrinsic, `DEPTH_MIN DEPTH_MAX`
//! OUT/pair.txt                   up to 10 sources per view with their scores
//! OUT/image_names.txt            `id colmap_image_id colmap_name` per view
//! ```
//!
//! Ids run from 0 in ascending COLMAP image id order. Numbers are written with the
//! shortest text that reads back as the same f64, so the scene read from OUT gives
//! the same f32 cameras as the workspace read directly.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::ColmapView;
use crate::error::{Error, Result};
use crate::io::atomic::write_atomic;
use crate::io::scene::ViewEntry;

/// What an import wrote.
#[derive(Clone, Debug)]
pub struct ImportSummary {
    pub views: usize,
    pub out: PathBuf,
    /// Notes from reading the workspace (e.g. unregistered images skipped).
    pub notes: Vec<String>,
}

/// `cam.txt` text of one view: its f64 pose, the f64 K of its camera, the derived depth range.
pub fn cam_text(v: &ColmapView, k: &super::views::Mat3) -> String {
    let mut s = String::from("extrinsic\n");
    for (r, t) in v.rotation.iter().zip(v.translation) {
        let _ = writeln!(s, "{:?} {:?} {:?} {t:?}", r[0], r[1], r[2]);
    }
    s.push_str("0.0 0.0 0.0 1.0\n\nintrinsic\n");
    for r in k {
        let _ = writeln!(s, "{:?} {:?} {:?}", r[0], r[1], r[2]);
    }
    let _ = writeln!(s, "\n{:?} {:?}", v.depth_range.0, v.depth_range.1);
    s
}

/// The image extension the MVSNet layout takes for a COLMAP image name.
fn mvsnet_ext(v: &ViewEntry) -> Result<&'static str> {
    let ext = Path::new(&v.image_name)
        .extension()
        .map(|e| e.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "jpg" | "jpeg" => Ok("jpg"),
        "png" => Ok("png"),
        _ => Err(Error::format(
            &v.image_path,
            None,
            "the MVSNet layout holds .jpg or .png images only; convert this image (and rename it in the model) first",
        )),
    }
}

fn link_or_copy(src: &Path, dst: &Path) -> Result<()> {
    if dst.symlink_metadata().is_ok() {
        std::fs::remove_file(dst).map_err(|e| Error::io(dst, e))?;
    }
    if std::fs::hard_link(src, dst).is_ok() {
        return Ok(());
    }
    std::fs::copy(src, dst).map(|_| ()).map_err(|e| Error::io(dst, e))
}

/// Writes the MVSNet layout of the COLMAP workspace `workspace` into `out`.
pub fn import_colmap(workspace: &Path, out: &Path) -> Result<ImportSummary> {
    let (scene, derived) = super::open_scene_with_views(workspace)?;
    let loc = match &scene.layout {
        crate::io::scene::SceneLayout::Colmap(loc) => loc.clone(),
        _ => unreachable!("open_scene_with_views gives a COLMAP scene"),
    };
    let model = super::read_model(&loc)?;
    for sub in ["images", "cams"] {
        std::fs::create_dir_all(out.join(sub)).map_err(|e| Error::io(out.join(sub), e))?;
    }
    let new_id: BTreeMap<u32, u32> = scene.views.iter().enumerate().map(|(i, v)| (v.id, i as u32)).collect();
    let mut names = String::new();
    for v in &scene.views {
        let id = new_id[&v.id];
        let ext = mvsnet_ext(v)?;
        link_or_copy(&v.image_path, &out.join("images").join(format!("{id:08}.{ext}")))?;
        let cv = &derived.views[&v.id];
        let cam = &model.cameras[&model.images[&v.id].camera_id];
        let k64 = super::views::intrinsic_matrix(cam, &loc.file("cameras"))?;
        write_atomic(&out.join("cams").join(format!("{id:08}_cam.txt")), cam_text(cv, &k64).as_bytes())?;
        let _ = writeln!(names, "{id} {} {}", v.id, v.image_name);
    }
    let renumbered: Vec<(u32, Vec<(u32, f64)>)> = scene
        .views
        .iter()
        .map(|v| {
            (
                new_id[&v.id],
                derived.sources[&v.id].iter().map(|(s, score)| (new_id[s], *score)).collect(),
            )
        })
        .collect();
    let pair = crate::io::pair::pair_text(&renumbered, None);
    write_atomic(&out.join("pair.txt"), pair.as_bytes())?;
    write_atomic(&out.join("image_names.txt"), names.as_bytes())?;
    Ok(ImportSummary {
        views: scene.views.len(),
        out: out.to_path_buf(),
        notes: scene.notes,
    })
}
