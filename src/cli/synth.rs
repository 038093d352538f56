//! `ddlmvs synth`: render a procedural scene with exact ground truth.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::synth::{PhotoAtlas, PhotoOptions, Photometric, SynthParams, render_scene_with_progress};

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
    /// Folder of photographs (.png/.jpg/.jpeg, the first 64 by name, each downscaled to at most
    /// 512 px): every primitive takes a seeded crop of one of them instead of its procedural texture.
    #[arg(long, value_name = "DIR")]
    pub textures: Option<PathBuf>,
    /// With --textures: probability that a primitive takes the crop of one it overlaps in depth.
    #[arg(long, default_value_t = 0.3, value_name = "P")]
    pub shared_crop: f32,
    /// With --textures: albedo = procedural·(1 − MIX) + photo·MIX.
    #[arg(long, default_value_t = 1.0, value_name = "MIX")]
    pub photo_mix: f32,
    /// Per-view camera variation: exposure (±0.35 stop), white balance (±6 %), blur (σ ≤ 0.8 px),
    /// vignetting (≤ 25 % at the corners), sensor noise (σ ≤ 3 levels), seeded.
    #[arg(long)]
    pub photometric: bool,
}

/// The photo textures and crop options of `--textures`, `--shared-crop`, `--photo-mix`.
pub fn photo_textures(dir: Option<&Path>, shared_crop: f32, mix: f32) -> Result<(Option<Arc<PhotoAtlas>>, PhotoOptions)> {
    for (name, v) in [("--shared-crop", shared_crop), ("--photo-mix", mix)] {
        if !(0.0..=1.0).contains(&v) {
            return Err(Error::Invalid(format!("{name} must be in [0, 1], got {v}")));
        }
    }
    let atlas = dir.map(|d| PhotoAtlas::load_dir(d, "--textures")).transpose()?;
    Ok((atlas.map(Arc::new), PhotoOptions { shared_crop, mix }))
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
    let (textures, photo) = photo_textures(a.textures.as_deref(), a.shared_crop, a.photo_mix)?;
    if let Some(t) = &textures {
        eprintln!(
            "photo textures: {} photos, {:.1} MiB atlas",
            t.tiles.len(),
            t.bytes().len() as f64 / (1 << 20) as f64
        );
    }
    let gpu = Gpu::new()?;
    eprintln!("device: {}", gpu.adapter_name);
    let p = SynthParams {
        seed: a.seed,
        views: a.views,
        width,
        height,
        lighting_changes: a.lighting,
        textures,
        photo,
        photometric: a.photometric.then(Photometric::default),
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
