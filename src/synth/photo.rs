//! Photo textures: a folder of photographs packed into one bounded atlas, and the
//! crops primitives take from it (assigned per scene by [`super::world::assign_crops`]).
//!
//! The atlas holds every photo downscaled by an integer box filter until its longer
//! side is at most [`MAX_SIDE`] pixels, one `u32` per pixel (`r | g << 8 | b << 16`),
//! photos one after the other. At most [`MAX_PHOTOS`] photos are kept (the first
//! ones by file name), so the atlas never exceeds 64 MiB, one storage binding.
//!
//! A primitive's crop maps its surface coordinates (metres, along the two local
//! axes closest to the surface plane) to photo pixels: `origin + scale · uv`,
//! mirrored at the photo's borders. With probability [`PhotoOptions::shared_crop`]
//! a primitive takes the crop of an earlier primitive that overlaps it in depth
//! (their bounds overlap across the image plane, at different depths), its origin
//! shifted by their offset across the image plane, so that depth edge has the same
//! texture, often the same part of the photo, on both sides.

use std::path::{Path, PathBuf};

use super::prng::Prng;
use crate::error::{Error, Result};
use crate::io::image::{RgbImage, load_rgb};

/// Longest side of a photo in the atlas, pixels.
pub const MAX_SIDE: usize = 512;
/// Most photos kept: `MAX_PHOTOS · MAX_SIDE² · 4` bytes = 64 MiB.
pub const MAX_PHOTOS: usize = 64;

/// One photo's place in the atlas.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tile {
    /// First pixel (word) of the photo in [`PhotoAtlas::pixels`].
    pub offset: usize,
    pub width: usize,
    pub height: usize,
}

/// Downscaled photos packed for the renderer.
#[derive(Clone, PartialEq)]
pub struct PhotoAtlas {
    pub tiles: Vec<Tile>,
    /// `r | g << 8 | b << 16` per pixel, tiles one after the other.
    pub pixels: Vec<u32>,
    /// Where each photo came from (file names, or a label for in-memory images).
    pub sources: Vec<PathBuf>,
}

impl std::fmt::Debug for PhotoAtlas {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PhotoAtlas({} photos, {} pixels)", self.tiles.len(), self.pixels.len())
    }
}

/// How photo crops are assigned.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PhotoOptions {
    /// Probability that a primitive reuses the crop of a primitive it overlaps in depth.
    pub shared_crop: f32,
    /// Albedo = procedural · (1 − mix) + photo · mix; 1 = photo only.
    pub mix: f32,
}

impl Default for PhotoOptions {
    fn default() -> Self {
        PhotoOptions {
            shared_crop: 0.3,
            mix: 1.0,
        }
    }
}

/// A primitive's photo crop (packed in its last two vec4).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PhotoCrop {
    pub tile: Tile,
    /// Photo pixel of surface coordinate (0, 0).
    pub origin: [f32; 2],
    /// Photo pixels per metre of surface.
    pub scale: f32,
    pub mix: f32,
}

fn is_image(p: &Path) -> bool {
    let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    matches!(ext.as_str(), "png" | "jpg" | "jpeg")
}

/// Box-filters `img` by the smallest integer factor that brings its longer side to ≤ [`MAX_SIDE`].
pub fn downscale(img: &RgbImage) -> RgbImage {
    let f = img.width.max(img.height).div_ceil(MAX_SIDE).max(1);
    if f == 1 {
        return img.clone();
    }
    let (w, h) = ((img.width / f).max(1), (img.height / f).max(1));
    let mut out = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let mut sum = [0u32; 3];
            for yy in y * f..((y + 1) * f).min(img.height) {
                for xx in x * f..((x + 1) * f).min(img.width) {
                    let i = (yy * img.width + xx) * 3;
                    (0..3).for_each(|c| sum[c] += img.data[i + c] as u32);
                }
            }
            let n = ((((y + 1) * f).min(img.height) - y * f) * (((x + 1) * f).min(img.width) - x * f)) as u32;
            let o = (y * w + x) * 3;
            (0..3).for_each(|c| out.data[o + c] = ((sum[c] + n / 2) / n) as u8);
        }
    }
    out
}

