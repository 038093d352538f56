//! The held-out comparison of the README: the trained DDL head against PatchmatchNet's
//! refinement on synthetic scenes training never saw (seeds 1000 and up), same backbone
//! weights, same views and sources.
//!
//! ```sh
//! cargo run --release --example heldout -- --seeds 1000-1009 --sizes 320x240,640x480 \
//!     --views 6 --data data/heldout --out docs/heldout
//! ```
//!
//! Writes `OUT/results.md` (per-scene and pooled tables), `OUT/results.json`,
//! `OUT/pr_curve_{size}.png` (the edge map's precision-recall curve) and
//! `OUT/edge_figure.png` (a crop at a depth edge: input, ground truth, both depths and
//! their errors, the edge map, σ, the mode map and both modes).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use clap::Parser;
use ddlmvs::cli::eval::precision_recall_chart;
use ddlmvs::engine::{Engine, EngineConfig, ViewResult};
use ddlmvs::eval::heldout::{EngineScores, ViewTruth, compare_engines};
use ddlmvs::eval::{EDGE_GT_FRACTION, edge_ground_truth};
use ddlmvs::gpu::Gpu;
use ddlmvs::io::image::write_png_atomic;
use ddlmvs::model::{HeadKind, Weights};
use ddlmvs::plot::{Tile, false_colour, render_panel, write_xy_chart_png};
use ddlmvs::synth::{SynthParams, render_scene};

#[derive(Parser, Debug)]
struct Args {
    /// Held-out seeds (1000 and above), e.g. `1000-1009` or `1000,1003`.
    #[arg(long, default_value = "1000-1009")]
    seeds: String,
    /// Image sizes WxH, comma-separated.
    #[arg(long, default_value = "320x240,640x480")]
    sizes: String,
    #[arg(long, default_value_t = 6)]
    views: usize,
    #[arg(long, default_value_t = 4)]
    src_views: usize,
    /// DDL-MVS weights (default: the bundled trained weights).
    #[arg(long)]
    ddl_weights: Option<PathBuf>,
    /// Where the scenes are rendered (kept for reuse).
    #[arg(long, default_value = "data/heldout")]
    data: PathBuf,
    #[arg(long, default_value = "docs/heldout")]
    out: PathBuf,
}

fn parse_seeds(s: &str) -> Result<Vec<u64>, String> {
    let mut out = Vec::new();
    for part in s.split(',') {
        let (a, b) = part.split_once('-').unwrap_or((part, part));
        let (a, b): (u64, u64) = (
            a.trim().parse().map_err(|_| format!("bad seed `{part}`"))?,
            b.trim().parse().map_err(|_| format!("bad seed `{part}`"))?,
        );
        out.extend(a..=b);
    }
    if let Some(s) = out.iter().find(|s| **s < 1000) {
        return Err(format!("seed {s} is not held out (held-out seeds are 1000 and above)"));
    }
    Ok(out)
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s.split_once('x').ok_or(format!("bad size `{s}` (WxH)"))?;
    Ok((
        w.parse().map_err(|_| format!("bad size `{s}`"))?,
        h.parse().map_err(|_| format!("bad size `{s}`"))?,
    ))
}

/// One scene's scores, per engine: PatchmatchNet (its default control flow),
/// PatchmatchNet with the DDL backbone's control flow, DDL.
struct SceneRow {
    seed: u64,
    size: (usize, usize),
    scores: Vec<EngineScores>,
}

/// The crop to show: the `S`×`S` window of the first 640×480 view where the DDL head's
/// boundary error falls most below PatchmatchNet's.
const S: usize = 96;

struct Figure {
    gain: f64,
    tiles: Vec<(String, Vec<u8>)>,
    caption: String,
}

fn crop(v: &[f32], w: usize, x0: usize, y0: usize) -> Vec<f32> {
    (0..S * S).map(|i| v[(y0 + i / S) * w + x0 + i % S]).collect()
}

