//! Measures that show the DDL head's failure modes the day they appear (issue 18):
//! whether the edge map follows depth edges or image texture, whether the two
//! modes of the mixture are both in use at depth edges, and whether the depth is
//! biased. All on the host, on maps of one view (row-major `w`×`h`).
//!
//! - *Depth edges*: SPEC 7.2's second difference of the ground truth above 1 % of
//!   the view's depth span ([`EDGE_GT_FRACTION`]), dilated by 1 px.
//! - *Texture edges*: among the valid pixels, the [`TEXTURE_SHARE`] with the
//!   strongest image gradient (Sobel on the mean of R, G and B), keeping those at
//!   least [`TEXTURE_CLEARANCE`] px (Chebyshev) from any depth edge.
//! - *Edge contrast*: the mean edge value on depth edges over the mean on texture
//!   edges; 1 means the map cannot tell them apart.

use crate::eval::edges::{EDGE_GT_FRACTION, edge_ground_truth};

/// Share of the valid pixels, by image-gradient strength, that are texture-edge candidates.
pub const TEXTURE_SHARE: f64 = 0.2;
/// Texture edges lie at least this many pixels from any depth edge.
pub const TEXTURE_CLEARANCE: usize = 4;
/// π0 strictly inside this interval counts as "both modes carry weight".
pub const BOTH_MODES: (f32, f32) = (0.2, 0.8);

/// `mask` dilated by `r` pixels (a (2r+1)² square), separably.
pub fn dilate(mask: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
    let mut rows = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let (a, b) = (x.saturating_sub(r), (x + r).min(w - 1));
            rows[y * w + x] = (a..=b).any(|k| mask[y * w + k]);
        }
    }
    let mut out = vec![false; w * h];
    for y in 0..h {
        let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
        for x in 0..w {
            out[y * w + x] = (a..=b).any(|k| rows[k * w + x]);
        }
    }
    out
}

/// Depth edges of a ground-truth map: SPEC 7.2 with τ = 1 % of `span`, dilated 1 px.
pub fn depth_edges(gt: &[f32], w: usize, h: usize, span: f32) -> Vec<bool> {
    dilate(&edge_ground_truth(gt, w, h, EDGE_GT_FRACTION * span.abs()), w, h, 1)
}

/// Sobel gradient magnitude of a `[3, H, W]` image's grey level (mean of the channels).
pub fn gradient_magnitude(image: &[f32], w: usize, h: usize) -> Vec<f32> {
    let n = w * h;
    assert_eq!(image.len(), 3 * n, "image must be [3, H, W]");
    let grey: Vec<f32> = (0..n).map(|i| (image[i] + image[n + i] + image[2 * n + i]) / 3.0).collect();
    let g = |x: isize, y: isize| grey[(y.clamp(0, h as isize - 1) as usize) * w + x.clamp(0, w as isize - 1) as usize];
    let mut out = vec![0f32; n];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let gx = g(x + 1, y - 1) + 2.0 * g(x + 1, y) + g(x + 1, y + 1) - g(x - 1, y - 1) - 2.0 * g(x - 1, y) - g(x - 1, y + 1);
            let gy = g(x - 1, y + 1) + 2.0 * g(x, y + 1) + g(x + 1, y + 1) - g(x - 1, y - 1) - 2.0 * g(x, y - 1) - g(x + 1, y - 1);
            out[y as usize * w + x as usize] = (gx * gx + gy * gy).sqrt();
        }
    }
    out
}

/// Texture edges (see the module docs): strong image gradients far from depth edges.
pub fn texture_edges(gradient: &[f32], valid: &[bool], depth_edge: &[bool], w: usize, h: usize) -> Vec<bool> {
    let mut strengths: Vec<f32> = gradient.iter().zip(valid).filter(|(_, v)| **v).map(|(g, _)| *g).collect();
    if strengths.is_empty() {
        return vec![false; w * h];
    }
    strengths.sort_by(|a, b| b.total_cmp(a));
    let k = ((strengths.len() as f64 * TEXTURE_SHARE).ceil() as usize).clamp(1, strengths.len());
    let cut = strengths[k - 1];
    let near = dilate(depth_edge, w, h, TEXTURE_CLEARANCE);
    (0..w * h)
        .map(|i| valid[i] && !near[i] && gradient[i] >= cut && gradient[i] > 0.0)
        .collect()
}