impl PhotoAtlas {
    /// Packs in-memory images (each downscaled as in [`downscale`]); the first [`MAX_PHOTOS`] are kept.
    pub fn from_images(images: &[RgbImage], sources: Vec<PathBuf>) -> Result<Self> {
        let mut a = PhotoAtlas {
            tiles: vec![],
            pixels: vec![],
            sources,
        };
        a.sources.truncate(MAX_PHOTOS);
        for img in images.iter().take(MAX_PHOTOS) {
            if img.width < 2 || img.height < 2 {
                return Err(Error::Invalid(format!(
                    "photo textures: a {}x{} image is too small",
                    img.width, img.height
                )));
            }
            let s = downscale(img);
            a.tiles.push(Tile {
                offset: a.pixels.len(),
                width: s.width,
                height: s.height,
            });
            a.pixels.extend(
                s.data
                    .chunks_exact(3)
                    .map(|p| p[0] as u32 | (p[1] as u32) << 8 | (p[2] as u32) << 16),
            );
        }
        if a.tiles.is_empty() {
            return Err(Error::Invalid("photo textures: no images".into()));
        }
        Ok(a)
    }

    /// Loads every .png/.jpg/.jpeg of `dir` (sorted by name, the first [`MAX_PHOTOS`]).
    /// `option` names the command-line option in error messages.
    pub fn load_dir(dir: &Path, option: &str) -> Result<Self> {
        let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
        let mut files: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && is_image(p))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(Error::Invalid(format!(
                "{option} {}: no .png, .jpg or .jpeg images in this folder",
                dir.display()
            )));
        }
        files.truncate(MAX_PHOTOS);
        let mut images = Vec::with_capacity(files.len());
        for f in &files {
            let img = load_rgb(f).map_err(|e| Error::Invalid(format!("{option}: {e}")))?;
            images.push(downscale(&img));
        }
        Self::from_images(&images, files).map_err(|e| Error::Invalid(format!("{option} {}: {e}", dir.display())))
    }

    /// Bytes of the atlas buffer.
    pub fn bytes(&self) -> &[u8] {
        bytemuck::cast_slice(&self.pixels)
    }
}

/// Draws one photo-like image: a colour gradient, blocky and fine noise, and hard-edged
/// discs and bars of other colours (texture edges inside a flat surface).
fn photo_like_one(rng: &mut Prng, w: usize, h: usize) -> RgbImage {
    let mut vec = |n: usize, lo: f64, hi: f64| -> Vec<f32> { (0..n).map(|_| rng.range(lo, hi) as f32).collect() };
    let (c0, c1, coarse) = (vec(3, 40.0, 220.0), vec(3, 40.0, 220.0), vec(16 * 16, -35.0, 35.0));
    let shapes: Vec<Vec<f32>> = (0..24).map(|_| vec(6, 0.0, 1.0)).collect();
    let fine = vec(w * h, -12.0, 12.0);
    let mut img = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let (u, v) = (x as f32 / w as f32, y as f32 / h as f32);
            let n = coarse[((v * 15.0) as usize) * 16 + (u * 15.0) as usize] + fine[y * w + x];
            let mut c: Vec<f32> = (0..3).map(|i| c0[i] + (c1[i] - c0[i]) * u + n).collect();
            for s in &shapes {
                let inside = if s[5] < 0.5 {
                    (u - s[0]).powi(2) + (v - s[1]).powi(2) < (0.12 * s[2]).powi(2)
                } else {
                    (u - s[0]).abs() < 0.2 * s[2] && (v - s[1]).abs() < 0.03
                };
                if inside {
                    c = (0..3).map(|i| 255.0 * s[3 + i] * 0.8 + 25.0 + 0.3 * n).collect();
                }
            }
            (0..3).for_each(|i| img.data[(y * w + x) * 3 + i] = c[i].clamp(0.0, 255.0) as u8);
        }
    }
    img
}

/// `count` procedurally made photo-like images (`240 + 40·k` × 180), from `seed`: a stand-in
/// texture folder for tests and pictures that must not depend on real photographs.
pub fn photo_like(count: usize, seed: u64) -> Vec<RgbImage> {
    let mut rng = Prng::new(seed ^ 0x7047_0704);
    (0..count).map(|k| photo_like_one(&mut rng, 240 + 40 * k, 180)).collect()
}
