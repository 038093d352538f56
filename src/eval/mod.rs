//! Depth-map evaluation against ground truth.
//!
//! Over the valid ground-truth pixels of a view (mask set, GT finite and > 0):
//! * coverage: share of them with a prediction (finite and > 0);
//! * over the covered ones: MAE, share with |error| > T, and MAE split into the
//!   boundary region and the smooth rest.
//!
//! The boundary region is where the 4-neighbour Laplacian of the GT depth,
//! `|d(x−1,y) + d(x+1,y) + d(x,y−1) + d(x,y+1) − 4·d(x,y)|`, exceeds E, plus
//! every valid pixel with an invalid 4-neighbour (a discontinuity to "nothing").
//! At the image border the second difference across the border is left out
//! (so a slanted plane has a zero Laplacian everywhere).
//!
//! Totals pool pixels over views (sums of errors over sums of counts), so large
//! views weigh more than small ones.
//!
//! Where the prediction has an edge map (`edge/{id:08}.pfm`, written by the DDL
//! head), it is scored against the ground-truth discontinuities ([`edges`]).
//! [`compare`] sets two predictions of the same scene side by side.

pub mod agreement;
pub mod compare;
pub mod edges;
pub mod health;
pub mod heldout;

pub use edges::{EDGE_GT_FRACTION, EdgeMetrics, EdgeScore, edge_ground_truth};
use health::{EdgeContrast, MixtureHealth, MixtureView};

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::camera::{Camera, read_cam_file};
use crate::io::pfm::read_pfm;

/// Default T as a fraction of the reference view's `depth_max − depth_min`.
/// DTU's 8 mm over its ≈ 500–1000 mm range is ≈ 1–1.6 %; 0.5 % is stricter, a
/// few centimetres on the synthetic scenes (range ≈ 6 m), i.e. a few tenths of a
/// pixel of disparity at the rigs' baselines.
pub const DEFAULT_THRESHOLD_FRACTION: f32 = 0.005;
/// Default E as a fraction of the depth range: 1 %. Smooth surfaces of the
/// synthetic scenes (planes, r ≥ 0.18 m spheres at 4–10 m) have second
/// differences far below it; occlusion steps (≥ 0.1 m) far above.
pub const DEFAULT_EDGE_FRACTION: f32 = 0.01;

/// Thresholds of one evaluation, in depth units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Thresholds {
    /// |error| above which a pixel counts as wrong.
    pub threshold: f32,
    /// |Laplacian of GT| above which a pixel is in the boundary region.
    pub edge_threshold: f32,
}

impl Thresholds {
    /// The defaults for a depth range.
    pub fn for_range(depth_min: f32, depth_max: f32) -> Thresholds {
        let r = (depth_max - depth_min).abs();
        Thresholds {
            threshold: DEFAULT_THRESHOLD_FRACTION * r,
            edge_threshold: DEFAULT_EDGE_FRACTION * r,
        }
    }
}

/// Accumulated counts and sums; mergeable, so totals are exact pools.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DepthMetrics {
    /// Valid GT pixels.
    pub valid: u64,
    /// Valid GT pixels with a prediction.
    pub predicted: u64,
    /// Of those, |error| > threshold.
    pub above: u64,
    pub abs_err_sum: f64,
    /// Sum of (prediction − ground truth): a bias shows as a mean far from 0.
    pub signed_err_sum: f64,
    /// Valid GT pixels in the boundary region, and of them predicted.
    pub boundary_valid: u64,
    pub boundary_predicted: u64,
    pub boundary_above: u64,
    pub boundary_abs_err_sum: f64,
}

fn ratio(a: f64, b: u64) -> f64 {
    if b == 0 { f64::NAN } else { a / b as f64 }
}

