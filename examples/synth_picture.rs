//! Writes docs/synth_photo.png: one synthetic view with photo textures (procedurally made
//! photo-like images, `photo::photo_like`, so no real photograph is involved) beside its depth.
//!   cargo run --release --example synth_picture [OUT.png]

use std::sync::Arc;

use ddlmvs::gpu::Gpu;
use ddlmvs::io::image::{colourise, write_png_atomic};
use ddlmvs::synth::photo::{PhotoAtlas, photo_like};
use ddlmvs::synth::{Photometric, SynthParams, render_scene};

fn main() -> ddlmvs::error::Result<()> {
    let out = std::env::args().nth(1).unwrap_or_else(|| "docs/synth_photo.png".into());
    let (w, h) = (256, 192);
    let atlas = PhotoAtlas::from_images(&photo_like(6, 3), vec![])?;
    let p = SynthParams {
        seed: 4,
        views: 1,
        width: w,
        height: h,
        lighting_changes: true,
        textures: Some(Arc::new(atlas)),
        photometric: Some(Photometric::default()),
        ..Default::default()
    };
    let s = render_scene(&Gpu::new()?, &p)?;
    let depth: Vec<f32> = s.depths[0].iter().map(|&d| if d > 0.0 { 1.0 / d } else { f32::NAN }).collect();
    let c = &s.cameras[0];
    let colour = colourise(&depth, w, h, 1.0 / c.depth_max, 1.0 / c.depth_min);
    let mut both = vec![0u8; 2 * w * h * 3];
    for y in 0..h {
        let row = |img: &[u8]| img[y * w * 3..(y + 1) * w * 3].to_vec();
        both[y * 2 * w * 3..(y * 2 * w + w) * 3].copy_from_slice(&row(&s.images[0]));
        both[(y * 2 * w + w) * 3..(y + 1) * 2 * w * 3].copy_from_slice(&row(&colour));
    }
    write_png_atomic(std::path::Path::new(&out), 2 * w, h, &both)?;
    println!("wrote {out}: seed 4, {w}x{h}, photo textures and photometric variation, inverse depth beside");
    Ok(())
}
