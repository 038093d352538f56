//! `ddlmvs train --full` (issue 19): the whole network trained end to end as
//! the paper does. Every step records the backbone's step on a fresh batch
//! ([`record_backbone_step`]: FeatureNet, the three stages, their depth terms,
//! the whole backward) on parameters that live in the whole network's flat
//! layout, runs the head's recorded step on the backbone's stage-1 depth, copies
//! the backbone's gradients into the layout (but those of what `--freeze`
//! names) and takes one Adam step over everything. Checkpoints hold every
//! tensor, both moments and the crop sampler's state, so a stopped run resumes
//! bit for bit; the final file is a whole DDL-MVS model `ddlmvs infer` reads.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuBuffer, GpuTensor};
use crate::io::checkpoint::StateDict;
use crate::io::safetensors_io::save_safetensors;
use crate::model::Weights;
use crate::nn::featurenet_train::{FeatParams, learnable};
use crate::nn::fmap::ParamSlice;
use crate::nn::reduce::ReduceRows;
use crate::tensor::HostTensor;
use crate::train::adam::Adam;
use crate::train::backbone_step::{BackboneStep, Reach, record_backbone_step};
use crate::train::full_data::{FullView, full_batch, load_full_views};
use crate::train::full_step::{DeviceInputs, FullInputs};
use crate::train::full_validate::FullValidator;
use crate::train::head::{HeadParams, TrainGraph};
use crate::train::init::init_head;
use crate::train::loss::{LossTerms, read_terms};
use crate::train::pm_loss::whole_loss;
use crate::train::rng::Rng;
use crate::train::stage_train_gpu::{GpuStageParams, stage_params_from};
use crate::train::state::{TrainState, latest_checkpoint, load_checkpoint_expecting};
use crate::train::trainer::{
    Event, Steps, TrainOptions, check_finite, config_text, head_graph, log_validation, lr_at, non_finite_term, pick_view, read_history,
    run_steps, save_run_checkpoint, upload_state,
};
use crate::train::whole::network_tensors;

/// What `--freeze` keeps fixed in `train --full`: the parameters and the BatchNorm
/// running statistics (the forward of a frozen part does not update them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Freeze {
    /// Nothing: the whole network learns.
    Nothing,
    /// FeatureNet (`feature.*`).
    FeatureNet,
    /// FeatureNet and the three PatchMatch stages: only the head learns.
    Backbone,
}

impl Freeze {
    /// How far back the backbone's backward must run: what it does not reach gets
    /// no gradient copied in, so Adam leaves it to the bit.
    fn reach(self) -> Reach {
        match self {
            Freeze::Nothing => Reach::FeatureNet,
            Freeze::FeatureNet => Reach::Stages,
            Freeze::Backbone => Reach::Nothing,
        }
    }
}

/// The views a full run trains on: synthetic scenes first, then real ones.
struct Views {
    all: Vec<FullView>,
    n_synth: usize,
}

fn load_views(opts: &TrainOptions) -> Result<Views> {
    let mut all = Vec::new();
    for s in &opts.scenes {
        all.extend(load_full_views(s, opts.src_views)?);
    }
    let n_synth = all.len();
    for s in &opts.real {
        all.extend(load_full_views(s, opts.src_views)?);
    }
    if all.is_empty() {
        return Err(Error::Invalid("train --full: no training scene given".into()));
    }
    Ok(Views { all, n_synth })
}

/// Step 0: the starting whole network (the head initialised where the file has
/// none), zero moments.
fn fresh(opts: &TrainOptions, config: &str) -> Result<TrainState> {
    let w = match &opts.weights {
        Some(p) => Weights::load(p)?,
        None => Weights::bundled_ddl()?,
    };
    let mut state = TrainState::fresh(opts.seed, config);
    let mut params: StateDict = w
        .tensors
        .into_iter()
        .filter(|(k, _)| !k.ends_with(".num_batches_tracked"))
        .collect();
    if !params.contains("upsample_net.mlpconv0.conv.weight") {
        let mut rng = Rng::new(opts.seed);
        for (k, t) in init_head(&mut rng).into_vec() {
            params.insert(k, t);
        }
    }
    let zeros: StateDict = network_tensors(&params)?
        .into_iter()
        .filter(|(_, _, r)| r.is_learnable())
        .map(|(n, s, _)| (n, HostTensor::zeros(s)))
        .collect();
    (state.params, state.adam_m, state.adam_v) = (params, zeros.clone(), zeros);
    Ok(state)
}

