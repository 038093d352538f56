//! `ddlmvs pseudo-gt`: a training scene from photographs without ground truth, where the
//! backbone's depths that several views agree on stand in for it ([`crate::train::pseudo`]).

use std::path::PathBuf;

use crate::error::Result;
use crate::gpu::Gpu;
use crate::train::pseudo::{PseudoParams, write_pseudo_ground_truth};

#[derive(clap::Args, Debug)]
pub struct PseudoGtArgs {
    /// Scene folder (any layout `infer` reads).
    pub scene: PathBuf,
    /// Folder with depth_est/ and confidence/ of the scene's views at full size (what `infer` writes).
    #[arg(long)]
    pub depths: PathBuf,
    /// Output scene (MVSNet layout with depth_gt/ and mask/) for `ddlmvs train --real`.
    #[arg(long)]
    pub out: PathBuf,
    /// Views that must agree on a pixel, the reference included.
    #[arg(long, default_value_t = 3)]
    pub min_views: u32,
    /// Photometric confidence a pixel needs.
    #[arg(long, default_value_t = 0.5)]
    pub photo: f32,
    /// Reprojection error threshold in pixels.
    #[arg(long, default_value_t = 1.0)]
    pub geo_pixel: f32,
    /// Relative depth difference threshold.
    #[arg(long, default_value_t = 0.01)]
    pub geo_depth: f32,
}

pub fn run(a: &PseudoGtArgs) -> Result<()> {
    let scene = super::infer::open_scene(&a.scene)?;
    let gpu = Gpu::new()?;
    eprintln!("device: {}", gpu.adapter_name);
    let p = PseudoParams {
        min_views: a.min_views,
        photo: a.photo,
        geo_pixel: a.geo_pixel,
        geo_depth: a.geo_depth,
    };
    let s = write_pseudo_ground_truth(Some(gpu), &scene, &a.depths, &a.out, &p)?;
    for (id, share) in &s.views {
        eprintln!("view {id}: pseudo ground truth on {:.1} % of its pixels", 100.0 * share);
    }
    eprintln!(
        "{s}; written to {} (train on it with `ddlmvs train --real {}`)",
        a.out.display(),
        a.out.display()
    );
    Ok(())
}