fn candidate(truth: &ViewTruth, image: &[u8], r: &[ViewResult], seed: u64) -> Option<Figure> {
    let (w, h) = (truth.width, truth.height);
    let m = r[2].mixture.as_ref()?;
    let tau = EDGE_GT_FRACTION * (truth.depth_range.1 - truth.depth_range.0);
    let gt_edge = edge_ground_truth(&truth.depth, w, h, tau);
    let gain_px: Vec<f64> = (0..w * h)
        .map(|i| {
            let g = truth.depth[i] as f64;
            if g <= 0.0 || g.is_nan() || !gt_edge[i] {
                return 0.0;
            }
            (r[0].depth.data[i] as f64 - g).abs() - (r[2].depth.data[i] as f64 - g).abs()
        })
        .collect();
    let mut best = (f64::NEG_INFINITY, 0, 0);
    for y0 in (0..=h - S).step_by(16) {
        for x0 in (0..=w - S).step_by(16) {
            let g: f64 = (0..S * S).map(|i| gain_px[(y0 + i / S) * w + x0 + i % S]).sum();
            if g > best.0 {
                best = (g, x0, y0);
            }
        }
    }
    let (gain, x0, y0) = best;
    let gt = crop(&truth.depth, w, x0, y0);
    let (lo, hi) = gt
        .iter()
        .filter(|v| **v > 0.0)
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
    let depth = |v: &[f32]| false_colour(&crop(v, w, x0, y0), lo, hi);
    let err = |v: &[f32]| {
        let e: Vec<f32> = crop(v, w, x0, y0).iter().zip(&gt).map(|(p, g)| (p - g).abs()).collect();
        false_colour(&e, 0.0, 0.25 * (hi - lo).max(1e-3))
    };
    let rgb: Vec<u8> = (0..S * S)
        .flat_map(|i| {
            let k = 3 * ((y0 + i / S) * w + x0 + i % S);
            [image[k], image[k + 1], image[k + 2]]
        })
        .collect();
    let sigma: Vec<f32> = (0..w * h)
        .map(|i| {
            if m.mode_mask.data[i] > 0.5 {
                m.sigma0.data[i]
            } else {
                m.sigma1.data[i]
            }
        })
        .collect();
    let gt_edges: Vec<f32> = crop(&gt_edge.iter().map(|&b| b as u8 as f32).collect::<Vec<_>>(), w, x0, y0);
    let smax = crop(&sigma, w, x0, y0).into_iter().fold(0f32, f32::max).max(1e-3);
    let tiles = vec![
        ("input".to_string(), rgb),
        ("ground truth".to_string(), depth(&truth.depth)),
        ("PatchmatchNet".to_string(), depth(&r[0].depth.data)),
        ("DDL (ours)".to_string(), depth(&r[2].depth.data)),
        ("|error| PatchmatchNet".to_string(), err(&r[0].depth.data)),
        ("|error| DDL".to_string(), err(&r[2].depth.data)),
        ("edge map".to_string(), false_colour(&crop(&m.edge.data, w, x0, y0), 0.0, 1.0)),
        ("GT edges".to_string(), false_colour(&gt_edges, 0.0, 1.0)),
        (format!("sigma (0..{smax:.2})"), false_colour(&crop(&sigma, w, x0, y0), 0.0, smax)),
        (
            "mode (0 / 1)".to_string(),
            false_colour(&crop(&m.mode_mask.data, w, x0, y0), 0.0, 1.0),
        ),
        ("mode 0 (mu0)".to_string(), depth(&m.mu0.data)),
        ("mode 1 (mu1)".to_string(), depth(&m.mu1.data)),
    ];
    let caption = format!(
        "seed {seed} view {} ({w}x{h}), crop x {x0}..{} y {y0}..{}: depth colours {lo:.2}..{hi:.2} m, errors 0..{:.2} m",
        truth.id,
        x0 + S,
        y0 + S,
        0.25 * (hi - lo)
    );
    Some(Figure { gain, tiles, caption })
}

fn pct(a: f64, b: f64) -> String {
    format!("{:+.1} %", 100.0 * (b - a) / a)
}