impl DepthMetrics {
    pub fn merge(&mut self, o: &DepthMetrics) {
        self.valid += o.valid;
        self.predicted += o.predicted;
        self.above += o.above;
        self.abs_err_sum += o.abs_err_sum;
        self.signed_err_sum += o.signed_err_sum;
        self.boundary_valid += o.boundary_valid;
        self.boundary_predicted += o.boundary_predicted;
        self.boundary_above += o.boundary_above;
        self.boundary_abs_err_sum += o.boundary_abs_err_sum;
    }
    /// Mean |error| over predicted valid pixels (NaN when none).
    pub fn mae(&self) -> f64 {
        ratio(self.abs_err_sum, self.predicted)
    }
    /// Mean (prediction − ground truth) over predicted valid pixels: the bias.
    pub fn mean_signed(&self) -> f64 {
        ratio(self.signed_err_sum, self.predicted)
    }
    /// Share of predicted valid pixels with |error| > T.
    pub fn ratio_above(&self) -> f64 {
        ratio(self.above as f64, self.predicted)
    }
    pub fn boundary_mae(&self) -> f64 {
        ratio(self.boundary_abs_err_sum, self.boundary_predicted)
    }
    pub fn smooth_mae(&self) -> f64 {
        ratio(
            self.abs_err_sum - self.boundary_abs_err_sum,
            self.predicted - self.boundary_predicted,
        )
    }
    pub fn boundary_ratio_above(&self) -> f64 {
        ratio(self.boundary_above as f64, self.boundary_predicted)
    }
    pub fn smooth_ratio_above(&self) -> f64 {
        ratio((self.above - self.boundary_above) as f64, self.predicted - self.boundary_predicted)
    }
    /// Share of valid pixels with a prediction.
    pub fn coverage(&self) -> f64 {
        ratio(self.predicted as f64, self.valid)
    }
    /// Share of valid pixels in the boundary region.
    pub fn boundary_share(&self) -> f64 {
        ratio(self.boundary_valid as f64, self.valid)
    }
}

/// A GT pixel is valid when its mask is set (if a mask is given) and its depth is finite and > 0.
pub fn valid_pixels(gt: &[f32], mask: Option<&[bool]>) -> Vec<bool> {
    gt.iter()
        .enumerate()
        .map(|(i, &d)| d.is_finite() && d > 0.0 && mask.is_none_or(|m| m[i]))
        .collect()
}

/// The boundary region of a `w`×`h` GT map (see the module docs).
pub fn boundary_mask(gt: &[f32], valid: &[bool], w: usize, h: usize, edge_threshold: f32) -> Vec<bool> {
    assert_eq!(gt.len(), w * h);
    assert_eq!(valid.len(), w * h);
    let mut out = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if !valid[i] {
                continue;
            }
            let left = if x > 0 { Some(i - 1) } else { None };
            let right = if x + 1 < w { Some(i + 1) } else { None };
            let up = if y > 0 { Some(i - w) } else { None };
            let down = if y + 1 < h { Some(i + w) } else { None };
            if [left, right, up, down].iter().flatten().any(|&j| !valid[j]) {
                out[i] = true;
                continue;
            }
            let d = gt[i] as f64;
            let mut lap = 0f64;
            for (a, b) in [(left, right), (up, down)] {
                if let (Some(a), Some(b)) = (a, b) {
                    lap += gt[a] as f64 + gt[b] as f64 - 2.0 * d;
                }
            }
            out[i] = lap.abs() > edge_threshold as f64;
        }
    }
    out
}

/// Metrics of one predicted map against GT (all maps `w`×`h`, row-major).
pub fn evaluate_depth(pred: &[f32], gt: &[f32], mask: Option<&[bool]>, w: usize, h: usize, t: &Thresholds) -> DepthMetrics {
    assert_eq!(pred.len(), w * h, "prediction size");
    let valid = valid_pixels(gt, mask);
    let edge = boundary_mask(gt, &valid, w, h, t.edge_threshold);
    let mut m = DepthMetrics::default();
    for i in 0..w * h {
        if !valid[i] {
            continue;
        }
        m.valid += 1;
        m.boundary_valid += edge[i] as u64;
        let p = pred[i];
        if !(p.is_finite() && p > 0.0) {
            continue;
        }
        let signed = p as f64 - gt[i] as f64;
        let e = signed.abs();
        m.signed_err_sum += signed;
        let above = e > t.threshold as f64;
        m.predicted += 1;
        m.abs_err_sum += e;
        m.above += above as u64;
        if edge[i] {
            m.boundary_predicted += 1;
            m.boundary_abs_err_sum += e;
            m.boundary_above += above as u64;
        }
    }
    m
}

