//! The training loop of `ddlmvs train`: backbone cache, seeded crops, one
//! recorded step (forward, loss, backward, Adam) replayed per batch,
//! checkpoints that resume bit for bit, validation, loss curve, final weights.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use crate::engine::{Engine, EngineConfig};
use crate::error::{Error, Result};
use crate::gpu::{CommandList, CompileStats, Gpu};
use crate::io::checkpoint::StateDict;
use crate::io::safetensors_io::save_safetensors;
use crate::model::{HeadKind, Weights};
use crate::nn::fmap::ParamSlice;
use crate::plot::{JsonValue, append_jsonl, write_loss_curve_png};
use crate::tensor::HostTensor;
use crate::train::adam::{Adam, AdamConfig};
use crate::train::cache::{ViewData, load_scene_views, weights_hash};
use crate::train::data::{TrainView, depth_scale_for, sample_crop, stack_batch};
use crate::train::full_trainer::{Freeze, train_full};
use crate::train::head::{HeadParams, TrainGraph};
use crate::train::init::{HEAD_PREFIX, TensorRole, head_tensors};
use crate::train::loss::{LossConfig, LossTerms, read_terms};
use crate::train::rng::Rng;
use crate::train::state::{TrainState, checkpoint_path, latest_checkpoint, load_checkpoint, prune_checkpoints, save_checkpoint};
use crate::train::validate::{Validation, validate};

/// Everything `ddlmvs train` is told.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub scenes: Vec<PathBuf>,
    /// Scenes of real photographs (views without ground truth serve only as sources),
    /// drawn from with probability `real_share` per crop when `scenes` is not empty too.
    pub real: Vec<PathBuf>,
    /// Share of the crops drawn from `real` when both sets are given (0 to 1).
    pub real_share: f32,
    pub val: Vec<PathBuf>,
    /// Backbone weights (PatchmatchNet's checkpoint, or a DDL-MVS file to continue from);
    /// `None`: the bundled PatchmatchNet weights.
    pub weights: Option<PathBuf>,
    pub out: PathBuf,
    pub steps: u64,
    pub batch: usize,
    /// Crop height and width (multiples of 8).
    pub crop: (usize, usize),
    pub lr: f32,
    /// Steps after which the learning rate halves (PyTorch's MultiStepLR with γ = 0.5):
    /// step t uses `lr · 0.5^(number of milestones below t)`.
    pub lr_milestones: Vec<u64>,
    pub seed: u64,
    /// Continue from the latest checkpoint in this folder (usually `out`).
    pub resume: Option<PathBuf>,
    pub src_views: usize,
    pub val_every: u64,
    pub checkpoint_every: u64,
    pub keep_checkpoints: usize,
    /// Random horizontal flips of the crops.
    pub flip: bool,
    /// The loss's constants (SPEC 7 by default; see [`LossConfig`] for the two
    /// terms beyond it).
    pub loss: LossConfig,
    /// `Some`: train the whole network end to end (`train --full`), keeping
    /// fixed what the [`Freeze`] names; `None`: the head on a frozen, cached backbone.
    pub full: Option<Freeze>,
}

