//! `ddlmvs precompile`: compiles the kernels of inference (both heads) at the
//! given image sizes and of a training step at the given crops, with the
//! driver's compiles spread over every core. On a driver that compiles at
//! first dispatch and keeps a disk cache (lavapipe and Mesa's shader cache),
//! later runs then start without compiling: the first `infer` or `train`
//! after an install, or a test suite whose processes each compile again.

use std::collections::BTreeMap;

use crate::engine::{Engine, EngineConfig};
use crate::error::{Error, Result};
use crate::gpu::CommandList;
use crate::gpu::registry::KernelSpec;
use crate::model::{HeadKind, Weights};
use crate::tensor::HostTensor;
use crate::train::adam::{Adam, AdamConfig};
use crate::train::head::{HeadParams, TrainGraph};
use crate::train::loss::LossConfig;
use crate::train::state::TrainState;

#[derive(clap::Args, Debug)]
pub struct PrecompileArgs {
    /// Image sizes for inference, WIDTHxHEIGHT (repeat the option for several).
    #[arg(long = "size", default_values = ["640x480"])]
    pub sizes: Vec<String>,
    /// Source views per reference view (a comma-separated list compiles each).
    #[arg(long, value_delimiter = ',', default_values_t = [4])]
    pub src_views: Vec<usize>,
    /// Training steps to compile, BATCHxHEIGHTxWIDTH (e.g. 4x128x160; repeat for several).
    #[arg(long = "train")]
    pub train: Vec<String>,
}

/// `BATCHxHEIGHTxWIDTH` of a training step.
fn parse_step(text: &str) -> Result<(usize, usize, usize)> {
    let parts: Vec<usize> = text.split('x').filter_map(|p| p.trim().parse().ok()).collect();
    match parts.as_slice() {
        [b, h, w] if *b > 0 && h % 8 == 0 && w % 8 == 0 && *h >= 16 && *w >= 16 => Ok((*b, *h, *w)),
        _ => Err(Error::Invalid(format!(
            "--train {text}: expected BATCHxHEIGHTxWIDTH with a batch of at least 1 and sides that are multiples of 8, at least 16 (e.g. 4x128x160)"
        ))),
    }
}

/// Every kernel of one training step (forward, loss, backward, Adam) of a freshly initialised head.
fn training_kernels(engine: &Engine, batch: usize, h: usize, w: usize) -> Result<Vec<KernelSpec>> {
    let gpu = &engine.gpu;
    let head: BTreeMap<String, HostTensor> = TrainState::fresh(1, "")
        .params
        .iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect();
    let hp = HeadParams::upload(gpu, &head)?;
    let graph = TrainGraph::record(gpu, &hp, batch, h, w, &LossConfig::default(), true)?;
    let mut list: CommandList = graph.list.clone();
    let adam = Adam::new(gpu, AdamConfig::default());
    let zeros = || crate::nn::fmap::ParamSlice::new(gpu.buffer(hp.n_params as u64 * 4), 0, hp.n_params);
    let (m, v) = (zeros(), zeros());
    adam.record_step(gpu, &mut list, &hp.all_params(), &hp.all_grads(), &m, &v);
    Ok(list.dispatches.iter().map(|d| d.kernel.clone()).collect())
}

pub fn run(a: &PrecompileArgs) -> Result<()> {
    // every option is checked before the device is opened
    let sizes: Vec<(usize, usize)> = a.sizes.iter().map(|s| super::synth::parse_size(s)).collect::<Result<_>>()?;
    let steps: Vec<(usize, usize, usize)> = a.train.iter().map(|s| parse_step(s)).collect::<Result<_>>()?;
    let mut specs = Vec::new();
    let mut gpu = None;
    for head in [HeadKind::PatchmatchNet, HeadKind::Ddl] {
        let config = EngineConfig {
            head: Some(head),
            ..EngineConfig::default()
        };
        let engine = Engine::new(&Weights::load_for_head(None, Some(head))?, config)?;
        for &(w, h) in &sizes {
            for &n in &a.src_views {
                specs.extend(engine.kernels_for((h, w), n)?);
            }
        }
        if head == HeadKind::PatchmatchNet {
            for &(b, h, w) in &steps {
                specs.extend(training_kernels(&engine, b, h, w)?);
            }
        }
        gpu.get_or_insert(engine.gpu.clone());
    }
    let gpu = gpu.expect("two heads were loaded");
    specs.sort_by_key(|s| s.key());
    specs.dedup_by_key(|s| s.key());
    eprintln!("compiling {} kernels on {}", specs.len(), gpu.adapter_name);
    let stats = gpu.prepare_specs_on_helpers(&specs)?;
    println!("{stats}");
    Ok(())
}