/// Options of a directory evaluation; `None` thresholds take the defaults of each view's range.
#[derive(Clone, Debug, Default)]
pub struct EvalOptions {
    pub threshold: Option<f32>,
    pub edge_threshold: Option<f32>,
}

#[derive(Clone, Debug)]
pub struct ViewReport {
    pub id: u32,
    pub thresholds: Thresholds,
    pub depth_min: f32,
    pub depth_max: f32,
    pub metrics: DepthMetrics,
    /// The edge map's scores, when the prediction has one.
    pub edges: Option<EdgeMetrics>,
    /// The mixture's health and the edge map's texture contrast, when the
    /// prediction has `mixture/{id:08}.exr` (the DDL head).
    pub mixture: Option<(MixtureHealth, EdgeContrast)>,
}

#[derive(Clone, Debug)]
pub struct EvalReport {
    pub views: Vec<ViewReport>,
    pub total: DepthMetrics,
    /// Edge scores pooled over the views with an edge map (`None` when none has one).
    pub edges: Option<EdgeMetrics>,
    /// Pooled mixture health and texture contrast (see [`ViewReport::mixture`]).
    pub mixture: Option<(MixtureHealth, EdgeContrast)>,
    /// GT views without a prediction file (not in the totals).
    pub missing: Vec<u32>,
}

/// Reads a mask PNG (non-zero = valid).
pub fn read_mask(path: &Path) -> Result<(usize, usize, Vec<bool>)> {
    let img = ::image::open(path)
        .map_err(|e| Error::format(path, None, format!("cannot read mask: {e}")))?
        .to_luma8();
    let (w, h) = img.dimensions();
    Ok((w as usize, h as usize, img.as_raw().iter().map(|&v| v != 0).collect()))
}

/// `SCENE/mask/{stem}.png` when it exists, which must be `w`×`h`; `None` without one.
pub fn read_view_mask(scene: &Path, stem: &str, w: usize, h: usize) -> Result<Option<Vec<bool>>> {
    let mask_path: PathBuf = scene.join("mask").join(format!("{stem}.png"));
    if !mask_path.is_file() {
        return Ok(None);
    }
    let (mw, mh, m) = read_mask(&mask_path)?;
    if (mw, mh) != (w, h) {
        return Err(Error::format(&mask_path, None, format!("mask is {mw}x{mh}, depth {w}x{h}")));
    }
    Ok(Some(m))
}

fn gt_ids(scene: &Path) -> Result<Vec<u32>> {
    let dir = scene.join("depth_gt");
    let rd = std::fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))?;
    let mut ids = Vec::new();
    for e in rd {
        let e = e.map_err(|e| Error::io(&dir, e))?;
        let name = e.file_name().to_string_lossy().to_string();
        if let Some(stem) = name.strip_suffix(".pfm")
            && let Ok(id) = stem.parse::<u32>()
        {
            ids.push(id);
        }
    }
    ids.sort_unstable();
    if ids.is_empty() {
        return Err(Error::Invalid(format!("{}: no depth_gt/{{id:08}}.pfm files", scene.display())));
    }
    Ok(ids)
}

/// Evaluates `PRED/depth_est/{id:08}.pfm` against `SCENE/depth_gt/{id:08}.pfm`
/// (and `SCENE/mask/{id:08}.png` when present) for every GT view.
pub fn evaluate_dirs(pred: &Path, scene: &Path, opts: &EvalOptions) -> Result<EvalReport> {
    let mut report = EvalReport {
        views: vec![],
        total: DepthMetrics::default(),
        edges: None,
        mixture: None,
        missing: vec![],
    };
    for id in gt_ids(scene)? {
        let Some(view) = evaluate_view(pred, scene, id, opts)? else {
            report.missing.push(id);
            continue;
        };
        report.total.merge(&view.metrics);
        if let Some(e) = &view.edges {
            report.edges.get_or_insert_with(EdgeMetrics::default).merge(e);
        }
        if let Some((hl, c)) = &view.mixture {
            let pool = report.mixture.get_or_insert_with(Default::default);
            pool.0.merge(hl);
            pool.1.merge(c);
        }
        report.views.push(view);
    }
    if report.views.is_empty() {
        return Err(Error::Invalid(format!(
            "no prediction in {}/depth_est matches a ground-truth view of {}",
            pred.display(),
            scene.display()
        )));
    }
    Ok(report)
}