/// A checkpoint of `train --full`: the whole network it holds, checked as
/// [`load_checkpoint_expecting`] checks (every tensor and both moments of the
/// learnable ones, finite values, nothing else).
pub fn load_whole_checkpoint(path: &std::path::Path) -> Result<TrainState> {
    let sd = crate::io::safetensors_io::load_safetensors(path)?;
    let params: StateDict = sd.into_vec().into_iter().filter(|(k, _)| !k.starts_with("adam.")).collect();
    load_checkpoint_expecting(path, &network_tensors(&params)?)
}

fn initial_state(opts: &TrainOptions, config: &str) -> Result<TrainState> {
    let Some(dir) = &opts.resume else { return fresh(opts, config) };
    let p = if dir.is_file() {
        Some(dir.clone())
    } else {
        latest_checkpoint(dir)?
    };
    let p = p.ok_or_else(|| Error::Invalid(format!("--resume {}: no checkpoint found there", dir.display())))?;
    // the checkpoint must hold the whole network the run starts from, tensor for tensor
    let layout = network_tensors(&fresh(opts, config)?.params)?;
    load_checkpoint_expecting(&p, &layout)
}

/// The whole network on the device, the head's recorded step and the optimiser.
struct FullRun {
    gpu: Arc<Gpu>,
    hp: HeadParams,
    m: ParamSlice,
    v: ParamSlice,
    feat: FeatParams,
    stages: Vec<GpuStageParams>,
    graph: TrainGraph,
    adam: Adam,
    /// Adam over every tensor (after the head's step, which zeroes the whole
    /// gradient buffer, and the backbone's gradients copied in).
    opt_list: CommandList,
    freeze: Freeze,
    views: Views,
    /// The `--val` scenes' views (`None` without validation scenes).
    validator: Option<FullValidator>,
}

impl FullRun {
    fn new(gpu: &Arc<Gpu>, opts: &TrainOptions, state: &TrainState, (freeze, views): (Freeze, Views)) -> Result<FullRun> {
        let (hp, m, v) = upload_state(gpu, state, network_tensors(&state.params)?)?;
        let feat = FeatParams::new(|name, _| Some(hp.slice(name)))?;
        let stages = stage_params_from(&|name| hp.slice(name));
        let (graph, adam) = head_graph(gpu, &hp, opts)?;
        let validator = match opts.val.is_empty() {
            true => None,
            false => Some(FullValidator::new(gpu, &opts.val, opts.src_views)?),
        };
        let mut opt_list = CommandList::new();
        adam.record_step(gpu, &mut opt_list, &hp.all_params(), &hp.all_grads(), &m, &v);
        Ok(FullRun {
            gpu: gpu.clone(),
            hp,
            m,
            v,
            feat,
            stages,
            graph,
            adam,
            opt_list,
            freeze,
            views,
            validator,
        })
    }

    /// Records `grads[off..off + len]` into the layout's gradient of `name`.
    fn copy_grad(&self, list: &mut CommandList, (buf, off, len): (&Arc<GpuBuffer>, usize, usize), name: &str) {
        let e = self.hp.entry(name);
        let r = ReduceRows {
            in_off: off,
            out_off: e.offset,
            ..ReduceRows::add(buf, len, &self.hp.grads, false)
        };
        r.record(&self.gpu, list, "train --full");
    }

    /// The backbone's gradients into the layout's gradient buffer (those its
    /// backward computed: a frozen part has none).
    fn record_grad_copies(&self, list: &mut CommandList, bs: &BackboneStep) {
        for s in &bs.stages {
            for (name, off, len) in &s.grads.names {
                self.copy_grad(list, (&s.grads.buf, *off, *len), name);
            }
        }
        let Some(feat) = &bs.featurenet else { return };
        let mut at = 0;
        for t in learnable() {
            self.copy_grad(list, (feat, at, t.len), &t.name);
            at += t.len;
        }
    }
}

/// The stage-1 depth of every item, `[B, H/2, W/2]`.
fn stage1_depth(gpu: &Gpu, bs: &BackboneStep) -> Result<Vec<f32>> {
    let last: &[GpuTensor] = &bs.tapes.last().expect("three stages").iters[0].depth;
    let mut d = Vec::new();
    for t in last {
        d.extend(gpu.read(t)?);
    }
    Ok(d)
}

