//! `ddlmvs tune`: measures the convolution tilings of a model's layers on
//! this device and remembers the fastest per layer shape (src/nn/conv_tune.rs).

use crate::engine::{Engine, EngineConfig};
use crate::error::Result;
use crate::model::{HeadKind, Weights};
use crate::nn::conv_tune;

#[derive(clap::Args, Debug)]
pub struct TuneArgs {
    /// Image size to tune for, WIDTHxHEIGHT (the layer shapes depend on it).
    #[arg(long, default_value = "640x480")]
    pub size: String,
    /// Heads whose layers to tune.
    #[arg(long, default_value = "both", value_parser = ["patchmatchnet", "ddl", "both"])]
    pub head: String,
    /// Source views per reference view.
    #[arg(long, default_value_t = 4)]
    pub src_views: usize,
}

pub fn run(a: &TuneArgs) -> Result<()> {
    let (w, h) = super::synth::parse_size(&a.size)?;
    let heads: &[HeadKind] = match a.head.as_str() {
        "patchmatchnet" => &[HeadKind::PatchmatchNet],
        "ddl" => &[HeadKind::Ddl],
        _ => &[HeadKind::PatchmatchNet, HeadKind::Ddl],
    };
    conv_tune::set_tuning(true);
    let mut adapter = String::new();
    for &head in heads {
        let config = EngineConfig {
            head: Some(head),
            ..EngineConfig::default()
        };
        let engine = Engine::new(&Weights::load_for_head(None, Some(head))?, config)?;
        adapter = engine.gpu.adapter_name.clone();
        eprintln!("tuning the convolutions of {head:?} at {w}x{h} on {adapter} (layer shapes already tuned are skipped)");
        // recording every kernel of a view measures each layer shape not yet in the file
        engine.kernels_for((h, w), a.src_views)?;
    }
    let tuned = conv_tune::measured();
    println!(
        "{:<44} {:>8} {:>9} {:>9} {:>8}  best",
        "layer", "GFLOP", "default", "best", "GFLOP/s"
    );
    for t in &tuned {
        let default = t.trials.first().map_or(f64::NAN, |x| x.seconds);
        let best = t.best_seconds();
        let gflop = 2.0 * t.macs as f64 / 1e9;
        println!(
            "{:<44} {gflop:>8.3} {:>7.1}ms {:>7.1}ms {:>8.1}  px{} cob{} {}",
            t.key,
            default * 1e3,
            best * 1e3,
            gflop / best,
            t.best.px,
            t.best.cob,
            if t.best.sg { "subgroup" } else { "lane" }
        );
    }
    match conv_tune::table_path(&adapter) {
        Some(p) => println!("{} layer shapes measured; the table is in {}", tuned.len(), p.display()),
        None => println!(
            "{} layer shapes measured; no cache folder (set DDLMVS_CACHE_DIR), so nothing was kept",
            tuned.len()
        ),
    }
    Ok(())
}
