//! `ddlmvs eval`: depth maps (and edge maps) against synthetic (or any) ground
//! truth, one prediction folder or two side by side.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::eval::compare::comparison_table;
use crate::eval::{DEFAULT_EDGE_FRACTION, DEFAULT_THRESHOLD_FRACTION, EvalOptions, EvalReport, evaluate_dirs};
use crate::plot::{XyChart, write_xy_chart_png};

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Folder with depth_est/{id:08}.pfm (the output of `ddlmvs infer`), and edge/ with the DDL head.
    pub pred: PathBuf,
    /// Scene folder with depth_gt/{id:08}.pfm, mask/{id:08}.png and cams/.
    pub scene: PathBuf,
    /// Error threshold T in depth units (default: 0.5 % of each view's DEPTH_MAX − DEPTH_MIN).
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Boundary threshold E on |Laplacian of GT depth| (default: 1 % of each view's depth range).
    #[arg(long)]
    pub edge_threshold: Option<f32>,
    /// Also write the report as JSON here (with --compare: the report of PRED).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// A second prediction folder of the same scene: prints both and the differences.
    #[arg(long, value_name = "PRED_B")]
    pub compare: Option<PathBuf>,
    /// Names of PRED and PRED_B in the comparison and the charts (default: the folder names).
    #[arg(long, value_name = "A,B")]
    pub labels: Option<String>,
    /// Score multi-view agreement instead of ground truth, for scenes without any (SCENE
    /// needs cams/ and pair.txt only): the share of each view's pixels that at least N
    /// (default 2) of its pair.txt sources' depth maps confirm, by the fusion's geometric
    /// check within 1 px and 1 % of the depth.
    #[arg(long, value_name = "N", num_args = 0..=1, default_missing_value = "2")]
    pub agreement: Option<u32>,
    /// Write the edge map's precision-recall curve as a PNG (needs edge/ maps).
    #[arg(long, value_name = "FILE.png")]
    pub pr_curve: Option<PathBuf>,
}

fn folder_label(p: &Path) -> String {
    p.file_name()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| p.display().to_string())
}

fn labels(a: &EvalArgs) -> Result<Vec<String>> {
    let mut names = vec![folder_label(&a.pred)];
    names.extend(a.compare.as_deref().map(folder_label));
    if let Some(l) = &a.labels {
        let given: Vec<String> = l.split(',').map(|s| s.trim().to_string()).collect();
        if given.len() != names.len() || given.iter().any(String::is_empty) {
            return Err(Error::Invalid(format!(
                "--labels {l:?}: give {} non-empty name(s), comma-separated",
                names.len()
            )));
        }
        names = given;
    }
    Ok(names)
}

fn print_thresholds(a: &EvalArgs) {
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
}

/// Writes the precision-recall curves of the reports that have edge maps.
fn write_pr_curve(path: &Path, reports: &[(&str, &EvalReport)]) -> Result<()> {
    let curves: Vec<(String, Vec<(f64, f64)>)> = reports
        .iter()
        .filter_map(|(name, r)| r.edges.as_ref().map(|e| (name, e)))
        .flat_map(|(name, e)| {
            let s = e.score();
            [
                (format!("{name} (F1 {:.3} at 0.5)", s.f1), e.pr_curve()),
                (format!("{name} at p = 0.5"), vec![(s.recall, s.precision)]),
            ]
        })
        .collect();
    if curves.is_empty() {
        return Err(Error::Invalid(format!(
            "--pr-curve {}: no prediction has edge maps (edge/{{id:08}}.pfm, written by `infer --head ddl`)",
            path.display()
        )));
    }
    let series: Vec<(&str, &[(f64, f64)])> = curves.iter().map(|(n, c)| (n.as_str(), c.as_slice())).collect();
    let chart = precision_recall_chart("Edge map: precision vs recall", "recall (share of GT discontinuities found)");
    write_xy_chart_png(path, &chart, &series, 700, 560)?;
    println!("precision-recall curve written to {}", path.display());
    Ok(())
}

/// A precision (y) against recall (x) chart, both axes over [0, 1].
pub fn precision_recall_chart<'a>(title: &'a str, recall_caption: &'a str) -> XyChart<'a> {
    XyChart {
        title,
        x_caption: recall_caption,
        y_caption: "precision",
        x_range: (0.0, 1.0),
        y_range: (0.0, 1.0),
    }
}

pub fn run(a: &EvalArgs) -> Result<()> {
    let names = labels(a)?;
    if let Some(n) = a.agreement {
        return run_agreement(a, &names, n);
    }
    let opts = EvalOptions {
        threshold: a.threshold,
        edge_threshold: a.edge_threshold,
    };
    let report = evaluate_dirs(&a.pred, &a.scene, &opts)?;
    let other = a.compare.as_deref().map(|b| evaluate_dirs(b, &a.scene, &opts)).transpose()?;
    print_thresholds(a);
    if other.is_some() {
        println!("A: {}", names[0]);
    }
    print!("{}", report.table());
    let mut reports = vec![(names[0].as_str(), &report)];
    if let Some(b) = &other {
        println!("B: {}", names[1]);
        print!("{}", b.table());
        print!("{}", comparison_table([&names[0], &names[1]], &report, b));
        reports.push((names[1].as_str(), b));
    }
    if let Some(p) = &a.json {
        crate::io::atomic::write_atomic(p, report.json().as_bytes())
            .map_err(|e| Error::Invalid(format!("writing {}: {e}", p.display())))?;
        println!("JSON written to {}", p.display());
    }
    if let Some(p) = &a.pr_curve {
        write_pr_curve(p, &reports)?;
    }
    Ok(())
}

/// `eval --agreement N`: multi-view agreement of one or two predictions.
fn run_agreement(a: &EvalArgs, names: &[String], min_others: u32) -> Result<()> {
    use crate::eval::agreement::{AgreementParams, agreement_table, view_agreement};
    let scene = super::infer::open_scene(&a.scene)?;
    let params = AgreementParams {
        min_others,
        ..Default::default()
    };
    let gpu = crate::gpu::Gpu::new()?;
    let mut runs = vec![view_agreement(Some(gpu.clone()), &scene, &a.pred, &params)?];
    if let Some(b) = &a.compare {
        runs.push(view_agreement(Some(gpu), &scene, b, &params)?);
    }
    println!(
        "share of each view's pixels that at least {min_others} other views' depth maps confirm \
         (round trip < {} px, relative depth difference < {})",
        params.pixel, params.depth
    );
    let labels: Vec<&str> = names.iter().map(String::as_str).collect();
    print!("{}", agreement_table(&labels, &runs));
    Ok(())
}
