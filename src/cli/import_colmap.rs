//! `ddlmvs import-colmap WORKSPACE OUT`: a COLMAP workspace in the MVSNet layout
//! (images, cams with derived depth ranges, pair.txt); see [`crate::io::colmap::import`].

use std::path::PathBuf;

use crate::error::Result;
use crate::io::colmap::import::import_colmap;

#[derive(clap::Args, Debug)]
pub struct ImportColmapArgs {
    /// COLMAP workspace: images/ and sparse/ (or sparse/0/) with cameras, images, points3D (.bin or .txt).
    pub workspace: PathBuf,
    /// Output folder for the MVSNet layout (images/, cams/, pair.txt, image_names.txt).
    pub out: PathBuf,
}

pub fn run(a: &ImportColmapArgs) -> Result<()> {
    let s = import_colmap(&a.workspace, &a.out)?;
    for n in &s.notes {
        eprintln!("note: {n}");
    }
    println!("wrote {} views in the MVSNet layout to {}", s.views, s.out.display());
    Ok(())
}