/// Sums behind the edge contrast, so that views pool by adding.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EdgeContrast {
    pub depth_edge_sum: f64,
    pub depth_edge_n: u64,
    pub texture_edge_sum: f64,
    pub texture_edge_n: u64,
}

impl EdgeContrast {
    /// One view: `edge` the predicted edge map, `image` `[3, H, W]`, `span` the depth range.
    pub fn of_view(edge: &[f32], image: &[f32], gt: &[f32], valid: &[bool], w: usize, h: usize, span: f32) -> Self {
        let de = depth_edges(gt, w, h, span);
        let te = texture_edges(&gradient_magnitude(image, w, h), valid, &de, w, h);
        let mut c = EdgeContrast::default();
        for i in 0..w * h {
            if de[i] && valid[i] {
                c.depth_edge_sum += edge[i] as f64;
                c.depth_edge_n += 1;
            }
            if te[i] {
                c.texture_edge_sum += edge[i] as f64;
                c.texture_edge_n += 1;
            }
        }
        c
    }
    pub fn merge(&mut self, o: &EdgeContrast) {
        self.depth_edge_sum += o.depth_edge_sum;
        self.depth_edge_n += o.depth_edge_n;
        self.texture_edge_sum += o.texture_edge_sum;
        self.texture_edge_n += o.texture_edge_n;
    }
    /// Mean edge value on depth edges over that on texture edges (NaN when either is empty).
    pub fn contrast(&self) -> f64 {
        let d = self.depth_edge_sum / self.depth_edge_n as f64;
        let t = self.texture_edge_sum / self.texture_edge_n as f64;
        if self.depth_edge_n == 0 || self.texture_edge_n == 0 {
            f64::NAN
        } else {
            d / t.max(1e-12)
        }
    }
}

/// Sums behind the mixture's health over valid pixels and over depth-edge pixels.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MixtureHealth {
    pub valid: u64,
    pub pi0_sum: f64,
    pub sigma0_sum: f64,
    pub sigma1_sum: f64,
    /// |error| of the better mode per pixel (the oracle).
    pub oracle_abs_sum: f64,
    pub edge_n: u64,
    /// Depth-edge pixels with π0 inside [`BOTH_MODES`].
    pub edge_both: u64,
    /// Depth-edge pixels where the mode not chosen is closer to the ground truth.
    pub edge_oracle_better: u64,
}

/// The mixture's channels for one view, `[H, W]` each (metric depths).
pub struct MixtureView<'a> {
    pub mu0: &'a [f32],
    pub mu1: &'a [f32],
    pub sigma0: &'a [f32],
    pub sigma1: &'a [f32],
    pub pi0: &'a [f32],
    /// The chosen depth.
    pub depth: &'a [f32],
}