/// What the loop reports as it goes.
pub enum Event<'a> {
    /// Backbone maps of a scene: (scene, done, total, cached).
    Cache(&'a Path, usize, usize, bool),
    /// The loop starts at `from` (0 unless resumed) and runs to `to`.
    Start {
        from: u64,
        to: u64,
        views: usize,
        params: usize,
    },
    Step {
        step: u64,
        terms: &'a LossTerms,
        seconds: f64,
    },
    Validation {
        step: u64,
        v: &'a Validation,
    },
    Checkpoint(&'a Path),
    /// The step's pipelines were compiled (all at once, before the first step).
    Compiled(CompileStats),
}

/// Runs the whole training and returns the path of the final weights.
pub fn train(opts: &TrainOptions, report: &mut dyn FnMut(Event)) -> Result<PathBuf> {
    check_options(opts)?;
    train_on(&Gpu::new()?, opts, report)
}

/// As [`train`], on a device the caller already holds (its compiled
/// pipelines are reused: one process that trains several times compiles once).
pub fn train_on(gpu: &Arc<Gpu>, opts: &TrainOptions, report: &mut dyn FnMut(Event)) -> Result<PathBuf> {
    let gpu = gpu.clone();
    check_options(opts)?;
    if let Some(freeze) = opts.full {
        return train_full(&gpu, opts, freeze, report);
    }
    std::fs::create_dir_all(&opts.out).map_err(|e| Error::io(&opts.out, e))?;
    let backbone = Weights::load_or_bundled(opts.weights.as_deref())?;
    let engine = backbone_engine(&gpu, &backbone)?;
    let views = load_views(&engine, opts, &backbone, report)?;
    let config = config_text(opts);
    let mut state = initial_state(opts, &backbone, &config)?;
    let run = RecordedStep::new(&gpu, opts, &state)?;
    let compiled = gpu.prepare(&run.list)?;
    if compiled.pipelines > 0 {
        report(Event::Compiled(compiled));
    }
    let mut history = read_history(&opts.out.join("loss.jsonl"), state.step)?;
    report(Event::Start {
        from: state.step,
        to: opts.steps,
        views: views.train.len(),
        params: run.hp.n_params,
    });
    let head = HeadLoop {
        gpu: &gpu,
        run: &run,
        views: &views,
    };
    run_steps(&head, opts, &mut state, &mut history, report)?;
    // ---- final weights: the backbone and the trained head ----
    let (sd, meta) = model_weights(&backbone, run.hp.download(&gpu)?, state.step, &config);
    let path = opts.out.join("ddlmvs.safetensors");
    save_safetensors(&path, &sd, Some(&meta))?;
    Ok(path)
}

/// What a training loop steps through: batches, checkpoints and, after each
/// step, whatever the run does then (validation).
pub(crate) trait Steps {
    /// Runs step `step` on a batch drawn with `rng`.
    fn step(&self, opts: &TrainOptions, rng: &mut Rng, step: u64) -> Result<LossTerms>;
    /// Saves `state` (with the device's tensors); returns the checkpoint's path.
    fn checkpoint(&self, opts: &TrainOptions, state: &mut TrainState, history: &[(u64, LossTerms)]) -> Result<PathBuf>;
    /// After step `step` (`last`: the run's final one).
    fn after(&self, _opts: &TrainOptions, _step: u64, _last: bool, _report: &mut dyn FnMut(Event)) -> Result<()> {
        Ok(())
    }
}

/// Steps `run` from `state.step` to `opts.steps`: the loss log, the progress
/// reports and a checkpoint every `opts.checkpoint_every` steps and at the end.
pub(crate) fn run_steps(
    run: &dyn Steps,
    opts: &TrainOptions,
    state: &mut TrainState,
    history: &mut Vec<(u64, LossTerms)>,
    report: &mut dyn FnMut(Event),
) -> Result<()> {
    let mut rng = state.rng.clone();
    while state.step < opts.steps {
        let t0 = Instant::now();
        let step = state.step + 1;
        let terms = run.step(opts, &mut rng, step)?;
        state.step = step;
        history.push((step, terms));
        append_jsonl(&opts.out.join("loss.jsonl"), &loss_fields(step, &terms))?;
        report(Event::Step {
            step,
            terms: &terms,
            seconds: t0.elapsed().as_secs_f64(),
        });
        let last = step == opts.steps;
        if step.is_multiple_of(opts.checkpoint_every) || last {
            state.rng = rng.clone();
            let p = run.checkpoint(opts, state, history)?;
            report(Event::Checkpoint(&p));
        }
        run.after(opts, step, last, report)?;
    }
    Ok(())
}

/// The head's loop: the recorded step over the cached views, validation on the held-out ones.
struct HeadLoop<'a> {
    gpu: &'a Arc<Gpu>,
    run: &'a RecordedStep,
    views: &'a RunViews,
}