fn table(rows: &[SceneRow]) -> String {
    let mut s = String::new();
    s.push_str("| scene | size | MAE PM | MAE PM (prop. off) | MAE DDL | change | boundary PM | boundary DDL | change | smooth PM | smooth DDL | >T PM | >T DDL | edge F1 @ 0.5 | best edge F1 |\n");
    s.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    let mut line = |name: String, size: String, sc: &[EngineScores]| {
        let (p, o, d) = (&sc[0].depth, &sc[1].depth, &sc[2].depth);
        let e = sc[2].edges.as_ref();
        writeln!(
            s,
            "| {name} | {size} | {:.4} | {:.4} | {:.4} | {} | {:.3} | {:.3} | {} | {:.4} | {:.4} | {:.1} % | {:.1} % | {} | {} |",
            p.mae(),
            o.mae(),
            d.mae(),
            pct(p.mae(), d.mae()),
            p.boundary_mae(),
            d.boundary_mae(),
            pct(p.boundary_mae(), d.boundary_mae()),
            p.smooth_mae(),
            d.smooth_mae(),
            100.0 * p.ratio_above(),
            100.0 * d.ratio_above(),
            e.map(|e| format!("{:.3}", e.score().f1)).unwrap_or("-".into()),
            e.map(|e| {
                let b = e.best_f1();
                format!("{:.3} @ {:.2}", b.f1, b.threshold)
            })
            .unwrap_or("-".into()),
        )
        .unwrap();
    };
    let sizes: Vec<(usize, usize)> = rows.iter().map(|r| r.size).fold(Vec::new(), |mut v, s| {
        if !v.contains(&s) {
            v.push(s)
        }
        v
    });
    for size in &sizes {
        let mut pooled = vec![EngineScores::default(); 3];
        for r in rows.iter().filter(|r| r.size == *size) {
            line(format!("{}", r.seed), format!("{}x{}", size.0, size.1), &r.scores);
            for (p, x) in pooled.iter_mut().zip(&r.scores) {
                p.merge(x);
            }
        }
        line("**pooled**".into(), format!("**{}x{}**", size.0, size.1), &pooled);
    }
    s
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a = Args::parse();
    let seeds = parse_seeds(&a.seeds)?;
    let sizes: Vec<(usize, usize)> = a.sizes.split(',').map(parse_size).collect::<Result<_, _>>()?;
    std::fs::create_dir_all(&a.out)?;
    let gpu: Arc<Gpu> = Gpu::new()?;
    let pm_w = Weights::bundled_patchmatchnet()?;
    let ddl_w = Weights::load_for_head(a.ddl_weights.as_deref(), Some(HeadKind::Ddl))?;
    // `stage3_propagation: None` follows the head's model
    let engine = |weights: &Weights, head: HeadKind, stage3_propagation: Option<bool>| {
        let config = EngineConfig {
            head: Some(head),
            stage3_propagation,
            ..Default::default()
        };
        Engine::with_gpu(gpu.clone(), weights, config)
    };
    let pm = engine(&pm_w, HeadKind::PatchmatchNet, None)?;
    let pm_off = engine(&pm_w, HeadKind::PatchmatchNet, Some(false))?;
    let ddl = engine(&ddl_w, HeadKind::Ddl, None)?;
    let engines = [&pm, &pm_off, &ddl];
    let mut rows = Vec::new();
    let mut figure: Option<Figure> = None;
    let t0 = std::time::Instant::now();
    for &(w, h) in &sizes {
        for &seed in &seeds {
            let dir = a.data.join(format!("{w}x{h}")).join(format!("s{seed}"));
            let scene = render_scene(
                &gpu,
                &SynthParams {
                    seed,
                    views: a.views,
                    width: w,
                    height: h,
                    lighting_changes: true,
                    ..Default::default()
                },
            )?;
            if !dir.join("pair.txt").is_file() {
                scene.write_mvsnet(&dir)?;
            }
            let mut on_view = |truth: &ViewTruth, r: &[ViewResult]| -> ddlmvs::error::Result<()> {
                if w == 640
                    && let Some(f) = candidate(truth, &scene.images[truth.id as usize], r, seed)
                    && figure.as_ref().is_none_or(|b| f.gain > b.gain)
                {
                    figure = Some(f);
                }
                Ok(())
            };
            let scores = compare_engines(&engines, &dir, a.src_views, &mut on_view)?;
            let (p, d) = (&scores[0].depth, &scores[2].depth);
            eprintln!(
                "{w}x{h} seed {seed}: MAE {:.4} -> {:.4} ({}), boundary {:.3} -> {:.3} ({}) [{:.0} s]",
                p.mae(),
                d.mae(),
                pct(p.mae(), d.mae()),
                p.boundary_mae(),
                d.boundary_mae(),
                pct(p.boundary_mae(), d.boundary_mae()),
                t0.elapsed().as_secs_f64()
            );
            rows.push(SceneRow {
                seed,
                size: (w, h),
                scores,
            });
        }
    }
    let md = format!(
        "Held-out synthetic scenes (seeds {}, {} views each, up to {} sources, lighting changes), device {}.\n\
         PM = PatchmatchNet's refinement with its default control flow; PM (prop. off) = the same with stage-3 first-iteration \
         propagation off, the backbone the DDL head was trained on and runs with. MAE in metres; boundary/smooth: SPEC `eval` regions \
         (|Laplacian of GT| > 1 % of the depth range); >T: |error| > 0.5 % of the range; edge F1 against SPEC 7.2's discontinuities (τ = 1 % of the range).\n\n{}",
        a.seeds,
        a.views,
        a.src_views,
        gpu.adapter_name,
        table(&rows)
    );
    std::fs::write(a.out.join("results.md"), &md)?;
    print!("{md}");
    write_json(&a.out.join("results.json"), &rows)?;
    for &(w, h) in &sizes {
        let mut e = EngineScores::default();
        for r in rows.iter().filter(|r| r.size == (w, h)) {
            e.merge(&r.scores[2]);
        }
        if let Some(e) = e.edges {
            let sc = e.score();
            let curve = e.pr_curve();
            let name = format!("DDL edge map, {w}x{h} (F1 {:.3} at 0.5)", sc.f1);
            let at = [(sc.recall, sc.precision)];
            let chart = precision_recall_chart("Edge map vs GT discontinuities (held out)", "recall");
            write_xy_chart_png(
                &a.out.join(format!("pr_curve_{w}x{h}.png")),
                &chart,
                &[(&name, &curve), ("threshold 0.5", &at)],
                700,
                560,
            )?;
        }
    }
    if let Some(f) = figure {
        let tiles: Vec<Tile> = f
            .tiles
            .iter()
            .map(|(c, rgb)| Tile {
                caption: c,
                width: S,
                height: S,
                rgb,
            })
            .collect();
        let (pw, ph, px) = render_panel("DDL head at a depth edge (held out)", &tiles, 4, 2)?;
        write_png_atomic(&a.out.join("edge_figure.png"), pw, ph, &px)?;
        std::fs::write(
            a.out.join("edge_figure.txt"),
            format!(
                "{}\nchosen as the crop where the DDL head's boundary error falls most below PatchmatchNet's\n",
                f.caption
            ),
        )?;
    }
    eprintln!("written to {} in {:.0} s", a.out.display(), t0.elapsed().as_secs_f64());
    Ok(())
}

