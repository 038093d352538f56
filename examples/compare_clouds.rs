//! Two fused clouds of one scene side by side: the `fused_preview.png` pictures of
//! `ddlmvs run` output folders, captioned with their point counts, in one PNG.
//!
//! ```sh
//! cargo run --release --example compare_clouds -- out/temple_pm out/temple_ddl \
//!     --labels PatchmatchNet,DDL --title "temple, 16 views" --out docs/temple_heads.png
//! ```

use std::path::PathBuf;

use clap::Parser;
use ddlmvs::fusion::ply::read_ply;
use ddlmvs::io::image::{load_rgb, write_png_atomic};
use ddlmvs::plot::{Tile, render_panel};

#[derive(Parser, Debug)]
struct Args {
    /// `ddlmvs run` output folders (each with fused.ply and fused_preview.png).
    #[arg(required = true, num_args = 1..)]
    runs: Vec<PathBuf>,
    /// Names of the runs, comma-separated.
    #[arg(long, value_delimiter = ',')]
    labels: Vec<String>,
    #[arg(long, default_value = "fused clouds")]
    title: String,
    #[arg(long)]
    out: PathBuf,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a = Args::parse();
    if !a.labels.is_empty() && a.labels.len() != a.runs.len() {
        return Err(format!("{} labels for {} runs", a.labels.len(), a.runs.len()).into());
    }
    let mut captions = Vec::new();
    let mut images = Vec::new();
    for (i, run) in a.runs.iter().enumerate() {
        let cloud = read_ply(&run.join("fused.ply"))?;
        let img = load_rgb(&run.join("fused_preview.png"))?;
        let name = a.labels.get(i).cloned().unwrap_or_else(|| run.display().to_string());
        println!("{name}: {} points", cloud.len());
        captions.push(format!("{name}: {} points", cloud.len()));
        images.push(img);
    }
    let tiles: Vec<Tile> = images
        .iter()
        .zip(&captions)
        .map(|(img, c)| Tile {
            caption: c,
            width: img.width,
            height: img.height,
            rgb: &img.data,
        })
        .collect();
    let (w, h, px) = render_panel(&a.title, &tiles, tiles.len(), 1)?;
    write_png_atomic(&a.out, w, h, &px)?;
    println!("written to {}", a.out.display());
    Ok(())
}