impl Steps for HeadLoop<'_> {
    fn step(&self, opts: &TrainOptions, rng: &mut Rng, step: u64) -> Result<LossTerms> {
        self.run.step(opts, self.views, rng, step)
    }

    fn checkpoint(&self, opts: &TrainOptions, state: &mut TrainState, history: &[(u64, LossTerms)]) -> Result<PathBuf> {
        self.run.checkpoint(opts, state, history)
    }

    fn after(&self, opts: &TrainOptions, step: u64, last: bool, report: &mut dyn FnMut(Event)) -> Result<()> {
        if !self.views.val.is_empty() && (step.is_multiple_of(opts.val_every) || last) {
            let v = validate(self.gpu, &self.run.hp.download(self.gpu)?, &self.views.val)?;
            log_validation(opts, step, &v, report)?;
        }
        Ok(())
    }
}

/// A validation's figures into `metrics.jsonl` and the progress report.
pub(crate) fn log_validation(opts: &TrainOptions, step: u64, v: &Validation, report: &mut dyn FnMut(Event)) -> Result<()> {
    append_jsonl(&opts.out.join("metrics.jsonl"), &val_fields(step, v))?;
    report(Event::Validation { step, v });
    Ok(())
}

/// The frozen backbone: PatchmatchNet's network without stage-3 propagation, or with its own
/// head for a DDL-MVS checkpoint, which has no residual head (the backbone is what matters).
fn backbone_engine(gpu: &Arc<Gpu>, backbone: &Weights) -> Result<Engine> {
    let config = |head| EngineConfig {
        head,
        stage3_propagation: Some(false),
        ..Default::default()
    };
    Engine::with_gpu(gpu.clone(), backbone, config(Some(HeadKind::PatchmatchNet)))
        .or_else(|_| Engine::with_gpu(gpu.clone(), backbone, config(None)))
}

/// The views a run trains on (synthetic scenes first, then real ones) and validates on.
struct RunViews {
    /// Training views in the loss's units.
    train: Vec<TrainView>,
    n_synth: usize,
    n_real: usize,
    val: Vec<ViewData>,
}

/// Loads every scene's views with the backbone's maps (cached under `out/cache`) and checks
/// that the crop fits every training view.
fn load_views(engine: &Engine, opts: &TrainOptions, backbone: &Weights, report: &mut dyn FnMut(Event)) -> Result<RunViews> {
    let bhash = weights_hash(
        &backbone
            .tensors
            .iter()
            .filter(|(k, _)| !k.starts_with(HEAD_PREFIX))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
    );
    let cache = opts.out.join("cache");
    let load = |scenes: &[PathBuf], report: &mut dyn FnMut(Event)| -> Result<Vec<ViewData>> {
        let mut all = Vec::new();
        for s in scenes {
            all.extend(load_scene_views(engine, s, &cache, opts.src_views, bhash, &mut |d, n, c| {
                report(Event::Cache(s, d, n, c))
            })?);
        }
        Ok(all)
    };
    let mut train_views = load(&opts.scenes, report)?;
    let n_synth = train_views.len();
    train_views.extend(load(&opts.real, report)?);
    let n_real = train_views.len() - n_synth;
    let val = load(&opts.val, report)?;
    let (ch, cw) = opts.crop;
    for v in &train_views {
        let (h, w) = (v.image.shape[1], v.image.shape[2]);
        if ch > h || cw > w {
            return Err(Error::Invalid(format!(
                "--crop {cw}x{ch} is larger than view {} of {} ({w}x{h})",
                v.id,
                v.scene.display()
            )));
        }
    }
    Ok(RunViews {
        train: train_views.iter().map(to_train_view).collect(),
        n_synth,
        n_real,
        val,
    })
}

/// The state to start from: the checkpoint `--resume` names (a file, or the latest in a
/// folder), else a fresh one.
fn initial_state(opts: &TrainOptions, backbone: &Weights, config: &str) -> Result<TrainState> {
    let Some(dir) = &opts.resume else {
        return Ok(fresh_state(opts, backbone, config.to_string()));
    };
    let p = if dir.is_file() {
        Some(dir.clone())
    } else {
        latest_checkpoint(dir)?
    };
    let p = p.ok_or_else(|| Error::Invalid(format!("--resume {}: no checkpoint found there", dir.display())))?;
    load_checkpoint(&p)
}

