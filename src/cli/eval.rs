//! `ddlmvs eval`: depth maps against synthetic (or any) ground truth.

use std::path::PathBuf;

use crate::error::{Error, Result};
use crate::eval::{DEFAULT_EDGE_FRACTION, DEFAULT_THRESHOLD_FRACTION, EvalOptions, evaluate_dirs};

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Folder with depth_est/{id:08}.pfm (the output of `ddlmvs infer`).
    pub pred: PathBuf,
    /// Scene folder with depth_gt/{id:08}.pfm, mask/{id:08}.png and cams/.
    pub scene: PathBuf,
    /// Error threshold T in depth units (default: 0.5 % of each view's DEPTH_MAX − DEPTH_MIN).
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Boundary threshold E on |Laplacian of GT depth| (default: 1 % of each view's depth range).
    #[arg(long)]
    pub edge_threshold: Option<f32>,
    /// Also write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(a: &EvalArgs) -> Result<()> {
    let opts = EvalOptions {
        threshold: a.threshold,
        edge_threshold: a.edge_threshold,
    };
    let report = evaluate_dirs(&a.pred, &a.scene, &opts)?;
    println!(
        "T (error threshold): {}; E (boundary: |4-neighbour Laplacian of GT| > E, or an invalid neighbour): {}",
        a.threshold.map(|t| format!("{t} (given)")).unwrap_or(format!(
            "{} % of the view's depth range (default)",
            100.0 * DEFAULT_THRESHOLD_FRACTION
        )),
        a.edge_threshold
            .map(|t| format!("{t} (given)"))
            .unwrap_or(format!("{} % of the view's depth range (default)", 100.0 * DEFAULT_EDGE_FRACTION)),
    );
    println!("MAE and >T over valid GT pixels with a prediction; bd = boundary region, sm = smooth rest; total pools pixels of all views");
    print!("{}", report.table());
    if let Some(p) = &a.json {
        crate::io::atomic::write_atomic(p, report.json().as_bytes())
            .map_err(|e| Error::Invalid(format!("writing {}: {e}", p.display())))?;
        println!("JSON written to {}", p.display());
    }
    Ok(())
}