/// A view's ground truth at its resolution: depth, optional mask and camera.
#[derive(Clone, Copy)]
struct GroundTruth<'a> {
    depth: &'a [f32],
    mask: Option<&'a [bool]>,
    w: usize,
    h: usize,
    cam: &'a Camera,
}

/// The report of view `id`, or `None` when the prediction has no depth map for it.
fn evaluate_view(pred: &Path, scene: &Path, id: u32, opts: &EvalOptions) -> Result<Option<ViewReport>> {
    let stem = format!("{id:08}");
    let pred_path = pred.join("depth_est").join(format!("{stem}.pfm"));
    if !pred_path.is_file() {
        return Ok(None);
    }
    let gt_path = scene.join("depth_gt").join(format!("{stem}.pfm"));
    let (w, h, gt) = read_pfm(&gt_path)?;
    let (pw, ph, pd) = read_pfm(&pred_path)?;
    if (pw, ph) != (w, h) {
        return Err(Error::format(
            &pred_path,
            None,
            format!("prediction is {pw}x{ph}, ground truth {} is {w}x{h}", gt_path.display()),
        ));
    }
    let mask = read_view_mask(scene, &stem, w, h)?;
    let cam = read_cam_file(&scene.join("cams").join(format!("{stem}_cam.txt")))?;
    let d = Thresholds::for_range(cam.depth_min, cam.depth_max);
    let t = Thresholds {
        threshold: opts.threshold.unwrap_or(d.threshold),
        edge_threshold: opts.edge_threshold.unwrap_or(d.edge_threshold),
    };
    let truth = GroundTruth {
        depth: &gt,
        mask: mask.as_deref(),
        w,
        h,
        cam: &cam,
    };
    let metrics = evaluate_depth(&pd, &gt, mask.as_deref(), w, h, &t);
    let edges = evaluate_edge_file(&pred.join("edge").join(format!("{stem}.pfm")), &truth)?;
    let mixture = evaluate_mixture_file(pred, scene, id, &pd, &truth)?;
    Ok(Some(ViewReport {
        id,
        thresholds: t,
        depth_min: cam.depth_min,
        depth_max: cam.depth_max,
        metrics,
        edges,
        mixture,
    }))
}

/// The mixture's health and the texture contrast of view `id` when the prediction
/// has `mixture/{id:08}.exr`; the contrast needs the scene's image at the
/// ground truth's size (otherwise the view has no mixture report).
fn evaluate_mixture_file(
    pred: &Path,
    scene: &Path,
    id: u32,
    depth: &[f32],
    truth: &GroundTruth,
) -> Result<Option<(MixtureHealth, EdgeContrast)>> {
    let GroundTruth {
        depth: gt,
        mask,
        w,
        h,
        cam,
    } = *truth;
    let path = pred.join("mixture").join(format!("{id:08}.exr"));
    if !path.is_file() {
        return Ok(None);
    }
    let ((mw, mh), channels) = crate::io::exr_io::read_exr_channels(&path)?;
    if (mw, mh) != (w, h) {
        return Err(Error::format(&path, None, format!("mixture is {mw}x{mh}, ground truth is {w}x{h}")));
    }
    let ch = |name: &str| -> Result<&[f32]> {
        channels.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_slice()).ok_or_else(|| {
            Error::format(
                &path,
                None,
                format!("no `{name}` channel (expected mu0, mu1, sigma0, sigma1, pi0, edge)"),
            )
        })
    };
    let (image, _) = crate::io::scene::Scene::open(scene)?.load_network_image(id, None)?;
    if image.shape != [3, h, w] {
        return Ok(None);
    }
    let valid = valid_pixels(gt, mask);
    let span = (cam.depth_max - cam.depth_min).abs();
    let m = MixtureView {
        mu0: ch("mu0")?,
        mu1: ch("mu1")?,
        sigma0: ch("sigma0")?,
        sigma1: ch("sigma1")?,
        pi0: ch("pi0")?,
        depth,
    };
    let health = MixtureHealth::of_view(&m, gt, &valid, w, h, span);
    let contrast = EdgeContrast::of_view(ch("edge")?, &image.data, gt, &valid, w, h, span);
    Ok(Some((health, contrast)))
}