/// The head's recorded step for batches of `opts.batch` crops of `opts.crop` on
/// `hp`, and the optimiser at `opts.lr`.
pub(crate) fn head_graph(gpu: &Gpu, hp: &HeadParams, opts: &TrainOptions) -> Result<(TrainGraph, Adam)> {
    let (ch, cw) = opts.crop;
    let graph = TrainGraph::record(gpu, hp, opts.batch, ch, cw, &opts.loss, true)?;
    let config = AdamConfig {
        lr: opts.lr,
        ..AdamConfig::default()
    };
    Ok((graph, Adam::new(gpu, config)))
}

/// `state`'s tensors on the device in `layout` (the head's or the whole network's)
/// and its two Adam moments.
pub(crate) fn upload_state(
    gpu: &Gpu,
    state: &TrainState,
    layout: Vec<(String, Vec<usize>, TensorRole)>,
) -> Result<(HeadParams, ParamSlice, ParamSlice)> {
    let tensors: BTreeMap<String, HostTensor> = state.params.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
    let hp = HeadParams::upload_layout(gpu, &tensors, layout)?;
    let (m, v) = (upload_moment(gpu, &hp, &state.adam_m)?, upload_moment(gpu, &hp, &state.adam_v)?);
    Ok((hp, m, v))
}

/// An Adam moment of `state` on the device in the learnable layout of `hp` (zeros for a
/// tensor the state lacks).
pub(crate) fn upload_moment(gpu: &Gpu, hp: &HeadParams, sd: &StateDict) -> Result<ParamSlice> {
    let mut flat = vec![0f32; hp.n_params];
    for e in hp.entries.iter().filter(|e| e.learnable()) {
        if let Some(t) = sd.get(&e.name) {
            if t.shape != e.shape {
                return Err(Error::tensor(
                    &e.name,
                    format!("Adam moment has shape {:?}, expected {:?}", t.shape, e.shape),
                ));
            }
            flat[e.range()].copy_from_slice(&t.data);
        }
    }
    let buf = gpu.buffer(hp.n_params as u64 * 4);
    gpu.queue.write_buffer(buf.raw(), 0, bytemuck::cast_slice(&flat));
    Ok(ParamSlice::new(buf, 0, hp.n_params))
}

/// The recorded training step (forward, loss, backward, Adam) with the head's tensors and
/// the optimizer's moments on the device.
struct RecordedStep {
    gpu: Arc<Gpu>,
    hp: HeadParams,
    m: ParamSlice,
    v: ParamSlice,
    graph: TrainGraph,
    adam: Adam,
    /// The graph's list followed by the optimizer's step.
    list: CommandList,
}

impl RecordedStep {
    /// Uploads `state` and records the step for batches of `opts.batch` crops of `opts.crop`.
    fn new(gpu: &Arc<Gpu>, opts: &TrainOptions, state: &TrainState) -> Result<RecordedStep> {
        let (hp, m, v) = upload_state(gpu, state, head_tensors())?;
        let (graph, adam) = head_graph(gpu, &hp, opts)?;
        let mut list = graph.list.clone();
        let mut opt_list = CommandList::new();
        adam.record_step(gpu, &mut opt_list, &hp.all_params(), &hp.all_grads(), &m, &v);
        list.append(opt_list);
        Ok(RecordedStep {
            gpu: gpu.clone(),
            hp,
            m,
            v,
            graph,
            adam,
            list,
        })
    }

