//! Opening a scene folder in each layout it may come in: MVSNet (`cams/` with
//! or without `pair.txt`), `transforms.json`, a COLMAP workspace. What a
//! scene is, and how its images load, is in [`crate::io::scene`]; this file
//! only finds its views, so that the formats may build on the scene type
//! without it knowing them.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::camera::read_cam_file_posed;
use crate::io::pair::read_pair_file;
use crate::io::scene::{Scene, SceneLayout, ViewEntry};

/// Image extensions tried, in order.
const IMAGE_EXTS: [&str; 2] = ["jpg", "png"];

impl Scene {
    /// Opens a scene in any layout: a `transforms.json` folder (with or without `pair.txt`)
    /// unless `cams/` is there, else the MVSNet one when `pair.txt` is, else a COLMAP
    /// workspace when `images/` and `sparse/` are, else MVSNet cams without `pair.txt`. Depth ranges and source views that the files
    /// do not give are derived from the cameras ([`crate::io::posed`]; said in `notes`).
    pub fn open(root: &Path) -> Result<Scene> {
        let has_pairs = root.join("pair.txt").exists();
        if !root.join("cams").is_dir() && root.join(crate::io::transforms::FILE).is_file() {
            return Self::open_transforms(root);
        }
        if !has_pairs && crate::io::colmap::is_workspace(root) {
            return crate::io::colmap::open_scene(root);
        }
        if !has_pairs && root.join("cams").is_dir() {
            return Self::open_mvsnet_posed(root);
        }
        if !has_pairs {
            return Err(Error::format(
                root,
                None,
                "not a scene folder: found none of pair.txt + cams/ (MVSNet), transforms.json \
                 (instant-ngp / nerfstudio), images/ + sparse/ (COLMAP), cams/ (MVSNet without pair.txt)",
            ));
        }
        Self::open_mvsnet(root)
    }

    /// Read `pair.txt` and the camera of every view it names; check each view has an image.
    /// Cameras without a depth range get a derived one.
    pub fn open_mvsnet(root: &Path) -> Result<Scene> {
        let pair_path = root.join("pair.txt");
        let pairs = read_pair_file(&pair_path)?;
        let mut ids: Vec<u32> = pairs
            .iter()
            .flat_map(|(r, s)| std::iter::once(*r).chain(s.iter().copied()))
            .collect();
        ids.sort_unstable();
        ids.dedup();
        let views = Self::mvsnet_views(root, &ids, &pair_path)?;
        Self::posed(root, views, Some(pairs), SceneLayout::MvsNet, &root.join("cams"))
    }

    /// MVSNet cams and images with no `pair.txt`: every `cams/{id:08}_cam.txt` is a view;
    /// source views (and missing depth ranges) are derived.
    pub fn open_mvsnet_posed(root: &Path) -> Result<Scene> {
        let cams = root.join("cams");
        let rd = std::fs::read_dir(&cams).map_err(|e| Error::io(&cams, e))?;
        let mut ids: Vec<u32> = rd
            .flatten()
            .filter_map(|e| e.file_name().to_str()?.strip_suffix("_cam.txt")?.parse().ok())
            .collect();
        ids.sort_unstable();
        if ids.is_empty() {
            return Err(Error::format(
                &cams,
                None,
                "no {id:08}_cam.txt file here (and no pair.txt beside it)",
            ));
        }
        let views = Self::mvsnet_views(root, &ids, &cams)?;
        Self::posed(root, views, None, SceneLayout::MvsNet, &cams)
    }

    /// A `transforms.json` folder ([`crate::io::transforms`]), with `pair.txt` when present.
    pub fn open_transforms(root: &Path) -> Result<Scene> {
        let (views, path) = crate::io::transforms::read_views(root)?;
        let pair_path = root.join("pair.txt");
        let pairs = if pair_path.is_file() {
            Some(read_pair_file(&pair_path)?)
        } else {
            None
        };
        if let Some(p) = &pairs
            && let Some(bad) = p
                .iter()
                .flat_map(|(r, s)| std::iter::once(r).chain(s))
                .find(|&&id| id as usize >= views.len())
        {
            return Err(Error::format(
                &pair_path,
                None,
                format!("view {bad} is not a frame of {} ({} frames)", path.display(), views.len()),
            ));
        }
        Self::posed(root, views, pairs, SceneLayout::Transforms(path.clone()), &path)
    }

    /// Completes views and pairs with derived depth ranges and source views where missing.
    fn posed(
        root: &Path,
        mut views: Vec<ViewEntry>,
        pairs: Option<Vec<(u32, Vec<u32>)>>,
        layout: SceneLayout,
        what: &Path,
    ) -> Result<Scene> {
        let mut notes = Vec::new();
        let need = pairs.is_none() || views.iter().any(|v| !v.camera.has_depth_range());
        let pairs = if need {
            let bar = indicatif::ProgressBar::new(views.len() as u64);
            if let Ok(style) = indicatif::ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} views  {msg}") {
                bar.set_style(style);
            }
            bar.set_message("deriving depth ranges and source views from the cameras");
            let derived = crate::io::posed::derive(&views, |i, _| bar.set_position(i as u64))?;
            bar.finish_and_clear();
            crate::io::posed::apply_ranges(&mut views, &derived, &mut notes, what)?;
            match pairs {
                Some(p) => p,
                None => {
                    notes.push(format!(
                        "source views of {} views chosen from the cameras (no pair.txt)",
                        views.len()
                    ));
                    derived.iter().map(|d| (d.id, d.sources.iter().map(|s| s.0).collect())).collect()
                }
            }
        } else {
            pairs.unwrap_or_default()
        };
        Ok(Scene {
            root: root.to_path_buf(),
            views,
            pairs,
            layout,
            notes,
        })
    }

    /// The views `ids` of an MVSNet folder (image and `cams/{id:08}_cam.txt` each).
    fn mvsnet_views(root: &Path, ids: &[u32], pair_path: &Path) -> Result<Vec<ViewEntry>> {
        let mut views = Vec::with_capacity(ids.len());
        let ids = ids.iter().copied();
        for id in ids {
            let stem = format!("{id:08}");
            let candidates: Vec<PathBuf> = IMAGE_EXTS.iter().map(|e| root.join("images").join(format!("{stem}.{e}"))).collect();
            let image_path = candidates.iter().find(|p| p.is_file()).cloned().ok_or_else(|| {
                Error::format(
                    &candidates[0],
                    None,
                    format!(
                        "view {id} is listed in {} but its image is missing (looked for {})",
                        pair_path.display(),
                        candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" and ")
                    ),
                )
            })?;
            let cam_path = root.join("cams").join(format!("{stem}_cam.txt"));
            if !cam_path.is_file() {
                return Err(Error::format(
                    &cam_path,
                    None,
                    format!("view {id} is listed in {} but its camera file is missing", pair_path.display()),
                ));
            }
            let camera = read_cam_file_posed(&cam_path)?;
            let image_name = image_path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            views.push(ViewEntry {
                id,
                image_path,
                cam_path,
                camera,
                name: stem,
                image_name,
            });
        }
        Ok(views)
    }
}