impl MixtureHealth {
    /// One view (the bias of the chosen depth is in [`crate::eval::DepthMetrics::mean_signed`]).
    pub fn of_view(m: &MixtureView, gt: &[f32], valid: &[bool], w: usize, h: usize, span: f32) -> Self {
        let de = depth_edges(gt, w, h, span);
        let mut s = MixtureHealth::default();
        for i in 0..w * h {
            if !valid[i] || !m.depth[i].is_finite() {
                continue;
            }
            let g = gt[i] as f64;
            s.valid += 1;
            s.pi0_sum += m.pi0[i] as f64;
            s.sigma0_sum += m.sigma0[i] as f64;
            s.sigma1_sum += m.sigma1[i] as f64;
            let (e0, e1) = ((m.mu0[i] as f64 - g).abs(), (m.mu1[i] as f64 - g).abs());
            s.oracle_abs_sum += e0.min(e1);
            if de[i] {
                s.edge_n += 1;
                s.edge_both += (m.pi0[i] > BOTH_MODES.0 && m.pi0[i] < BOTH_MODES.1) as u64;
                let chosen = (m.depth[i] as f64 - g).abs();
                s.edge_oracle_better += (e0.min(e1) < chosen) as u64;
            }
        }
        s
    }
    pub fn merge(&mut self, o: &MixtureHealth) {
        self.valid += o.valid;
        self.pi0_sum += o.pi0_sum;
        self.sigma0_sum += o.sigma0_sum;
        self.sigma1_sum += o.sigma1_sum;
        self.oracle_abs_sum += o.oracle_abs_sum;
        self.edge_n += o.edge_n;
        self.edge_both += o.edge_both;
        self.edge_oracle_better += o.edge_oracle_better;
    }
    fn per_valid(&self, x: f64) -> f64 {
        if self.valid == 0 { f64::NAN } else { x / self.valid as f64 }
    }
    fn per_edge(&self, x: u64) -> f64 {
        if self.edge_n == 0 {
            f64::NAN
        } else {
            x as f64 / self.edge_n as f64
        }
    }
    pub fn mean_pi0(&self) -> f64 {
        self.per_valid(self.pi0_sum)
    }
    /// Mean σ0 over mean σ1.
    pub fn sigma_ratio(&self) -> f64 {
        self.sigma0_sum / self.sigma1_sum.max(1e-30)
    }
    pub fn oracle_mae(&self) -> f64 {
        self.per_valid(self.oracle_abs_sum)
    }
    pub fn edge_both_share(&self) -> f64 {
        self.per_edge(self.edge_both)
    }
    pub fn edge_oracle_better_share(&self) -> f64 {
        self.per_edge(self.edge_oracle_better)
    }
    /// One line for logs and tables.
    pub fn summary(&self) -> String {
        format!(
            "π0 {:.3} / π1 {:.3}, σ0/σ1 {:.2}, at depth edges both modes {:.1} % and oracle better {:.1} %, oracle MAE {:.4}",
            self.mean_pi0(),
            1.0 - self.mean_pi0(),
            self.sigma_ratio(),
            100.0 * self.edge_both_share(),
            100.0 * self.edge_oracle_better_share(),
            self.oracle_mae()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 16x12 step in depth at x = 8 and, on the left half, a vertical texture
    /// stripe at x = 2 that has no depth change.
    fn step_scene() -> (usize, usize, Vec<f32>, Vec<f32>) {
        let (w, h) = (16, 12);
        let gt: Vec<f32> = (0..w * h).map(|i| if i % w < 8 { 100.0 } else { 200.0 }).collect();
        let mut image = vec![0.5f32; 3 * w * h];
        for c in 0..3 {
            for y in 0..h {
                image[c * w * h + y * w + 2] = 1.0;
            }
        }
        (w, h, gt, image)
    }

    #[test]
    fn contrast_separates_depth_edges_from_texture_edges() {
        let (w, h, gt, image) = step_scene();
        let valid = vec![true; w * h];
        // an edge map that fires on the depth step only, and one that fires on texture only
        let on_depth: Vec<f32> = (0..w * h).map(|i| if (7..=8).contains(&(i % w)) { 0.9 } else { 0.1 }).collect();
        let on_texture: Vec<f32> = (0..w * h).map(|i| if (1..=3).contains(&(i % w)) { 0.9 } else { 0.1 }).collect();
        let a = EdgeContrast::of_view(&on_depth, &image, &gt, &valid, w, h, 100.0);
        let b = EdgeContrast::of_view(&on_texture, &image, &gt, &valid, w, h, 100.0);
        println!("contrast: depth-edge map {:.2}, texture map {:.2}", a.contrast(), b.contrast());
        assert!(a.texture_edge_n > 0 && a.depth_edge_n > 0);
        assert!(a.contrast() > 3.0, "{a:?}");
        assert!(b.contrast() < 0.5, "{b:?}");
    }

    #[test]
    fn mixture_health_counts_modes_and_bias() {
        let (w, h, gt, _) = step_scene();
        let n = w * h;
        let valid = vec![true; n];
        // mode 0 follows the ground truth, mode 1 sits 10 behind; the head chooses mode 1
        let mu0 = gt.clone();
        let mu1: Vec<f32> = gt.iter().map(|g| g + 10.0).collect();
        let (s0, s1, pi0) = (vec![4.0; n], vec![2.0; n], vec![0.5; n]);
        let m = MixtureView {
            mu0: &mu0,
            mu1: &mu1,
            sigma0: &s0,
            sigma1: &s1,
            pi0: &pi0,
            depth: &mu1,
        };
        let hl = MixtureHealth::of_view(&m, &gt, &valid, w, h, 100.0);
        println!("{}", hl.summary());
        assert!((hl.sigma_ratio() - 2.0).abs() < 1e-9 && (hl.mean_pi0() - 0.5).abs() < 1e-9);
        assert_eq!(hl.edge_both_share(), 1.0);
        assert_eq!(hl.edge_oracle_better_share(), 1.0);
        assert_eq!(hl.oracle_mae(), 0.0);
        assert!(hl.edge_n > 0 && hl.edge_n < n as u64);
    }
}