    /// Runs step `step` on a batch of crops drawn with `rng`; errors on a non-finite loss.
    fn step(&self, opts: &TrainOptions, views: &RunViews, rng: &mut Rng, step: u64) -> Result<LossTerms> {
        let gpu = &self.gpu;
        let (ch, cw) = opts.crop;
        let mut crops = Vec::with_capacity(opts.batch);
        for _ in 0..opts.batch {
            let i = pick_view(rng, views.n_synth, views.n_real, opts.real_share);
            let flip = opts.flip && rng.below(2) == 1;
            crops.push(sample_crop(&views.train[i], ch, cw, flip, rng)?);
        }
        let b = stack_batch(&crops);
        let range = b.range_flat();
        self.graph
            .write_inputs(gpu, &b.image.data, &b.depth_stage1.data, &b.depth_gt.data, &b.mask.data, &range)?;
        self.adam.set_step_lr(gpu, step, lr_at(opts.lr, &opts.lr_milestones, step));
        gpu.run(&self.list)?;
        let terms = read_terms(gpu, &self.graph.terms)?;
        check_finite(step, &terms, non_finite_term(&terms), opts)?;
        Ok(terms)
    }

    /// Saves the checkpoint of `state` (with the device's tensors and moments), prunes old
    /// ones and redraws the loss curve; returns the checkpoint's path.
    fn checkpoint(&self, opts: &TrainOptions, state: &mut TrainState, history: &[(u64, LossTerms)]) -> Result<PathBuf> {
        save_run_checkpoint(&self.gpu, (&self.hp, &self.m, &self.v), opts, state, history)
    }
}

/// The model file of a trained head: every backbone tensor except PatchmatchNet's
/// refinement (`upsample_net.*`), then the head's tensors (learnable ones and BatchNorm
/// running statistics), with metadata naming the step and the run's configuration.
/// `ddlmvs infer` picks the DDL head from such a file.
pub fn model_weights(
    backbone: &Weights,
    head: impl IntoIterator<Item = (String, HostTensor)>,
    step: u64,
    config: &str,
) -> (StateDict, BTreeMap<String, String>) {
    let mut sd = StateDict::new();
    for (k, t) in &backbone.tensors {
        if !k.starts_with(HEAD_PREFIX) {
            sd.insert(k.clone(), t.clone());
        }
    }
    for (k, t) in head {
        sd.insert(k, t);
    }
    let mut meta = BTreeMap::new();
    meta.insert("source".to_string(), format!("ddlmvs {} train", env!("CARGO_PKG_VERSION")));
    meta.insert("steps".to_string(), step.to_string());
    meta.insert("config".to_string(), config.to_string());
    (sd, meta)
}

fn check_options(o: &TrainOptions) -> Result<()> {
    if o.scenes.is_empty() && o.real.is_empty() {
        return Err(Error::Invalid("no training scene given".into()));
    }
    if !(0.0..=1.0).contains(&o.real_share) {
        return Err(Error::Invalid(format!(
            "--real-share {} must lie in [0, 1] (the share of crops taken from the --real scenes)",
            o.real_share
        )));
    }
    if o.batch == 0 || o.steps == 0 {
        return Err(Error::Invalid("--batch and --steps must be at least 1".into()));
    }
    let (h, w) = o.crop;
    if h % 8 != 0 || w % 8 != 0 || h < 16 || w < 16 {
        return Err(Error::Invalid(format!(
            "--crop {w}x{h}: both sides must be multiples of 8, at least 16"
        )));
    }
    if !(o.lr.is_finite() && o.lr > 0.0) {
        return Err(Error::Invalid(format!("--lr {} must be a positive number", o.lr)));
    }
    if o.val_every == 0 || o.checkpoint_every == 0 {
        return Err(Error::Invalid("--val-every and --checkpoint-every must be at least 1".into()));
    }
    for (flag, v) in [("--edge-pos-weight", o.loss.edge_pos), ("--surface-weight", o.loss.w_surfaces)] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(Error::Invalid(format!("{flag} {v} must be a number of at least 0")));
        }
    }
    Ok(())
}