impl Steps for FullRun {
    /// Runs step `step` on a batch drawn with `rng`: the whole loss's terms.
    fn step(&self, opts: &TrainOptions, rng: &mut Rng, step: u64) -> Result<LossTerms> {
        let (gpu, views) = (&self.gpu, &self.views);
        let n_real = views.all.len() - views.n_synth;
        let mut pick = |r: &mut Rng| pick_view(r, views.n_synth, n_real, opts.real_share);
        let batch: FullInputs = full_batch(&views.all, opts.batch, opts.crop, rng, &mut pick)?;
        let dev = DeviceInputs::upload(gpu, &batch);
        let mut list = CommandList::new();
        let bs = record_backbone_step(
            gpu,
            &mut list,
            (&self.feat, &self.stages),
            &dev.backbone(&batch, true, self.freeze.reach()),
            &opts.loss,
        )?;
        gpu.run(&list)?;
        let (gt, mask) = (&batch.truth[0].0, &batch.truth[0].1);
        self.graph
            .write_inputs(gpu, &batch.view(0), &stage1_depth(gpu, &bs)?, gt, mask, &batch.range())?;
        gpu.run(&self.graph.list)?;
        let mut update = CommandList::new();
        self.record_grad_copies(&mut update, &bs);
        update.append(self.opt_list.clone());
        self.adam.set_step_lr(gpu, step, lr_at(opts.lr, &opts.lr_milestones, step));
        gpu.run(&update)?;
        let mut terms = read_terms(gpu, &self.graph.terms)?;
        let pm = gpu.read_range(&bs.terms, 0, bs.tapes.iter().map(|t| t.iters.len()).sum())?;
        (terms.total, terms.depth) = whole_loss(&opts.loss, &terms, &pm);
        let bad = non_finite_term(&terms).or_else(|| pm.iter().any(|v| !v.is_finite()).then_some("PatchMatch depth"));
        check_finite(step, &terms, bad, opts)?;
        Ok(terms)
    }

    fn checkpoint(&self, opts: &TrainOptions, state: &mut TrainState, history: &[(u64, LossTerms)]) -> Result<PathBuf> {
        save_run_checkpoint(&self.gpu, (&self.hp, &self.m, &self.v), opts, state, history)
    }

    /// Every `--val-every` steps and at the end: the current whole model on the validation views.
    fn after(&self, opts: &TrainOptions, step: u64, last: bool, report: &mut dyn FnMut(Event)) -> Result<()> {
        let Some(val) = &self.validator else { return Ok(()) };
        if step.is_multiple_of(opts.val_every) || last {
            let weights = Weights::from_pairs(self.hp.download(&self.gpu)?);
            log_validation(opts, step, &val.run(&self.gpu, &weights)?, report)?;
        }
        Ok(())
    }
}

fn check_full(opts: &TrainOptions) -> Result<()> {
    let (h, w) = opts.crop;
    if h % 16 != 0 || w % 16 != 0 {
        return Err(Error::Invalid(format!(
            "train --full: --crop {w}x{h}: the whole network needs a crop whose sides are multiples of 16"
        )));
    }
    if opts.src_views < 2 {
        return Err(Error::Invalid(
            "train --full: the PatchMatch stages need --src-views 2 or more".into(),
        ));
    }
    Ok(())
}

/// Trains the whole network; returns the path of the final weights (`out/ddlmvs.safetensors`).
pub fn train_full(gpu: &Arc<Gpu>, opts: &TrainOptions, freeze: Freeze, report: &mut dyn FnMut(Event)) -> Result<PathBuf> {
    check_full(opts)?;
    std::fs::create_dir_all(&opts.out).map_err(|e| Error::io(&opts.out, e))?;
    let views = load_views(opts)?;
    let n_views = views.all.len();
    // no flips in --full (the crops keep their cameras): the config says so
    let no_flip = TrainOptions {
        flip: false,
        ..opts.clone()
    };
    let config = format!("{{\"full\": \"{freeze:?}\", \"run\": {}}}", config_text(&no_flip));
    let mut state = initial_state(opts, &config)?;
    let run = FullRun::new(gpu, opts, &state, (freeze, views))?;
    let mut history = read_history(&opts.out.join("loss.jsonl"), state.step)?;
    report(Event::Start {
        from: state.step,
        to: opts.steps,
        views: n_views,
        params: run.hp.n_params,
    });
    run_steps(&run, opts, &mut state, &mut history, report)?;
    let sd: StateDict = run.hp.download(gpu)?.into_iter().collect();
    let mut meta = BTreeMap::new();
    meta.insert("source".to_string(), format!("ddlmvs {} train --full", env!("CARGO_PKG_VERSION")));
    meta.insert("step".to_string(), state.step.to_string());
    meta.insert("config".to_string(), config);
    let path = opts.out.join("ddlmvs.safetensors");
    save_safetensors(&path, &sd, Some(&meta))?;
    Ok(path)
}