/// Scores `path` (an edge-probability PFM) when it exists, against the edge ground
/// truth of `gt` with τ = [`EDGE_GT_FRACTION`] of the camera's depth range.
fn evaluate_edge_file(path: &Path, truth: &GroundTruth) -> Result<Option<EdgeMetrics>> {
    let GroundTruth {
        depth: gt,
        mask,
        w,
        h,
        cam,
    } = *truth;
    if !path.is_file() {
        return Ok(None);
    }
    let (ew, eh, edge) = read_pfm(path)?;
    if (ew, eh) != (w, h) {
        return Err(Error::format(path, None, format!("edge map is {ew}x{eh}, ground truth is {w}x{h}")));
    }
    let tau = EDGE_GT_FRACTION * (cam.depth_max - cam.depth_min).abs();
    let gt_edge = edge_ground_truth(gt, w, h, tau);
    Ok(Some(EdgeMetrics::of_view(&edge, &gt_edge, &valid_pixels(gt, mask))))
}

fn pct(x: f64) -> String {
    if x.is_nan() { "-".into() } else { format!("{:.2}", 100.0 * x) }
}

fn num(x: f64) -> String {
    if x.is_nan() { "-".into() } else { format!("{x:.4}") }
}

impl EvalReport {
    /// A plain-text table, thresholds stated.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let row = |s: &mut String, name: &str, m: &DepthMetrics, t: Option<&Thresholds>| {
            let th = t
                .map(|t| format!("{:>8.4} {:>8.4}", t.threshold, t.edge_threshold))
                .unwrap_or_else(|| format!("{:>8} {:>8}", "", ""));
            writeln!(
                s,
                "{name:>6} {th} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7}",
                num(m.mae()),
                num(m.mean_signed()),
                pct(m.ratio_above()),
                num(m.boundary_mae()),
                num(m.smooth_mae()),
                pct(m.boundary_share()),
                pct(m.coverage()),
                m.valid
            )
            .unwrap();
        };
        writeln!(
            s,
            "{:>6} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7}",
            "view", "T", "E", "MAE", "bias", ">T %", "MAE_bd", "MAE_sm", "bd %", "cover %", "valid"
        )
        .unwrap();
        for v in &self.views {
            row(&mut s, &v.id.to_string(), &v.metrics, Some(&v.thresholds));
        }
        row(&mut s, "total", &self.total, None);
        if !self.missing.is_empty() {
            writeln!(s, "no prediction for views {:?} (not in the total)", self.missing).unwrap();
        }
        if self.edges.is_some() {
            s.push_str(&self.edge_table());
        }
        if let Some((hl, c)) = &self.mixture {
            writeln!(
                s,
                "edge map: texture contrast {:.2} (mean edge value on depth edges / on strong image edges 4+ px from them)\nmixture: {}",
                c.contrast(),
                hl.summary()
            )
            .unwrap();
        }
        s
    }

    /// The edge map's precision, recall and F1 at 0.5 per view and pooled.
    pub fn edge_table(&self) -> String {
        let mut s = String::new();
        writeln!(
            s,
            "edge map vs GT discontinuities (SPEC 7.2, tau = {} % of the depth range), edge = p >= {}:",
            100.0 * EDGE_GT_FRACTION,
            edges::EDGE_THRESHOLD
        )
        .unwrap();
        writeln!(
            s,
            "{:>6} {:>9} {:>9} {:>9} {:>9} {:>12}",
            "view", "precision", "recall", "F1", "GT edge %", "best F1 @ p"
        )
        .unwrap();
        let row = |s: &mut String, name: &str, e: &EdgeMetrics| {
            let (sc, best) = (e.score(), e.best_f1());
            let share = ratio(e.gt_edges() as f64, e.pixels());
            writeln!(
                s,
                "{name:>6} {:>9} {:>9} {:>9} {:>9} {:>7} @ {:.2}",
                num(sc.precision),
                num(sc.recall),
                num(sc.f1),
                pct(share),
                num(best.f1),
                best.threshold
            )
            .unwrap();
        };
        for v in &self.views {
            if let Some(e) = &v.edges {
                row(&mut s, &v.id.to_string(), e);
            }
        }
        if let Some(e) = &self.edges {
            row(&mut s, "total", e);
        }
        s
    }

    /// The report as JSON.
    pub fn json(&self) -> String {
        fn f(x: f64) -> String {
            if x.is_finite() { format!("{x}") } else { "null".into() }
        }
        fn m(x: &DepthMetrics) -> String {
            format!(
                "{{\"mae\": {}, \"mean_signed_error\": {}, \"ratio_above_threshold\": {}, \"mae_boundary\": {}, \"mae_smooth\": {}, \"ratio_above_threshold_boundary\": {}, \"ratio_above_threshold_smooth\": {}, \"coverage\": {}, \"boundary_share\": {}, \"valid_pixels\": {}, \"predicted_pixels\": {}, \"boundary_pixels\": {}}}",
                f(x.mae()),
                f(x.mean_signed()),
                f(x.ratio_above()),
                f(x.boundary_mae()),
                f(x.smooth_mae()),
                f(x.boundary_ratio_above()),
                f(x.smooth_ratio_above()),
                f(x.coverage()),
                f(x.boundary_share()),
                x.valid,
                x.predicted,
                x.boundary_valid
            )
        }
        fn e(x: &Option<EdgeMetrics>, curve: bool) -> String {
            let Some(x) = x else { return "null".into() };
            let (sc, best) = (x.score(), x.best_f1());
            let mut out = format!(
                "{{\"threshold\": {}, \"precision\": {}, \"recall\": {}, \"f1\": {}, \"best_f1\": {}, \"best_f1_threshold\": {}, \"gt_edge_pixels\": {}, \"pixels\": {}",
                sc.threshold,
                f(sc.precision),
                f(sc.recall),
                f(sc.f1),
                f(best.f1),
                best.threshold,
                x.gt_edges(),
                x.pixels()
            );
            if curve {
                let pts: Vec<String> = x.pr_curve().iter().map(|(r, p)| format!("[{}, {}]", f(*r), f(*p))).collect();
                out.push_str(&format!(", \"pr_curve_recall_precision\": [{}]", pts.join(", ")));
            }
            out.push('}');
            out
        }
        let views: Vec<String> = self
            .views
            .iter()
            .map(|v| {
                format!(
                    "    {{\"id\": {}, \"threshold\": {}, \"edge_threshold\": {}, \"depth_min\": {}, \"depth_max\": {}, \"metrics\": {}, \"edges\": {}}}",
                    v.id,
                    f(v.thresholds.threshold as f64),
                    f(v.thresholds.edge_threshold as f64),
                    f(v.depth_min as f64),
                    f(v.depth_max as f64),
                    m(&v.metrics),
                    e(&v.edges, false)
                )
            })
            .collect();
        format!(
            "{{\n  \"threshold_fraction_default\": {},\n  \"edge_threshold_fraction_default\": {},\n  \"edge_gt_fraction\": {},\n  \"views\": [\n{}\n  ],\n  \"total\": {},\n  \"edges\": {},\n  \"missing\": {:?}\n}}\n",
            DEFAULT_THRESHOLD_FRACTION,
            DEFAULT_EDGE_FRACTION,
            EDGE_GT_FRACTION,
            views.join(",\n"),
            m(&self.total),
            e(&self.edges, true),
            self.missing
        )
    }
}