/// A view in the loss's units: depths scaled so that the range is DTU-like (see `depth_scale_for`).
fn to_train_view(v: &ViewData) -> TrainView {
    let s = depth_scale_for(v.depth_min, v.depth_max);
    let sc = |t: &HostTensor| HostTensor::new(t.shape.clone(), t.data.iter().map(|x| x * s).collect());
    TrainView {
        image: v.image.clone(),
        depth_stage1: sc(&v.stage1),
        depth_gt: sc(&v.depth_gt),
        mask: v.mask.clone(),
        depth_min: v.depth_min * s,
        depth_max: v.depth_max * s,
    }
}

/// A fresh state: the head initialised as PyTorch does (seeded); the front
/// end (conv0..2, deconv, bn) starts from the backbone file's trained
/// refinement front end when it has one, as PatchmatchNet's and DDL-MVS's share it.
fn fresh_state(opts: &TrainOptions, backbone: &Weights, config: String) -> TrainState {
    let mut state = TrainState::fresh(opts.seed, config);
    let mut head = std::mem::take(&mut state.params);
    let names: Vec<String> = head.names().map(str::to_string).collect();
    for n in names {
        if let Some(t) = backbone.tensors.get(&n)
            && head.get(&n).is_some_and(|h| h.shape == t.shape)
            && t.data.iter().all(|v| v.is_finite())
        {
            head.insert(n, t.clone());
        }
    }
    state.params = head;
    state
}

pub(crate) fn save_state(gpu: &Gpu, hp: &HeadParams, m: &ParamSlice, v: &ParamSlice, state: &mut TrainState) -> Result<()> {
    state.params = hp.download(gpu)?.into_iter().collect();
    let mm = gpu.read_range(&m.buf, 0, hp.n_params)?;
    let vv = gpu.read_range(&v.buf, 0, hp.n_params)?;
    let (mut sm, mut sv) = (StateDict::new(), StateDict::new());
    for e in hp.entries.iter().filter(|e| e.learnable()) {
        sm.insert(e.name.clone(), e.tensor_in(&mm));
        sv.insert(e.name.clone(), e.tensor_in(&vv));
    }
    state.adam_m = sm;
    state.adam_v = sv;
    Ok(())
}

/// Saves the checkpoint of `state` with the device's tensors and moments (`hp`,
/// `m`, `v`), prunes old ones and redraws the loss curve; returns its path.
pub(crate) fn save_run_checkpoint(
    gpu: &Gpu,
    (hp, m, v): (&HeadParams, &ParamSlice, &ParamSlice),
    opts: &TrainOptions,
    state: &mut TrainState,
    history: &[(u64, LossTerms)],
) -> Result<PathBuf> {
    save_state(gpu, hp, m, v, state)?;
    let p = checkpoint_path(&opts.out, state.step);
    save_checkpoint(&p, state)?;
    prune_checkpoints(&opts.out, opts.keep_checkpoints)?;
    write_curve(&opts.out, history)?;
    Ok(p)
}

/// The error that stops a run whose loss term `bad` is not finite at `step`.
pub(crate) fn check_finite(step: u64, t: &LossTerms, bad: Option<&str>, opts: &TrainOptions) -> Result<()> {
    let Some(bad) = bad else { return Ok(()) };
    Err(Error::Invalid(format!(
        "step {step}: the {bad} term of the loss is not finite (total {}, depth {}, smoothness {}, edge {}, bimodal {}); stopped, the last good checkpoint in {} is kept",
        t.total,
        t.depth,
        t.smooth,
        t.edge,
        t.bimodal,
        opts.out.display()
    )))
}

pub(crate) fn non_finite_term(t: &LossTerms) -> Option<&'static str> {
    [
        ("depth", t.depth),
        ("smoothness", t.smooth),
        ("edge", t.edge),
        ("bimodal", t.bimodal),
        ("total", t.total),
    ]
    .into_iter()
    .find(|(_, v)| !v.is_finite())
    .map(|(n, _)| n)
}