fn write_json(path: &Path, rows: &[SceneRow]) -> std::io::Result<()> {
    let mut s = String::from("[\n");
    for (i, r) in rows.iter().enumerate() {
        let e = |k: usize| {
            let d = &r.scores[k].depth;
            format!(
                "{{\"mae\": {}, \"boundary_mae\": {}, \"smooth_mae\": {}, \"ratio_above\": {}, \"predicted_pixels\": {}, \"boundary_pixels\": {}}}",
                d.mae(),
                d.boundary_mae(),
                d.smooth_mae(),
                d.ratio_above(),
                d.predicted,
                d.boundary_predicted
            )
        };
        let f1 = r.scores[2].edges.as_ref().map(|e| e.score().f1).unwrap_or(f64::NAN);
        writeln!(
            s,
            "  {{\"seed\": {}, \"width\": {}, \"height\": {}, \"pm\": {}, \"pm_prop_off\": {}, \"ddl\": {}, \"ddl_edge_f1\": {}}}{}",
            r.seed,
            r.size.0,
            r.size.1,
            e(0),
            e(1),
            e(2),
            if f1.is_finite() { f1.to_string() } else { "null".into() },
            if i + 1 < rows.len() { "," } else { "" }
        )
        .unwrap();
    }
    s.push_str("]\n");
    std::fs::write(path, s)
}
