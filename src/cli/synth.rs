//! `ddlmvs synth`: render a procedural scene with exact ground truth.

use std::path::PathBuf;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::synth::{SynthParams, render_scene_with_progress};

#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// Output folder (MVSNet layout plus depth_gt/ and mask/).
    pub out: PathBuf,
    /// Scene seed: the same seed gives the same scene, bit for bit.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Number of views.
    #[arg(long, default_value_t = 8)]
    pub views: usize,
    /// Image size WIDTHxHEIGHT.
    #[arg(long, default_value = "640x480")]
    pub size: String,
    /// Change light direction, intensity and colour from view to view.
    #[arg(long)]
    pub lighting: bool,
}

pub fn parse_size(s: &str) -> Result<(usize, usize)> {
    let bad = || Error::Invalid(format!("--size: `{s}` is not WIDTHxHEIGHT, e.g. 640x480"));
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let (w, h): (usize, usize) = (w.trim().parse().map_err(|_| bad())?, h.trim().parse().map_err(|_| bad())?);
    if w == 0 || h == 0 {
        return Err(bad());
    }
    Ok((w, h))
}

pub fn run(a: &SynthArgs) -> Result<()> {
    let (width, height) = parse_size(&a.size)?;
    if a.views == 0 {
        return Err(Error::Invalid("--views must be at least 1".into()));
    }
    if width % 8 != 0 || height % 8 != 0 {
        eprintln!("note: {width}x{height} is not a multiple of 8; PatchmatchNet will resize it");
    }
    let gpu = Gpu::new()?;
    eprintln!("device: {}", gpu.adapter_name);
    let p = SynthParams {
        seed: a.seed,
        views: a.views,
        width,
        height,
        lighting_changes: a.lighting,
    };
    let bar = ProgressBar::new(2 * a.views as u64);
    bar.set_style(ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} {msg}").unwrap());
    let t0 = Instant::now();
    bar.set_message("rendering");
    let scene = render_scene_with_progress(&gpu, &p, |i, _| bar.set_position(i as u64))?;
    let t_render = t0.elapsed().as_secs_f64();
    bar.set_message("writing");
    scene.write_mvsnet_with_progress(&a.out, |i, n| bar.set_position((n + i) as u64))?;
    bar.finish_and_clear();
    let valid: usize = scene.masks.iter().map(|m| m.iter().filter(|&&v| v).count()).sum();
    let (lo, hi) = scene
        .cameras
        .iter()
        .fold((f32::INFINITY, 0f32), |(l, h), c| (l.min(c.depth_min), h.max(c.depth_max)));
    eprintln!(
        "seed {}: {} primitives, {} views of {width}x{height} rendered in {t_render:.2} s ({:.1} ms per view), {:.2} % valid pixels, depth bounds {lo:.3}..{hi:.3}; written to {}",
        a.seed,
        scene.desc.primitives.len(),
        a.views,
        1000.0 * t_render / a.views as f64,
        100.0 * valid as f64 / (a.views * width * height) as f64,
        a.out.display()
    );
    Ok(())
}