/// Which training view a crop comes from: views `0..n_synth` are synthetic,
/// `n_synth..n_synth + n_real` real. With both sets, a real view with
/// probability `real_share`; with one set, uniform over it (one draw, so
/// runs without real scenes keep their random stream).
pub(crate) fn pick_view(rng: &mut Rng, n_synth: usize, n_real: usize, real_share: f32) -> usize {
    if n_synth == 0 || n_real == 0 {
        return rng.below(n_synth + n_real);
    }
    const STEPS: usize = 1 << 20;
    if (rng.below(STEPS) as f64) < real_share as f64 * STEPS as f64 {
        n_synth + rng.below(n_real)
    } else {
        rng.below(n_synth)
    }
}

/// The learning rate of step `t` (1-based) under [`TrainOptions::lr_milestones`].
pub fn lr_at(lr: f32, milestones: &[u64], t: u64) -> f32 {
    milestones.iter().filter(|m| **m < t).fold(lr, |lr, _| 0.5 * lr)
}

pub(crate) fn config_text(o: &TrainOptions) -> String {
    let paths = |v: &[PathBuf]| v.iter().map(|p| p.display().to_string()).collect::<Vec<_>>();
    let mut v = serde_json::json!({
        "scenes": paths(&o.scenes),
        "real": paths(&o.real),
        "real_share": o.real_share,
        "val": paths(&o.val),
        "weights": Weights::source_name(o.weights.as_deref()),
        "steps": o.steps,
        "batch": o.batch,
        "crop": [o.crop.0, o.crop.1],
        "lr": o.lr,
        "lr_milestones": o.lr_milestones,
        "seed": o.seed,
        "src_views": o.src_views,
        "flip": o.flip,
        "depth_units": "scaled to a 500-unit range",
    });
    // the loss is named only where it is not SPEC 7's, so older runs' text stays as it was
    if o.loss != LossConfig::default() {
        let l = &o.loss;
        v["loss"] = serde_json::json!({ "edge_pos": l.edge_pos, "w_surfaces": l.w_surfaces, "surface_radius": l.surface_radius });
    }
    v.to_string()
}

pub(crate) fn loss_fields(step: u64, t: &LossTerms) -> Vec<(&'static str, JsonValue)> {
    vec![
        ("step", JsonValue::Int(step as i64)),
        ("total", JsonValue::F64(t.total as f64)),
        ("depth", JsonValue::F64(t.depth as f64)),
        ("smooth", JsonValue::F64(t.smooth as f64)),
        ("edge", JsonValue::F64(t.edge as f64)),
        ("bimodal", JsonValue::F64(t.bimodal as f64)),
        ("surfaces", JsonValue::F64(t.surfaces as f64)),
    ]
}

fn val_fields(step: u64, v: &Validation) -> Vec<(&'static str, JsonValue)> {
    vec![
        ("step", JsonValue::Int(step as i64)),
        ("views", JsonValue::Int(v.views as i64)),
        ("ddl_mae", JsonValue::F64(v.ddl.mae())),
        ("ddl_above", JsonValue::F64(v.ddl.ratio_above())),
        ("ddl_boundary_mae", JsonValue::F64(v.ddl.boundary_mae())),
        ("ddl_smooth_mae", JsonValue::F64(v.ddl.smooth_mae())),
        ("pm_mae", JsonValue::F64(v.pm.mae())),
        ("pm_above", JsonValue::F64(v.pm.ratio_above())),
        ("pm_boundary_mae", JsonValue::F64(v.pm.boundary_mae())),
        ("pm_smooth_mae", JsonValue::F64(v.pm.smooth_mae())),
        ("scene_mae_ratio", JsonValue::F64(v.mean_scene_ratios().0)),
        ("scene_boundary_ratio", JsonValue::F64(v.mean_scene_ratios().1)),
        ("worst_scene_mae_ratio", JsonValue::F64(v.worst_scene().map_or(f64::NAN, |w| w.1))),
        ("edge_contrast", JsonValue::F64(v.contrast.contrast())),
        ("pi0", JsonValue::F64(v.health.mean_pi0())),
        ("sigma_ratio", JsonValue::F64(v.health.sigma_ratio())),
        ("edge_both_modes", JsonValue::F64(v.health.edge_both_share())),
        ("edge_oracle_better", JsonValue::F64(v.health.edge_oracle_better_share())),
        ("ddl_signed", JsonValue::F64(v.ddl.mean_signed())),
        ("pm_signed", JsonValue::F64(v.pm.mean_signed())),
        ("oracle_mae", JsonValue::F64(v.health.oracle_mae())),
    ]
}

