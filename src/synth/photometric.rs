//! Per-view photometric variation of a rendered 8-bit image, on the CPU and seeded:
//! a mild Gaussian blur, exposure and white-balance gains, vignetting, then sensor
//! noise, each drawn per view within the bounds of [`Photometric`]. The geometry
//! (depth, mask) is untouched.

use super::prng::Prng;

/// Bounds of the per-view variation (each view draws its own values within them).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Photometric {
    /// Exposure change, stops: gain `2^e`, `e` uniform in `[−exposure, exposure]`.
    pub exposure: f32,
    /// White balance: per-channel gain uniform in `[1 − w, 1 + w]`.
    pub white_balance: f32,
    /// Sensor noise: Gaussian, standard deviation uniform in `[0, noise]` levels (of 255).
    pub noise: f32,
    /// Blur: Gaussian of standard deviation uniform in `[0, blur]` pixels (3-tap, separable).
    pub blur: f32,
    /// Vignetting: brightness falls by up to this share at the image corners.
    pub vignette: f32,
}

impl Default for Photometric {
    fn default() -> Self {
        Photometric {
            exposure: 0.35,
            white_balance: 0.06,
            noise: 3.0,
            blur: 0.8,
            vignette: 0.25,
        }
    }
}

/// One view's drawn values.
struct Draw {
    gain: [f32; 3],
    sigma_noise: f32,
    sigma_blur: f32,
    vignette: f32,
}

fn draw(p: &Photometric, rng: &mut Prng) -> Draw {
    let e = rng.range(-p.exposure as f64, p.exposure as f64).exp2() as f32;
    let wb = [0; 3].map(|_| rng.range(1.0 - p.white_balance as f64, 1.0 + p.white_balance as f64) as f32);
    Draw {
        gain: wb.map(|g| g * e),
        sigma_noise: rng.range(0.0, p.noise as f64) as f32,
        sigma_blur: rng.range(0.0, p.blur as f64) as f32,
        vignette: rng.range(0.0, p.vignette as f64) as f32,
    }
}

/// 3-tap separable Gaussian of `sigma` over interleaved RGB (edges clamped).
fn blur3(v: &mut [f32], w: usize, h: usize, sigma: f32) {
    if sigma < 0.05 {
        return;
    }
    let side = (-0.5 / (sigma * sigma)).exp();
    let (k0, k1) = (1.0 / (1.0 + 2.0 * side), side / (1.0 + 2.0 * side));
    let src = v.to_vec();
    for y in 0..h {
        for x in 0..w {
            let (l, r) = (x.saturating_sub(1), (x + 1).min(w - 1));
            for c in 0..3 {
                let at = |xx: usize| src[(y * w + xx) * 3 + c];
                v[(y * w + x) * 3 + c] = k0 * at(x) + k1 * (at(l) + at(r));
            }
        }
    }
    let src = v.to_vec();
    for y in 0..h {
        let (u, d) = (y.saturating_sub(1), (y + 1).min(h - 1));
        for x in 0..w {
            for c in 0..3 {
                let at = |yy: usize| src[(yy * w + x) * 3 + c];
                v[(y * w + x) * 3 + c] = k0 * at(y) + k1 * (at(u) + at(d));
            }
        }
    }
}

/// Applies view `view`'s variation (drawn from `seed`) to `rgb` (HWC u8) in place.
pub fn apply(rgb: &mut [u8], w: usize, h: usize, p: &Photometric, seed: u64, view: usize) {
    let mut rng = Prng::new(seed ^ 0x0b5e_55ed ^ (view as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let d = draw(p, &mut rng);
    let mut v: Vec<f32> = rgb.iter().map(|&b| b as f32).collect();
    blur3(&mut v, w, h, d.sigma_blur);
    let (cx, cy) = ((w as f32 - 1.0) * 0.5, (h as f32 - 1.0) * 0.5);
    let r2max = (cx * cx + cy * cy).max(1.0);
    for y in 0..h {
        for x in 0..w {
            let r2 = ((x as f32 - cx).powi(2) + (y as f32 - cy).powi(2)) / r2max;
            let vig = 1.0 - d.vignette * r2;
            for c in 0..3 {
                let i = (y * w + x) * 3 + c;
                // Box-Muller from two uniforms
                let (u1, u2) = (rng.unit().max(1e-12), rng.unit());
                let g = ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32;
                let out = v[i] * d.gain[c] * vig + d.sigma_noise * g;
                rgb[i] = out.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}
