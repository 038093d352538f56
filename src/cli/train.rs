//! `ddlmvs train`: trains the DDL head on scenes with ground truth.

use std::path::PathBuf;

use indicatif::{ProgressBar, ProgressStyle};

use crate::cli::synth::parse_size;
use crate::error::{Error, Result};
use crate::train::full_trainer::Freeze;
use crate::train::loss::{LossConfig, LossTerms};
use crate::train::trainer::{Event, TrainOptions, train};
use crate::train::validate::Validation;

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Training scenes (MVSNet layout with depth_gt/, e.g. from `ddlmvs synth`).
    #[arg(required_unless_present = "real")]
    pub scenes: Vec<PathBuf>,
    /// Scenes of real photographs with ground truth for some views (e.g. the Middlebury
    /// layout: depth_gt/ for views 1 and 5); views without it serve only as sources.
    #[arg(long, num_args = 1..)]
    pub real: Vec<PathBuf>,
    /// Share of the crops taken from the --real scenes when synthetic scenes are given too.
    #[arg(long, default_value_t = 0.5)]
    pub real_share: f32,
    /// Backbone weights: PatchmatchNet's checkpoint, whose refinement front end starts the head
    /// (default: the bundled PatchmatchNet weights, params_000007, compiled into the binary).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Output folder: checkpoints, cache/, loss.jsonl, loss_curve.png, metrics.jsonl, ddlmvs.safetensors.
    #[arg(long)]
    pub out: PathBuf,
    /// Total number of steps (a resumed run continues up to it).
    #[arg(long, default_value_t = 1000)]
    pub steps: u64,
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Crop size HxW (multiples of 8), e.g. 128x160.
    #[arg(long, default_value = "128x160")]
    pub crop: String,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f32,
    /// Steps after which the learning rate halves, comma-separated (e.g. 6500,7300).
    #[arg(long, value_delimiter = ',')]
    pub lr_milestones: Vec<u64>,
    /// Seed of the head's initialisation and of the crop sampling.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Validation scenes (with depth_gt/), evaluated every --val-every steps.
    #[arg(long, num_args = 1..)]
    pub val: Vec<PathBuf>,
    #[arg(long, default_value_t = 250)]
    pub val_every: u64,
    #[arg(long, default_value_t = 100)]
    pub checkpoint_every: u64,
    /// Checkpoints kept in OUT (older ones are deleted).
    #[arg(long, default_value_t = 3)]
    pub keep_checkpoints: usize,
    /// Continue from the latest checkpoint in this folder (or this checkpoint file).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Source views per reference view for the backbone.
    #[arg(long, default_value_t = 4)]
    pub src_views: usize,
    /// No random horizontal flips.
    #[arg(long)]
    pub no_flip: bool,
    /// Factor of the edge loss on ground-truth edge pixels (1: the paper's loss;
    /// about 7 % of the pixels are edges).
    #[arg(long, default_value_t = 1.0)]
    pub edge_pos_weight: f32,
    /// Weight of a term beyond the paper's loss: the mixture's NLL at the other
    /// surface where a 5x5 window holds a depth step (0: off), against the two
    /// modes collapsing into one.
    #[arg(long, default_value_t = 0.0)]
    pub surface_weight: f32,
    /// Train the whole network end to end (FeatureNet, the three PatchMatch stages
    /// and the head, with every stage's and iteration's depth term), from a whole
    /// DDL-MVS model (`--weights`; default: the bundled one). Crops must be
    /// multiples of 16.
    #[arg(long)]
    pub full: bool,
    /// With `--full`: what stays fixed, BatchNorm running statistics included (`none`, `featurenet`, or `backbone`: only the head learns).
    #[arg(long, value_parser = ["none", "featurenet", "backbone"], default_value = "none")]
    pub freeze: String,
}

pub fn run(a: &TrainArgs) -> Result<()> {
    let opts = options(a)?;
    let mut progress = Progress::new(opts.steps);
    let path = train(&opts, &mut |e| progress.report(e));
    progress.bar.finish_and_clear();
    let path = path?;
    let what = match opts.full {
        Some(Freeze::Nothing) => "the whole DDL-MVS network, trained end to end",
        Some(Freeze::FeatureNet) => "the whole DDL-MVS network, trained with FeatureNet frozen",
        Some(Freeze::Backbone) => "the whole DDL-MVS network, only its head trained",
        None => "backbone + trained DDL head",
    };
    println!(
        "wrote {} ({what}; `ddlmvs infer --weights {}` uses it)",
        path.display(),
        path.display()
    );
    Ok(())
}