/// The loss log up to `upto` (a resumed run drops what came after its checkpoint).
pub(crate) fn read_history(path: &Path, upto: u64) -> Result<Vec<(u64, LossTerms)>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    let mut kept = String::new();
    for line in text.lines() {
        // a line that does not parse (a run stopped mid-write) is dropped
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let num = |key: &str| v.get(key).and_then(serde_json::Value::as_f64);
        let Some(step) = num("step") else { continue };
        if step as u64 > upto {
            continue;
        }
        let f = |k: &str| num(k).unwrap_or(f64::NAN) as f32;
        out.push((
            step as u64,
            LossTerms {
                total: f("total"),
                depth: f("depth"),
                smooth: f("smooth"),
                edge: f("edge"),
                bimodal: f("bimodal"),
                count: 0.0,
                surfaces: num("surfaces").unwrap_or(0.0) as f32,
            },
        ));
        kept.push_str(line);
        kept.push('\n');
    }
    crate::io::atomic::write_atomic(path, kept.as_bytes())?;
    Ok(out)
}

pub(crate) fn write_curve(dir: &Path, history: &[(u64, LossTerms)]) -> Result<()> {
    // one batch's loss is noisy: past 100 steps each line is a trailing mean
    let window = (history.len() / 50).max(1);
    let pick = |f: fn(&LossTerms) -> f32| -> Vec<(u64, f32)> {
        let raw: Vec<(u64, f32)> = history.iter().map(|(s, t)| (*s, f(t))).collect();
        trailing_mean(&raw, window)
    };
    let total = pick(|t| t.total);
    let depth = pick(|t| 2.0 * t.depth);
    let smooth = pick(|t| t.smooth);
    let edge = pick(|t| t.edge);
    let bimodal = pick(|t| t.bimodal);
    let series: Vec<(&str, &[(u64, f32)])> = vec![
        ("total", &total),
        ("2 x depth", &depth),
        ("smoothness", &smooth),
        ("edge", &edge),
        ("bimodal", &bimodal),
    ];
    let title = match window {
        1 => "DDL-MVS training loss".to_string(),
        w => format!("DDL-MVS training loss (mean of the last {w} steps)"),
    };
    write_loss_curve_png(&dir.join("loss_curve.png"), &series, &title)
}

/// Each point's value replaced by the mean of it and the `window - 1` before it
/// (fewer at the start); non-finite values are left out of the means.
fn trailing_mean(pts: &[(u64, f32)], window: usize) -> Vec<(u64, f32)> {
    (0..pts.len())
        .map(|i| {
            let part = &pts[(i + 1).saturating_sub(window)..=i];
            let good: Vec<f64> = part.iter().map(|p| p.1 as f64).filter(|v| v.is_finite()).collect();
            let mean = if good.is_empty() {
                f64::NAN
            } else {
                good.iter().sum::<f64>() / good.len() as f64
            };
            (pts[i].0, mean as f32)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::trailing_mean;

    /// The chart's means: exact on small integers, shorter windows at the start, NaN left out.
    #[test]
    fn trailing_mean_averages_the_last_window() {
        let pts: Vec<(u64, f32)> = [1.0, 3.0, 5.0, f32::NAN, 9.0]
            .iter()
            .enumerate()
            .map(|(i, v)| (i as u64 + 1, *v))
            .collect();
        let m = trailing_mean(&pts, 2);
        let want = [1.0, 2.0, 4.0, 5.0, 9.0];
        println!("trailing means (window 2): {m:?}");
        for ((s, got), (i, w)) in m.iter().zip(want.iter().enumerate()) {
            assert_eq!(*s, i as u64 + 1);
            assert_eq!(*got, *w, "step {s}");
        }
    }
}