/// The training options the arguments give.
fn options(a: &TrainArgs) -> Result<TrainOptions> {
    if !a.full && a.freeze != "none" {
        return Err(Error::Invalid(format!(
            "--freeze {} goes with --full (without it only the head trains)",
            a.freeze
        )));
    }
    // `--crop HxW`: height first, as the issue writes it
    let (h, w) = parse_size(&a.crop)?;
    Ok(TrainOptions {
        scenes: a.scenes.clone(),
        real: a.real.clone(),
        real_share: a.real_share,
        val: a.val.clone(),
        weights: a.weights.clone(),
        out: a.out.clone(),
        steps: a.steps,
        batch: a.batch,
        crop: (h, w),
        lr: a.lr,
        lr_milestones: a.lr_milestones.clone(),
        seed: a.seed,
        resume: a.resume.clone(),
        src_views: a.src_views,
        val_every: a.val_every,
        checkpoint_every: a.checkpoint_every,
        keep_checkpoints: a.keep_checkpoints.max(1),
        flip: !a.no_flip,
        loss: LossConfig {
            edge_pos: a.edge_pos_weight,
            w_surfaces: a.surface_weight,
            ..LossConfig::default()
        },
        full: a.full.then_some(match a.freeze.as_str() {
            "featurenet" => Freeze::FeatureNet,
            "backbone" => Freeze::Backbone,
            _ => Freeze::Nothing,
        }),
    })
}

/// The progress bar and, without a terminal (a log file, a background run), plain
/// lines instead: at most one every 30 s.
struct Progress {
    bar: ProgressBar,
    plain: bool,
    last_line: std::time::Instant,
    /// Steps per second, smoothed.
    rate: f64,
    steps: u64,
}

impl Progress {
    fn new(steps: u64) -> Progress {
        use std::io::IsTerminal;
        let bar = ProgressBar::new(0);
        bar.set_style(ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} {msg}").unwrap());
        Progress {
            bar,
            plain: !std::io::stderr().is_terminal(),
            last_line: std::time::Instant::now() - std::time::Duration::from_secs(60),
            rate: 0.0,
            steps,
        }
    }

    fn report(&mut self, e: Event) {
        let bar = &self.bar;
        match e {
            Event::Cache(scene, done, total, cached) => {
                let how = if cached { "cached" } else { "computed" };
                bar.set_length(total as u64);
                bar.set_position(done as u64);
                bar.set_message(format!("backbone {} ({how})", scene.display()));
                if self.plain && done == total {
                    eprintln!("backbone maps of {} ready ({total} views, {how})", scene.display());
                }
            }
            Event::Start { from, to, views, params } => {
                bar.suspend(|| eprintln!("training {params} parameters on {views} views, steps {} to {to}", from + 1));
                bar.set_style(ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} eta {eta} {msg}").unwrap());
                bar.set_length(to);
                bar.set_position(from);
            }
            Event::Step { step, terms: t, seconds } => self.step(step, t, seconds),
            Event::Validation { step, v } => bar.suspend(|| eprintln!("{}", validation_lines(step, v))),
            Event::Compiled(c) => bar.suspend(|| eprintln!("{c}")),
            Event::Checkpoint(p) => bar.set_message(format!("checkpoint {}", p.display())),
        }
    }

    fn step(&mut self, step: u64, t: &LossTerms, seconds: f64) {
        self.rate = if self.rate == 0.0 {
            1.0 / seconds
        } else {
            0.9 * self.rate + 0.1 / seconds
        };
        let rate = self.rate;
        self.bar.set_position(step);
        // the other-surface term is named only where it is on
        let surf = if t.surfaces != 0.0 {
            format!(" surfaces {:.4}", t.surfaces)
        } else {
            String::new()
        };
        let msg = format!(
            "loss {:.4} (depth {:.4} smooth {:.4} edge {:.4} bimodal {:.4}{surf}) {rate:.2} steps/s",
            t.total, t.depth, t.smooth, t.edge, t.bimodal
        );
        if self.plain && (self.last_line.elapsed().as_secs() >= 30 || step == self.steps) {
            let left = (self.steps - step) as f64 / rate.max(1e-9);
            eprintln!("step {step}/{}: {msg}, {:.0} min left", self.steps, left / 60.0);
            self.last_line = std::time::Instant::now();
        }
        self.bar.set_message(msg);
    }
}

/// The two lines a validation prints.
fn validation_lines(step: u64, v: &Validation) -> String {
    format!(
        "step {step}: validation on {} views: DDL head MAE {:.4} (boundary {:.4}, smooth {:.4}, above T {:.2} %), PatchmatchNet MAE {:.4} (boundary {:.4}, smooth {:.4}, above T {:.2} %)\n  per scene DDL/PatchmatchNet: MAE {:.3}, boundary {:.3} (means of {} scenes; worst {}); mean signed error DDL {:+.4}, PatchmatchNet {:+.4}; edge contrast {:.2}; mixture: {}",
        v.views,
        v.ddl.mae(),
        v.ddl.boundary_mae(),
        v.ddl.smooth_mae(),
        100.0 * v.ddl.ratio_above(),
        v.pm.mae(),
        v.pm.boundary_mae(),
        v.pm.smooth_mae(),
        100.0 * v.pm.ratio_above(),
        v.mean_scene_ratios().0,
        v.mean_scene_ratios().1,
        v.scenes.len(),
        v.worst_scene().map_or("-".to_string(), |(s, r)| format!("{r:.3} on {s}")),
        v.ddl.mean_signed(),
        v.pm.mean_signed(),
        v.contrast.contrast(),
        v.health.summary()
    )
}
