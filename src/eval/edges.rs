//! The edge map against ground-truth depth discontinuities.
//!
//! Ground truth follows SPEC 7.2, the rule the edge loss trains on: a pixel is a
//! discontinuity when `|2g(y,x) − g(y,x−1) − g(y,x+1)| > τ` or the same along y; the
//! first and last column (row) have no horizontal (vertical) second difference. In
//! training τ = 5 depth units with depths scaled to a 500-unit range, so in scene
//! units τ = 1 % of the view's `depth_max − depth_min` ([`EDGE_GT_FRACTION`]).
//!
//! Predictions are binned in [`EdgeMetrics`] (100 bins of the edge probability,
//! separately for GT edges and non-edges), so precision and recall at any threshold
//! that is a multiple of 0.01 are exact, and views pool by adding counts.

/// τ of the edge ground truth as a fraction of the depth range (SPEC 7.2's τ = 5 over
/// training's 500-unit range).
pub const EDGE_GT_FRACTION: f32 = 0.01;

/// Bins of the edge probability in [`EdgeMetrics`].
pub const EDGE_BINS: usize = 100;

/// The threshold at which precision, recall and F1 are reported.
pub const EDGE_THRESHOLD: f64 = 0.5;

/// SPEC 7.2's edge ground truth of a `w`×`h` depth map (row-major), with τ in depth units.
pub fn edge_ground_truth(gt: &[f32], w: usize, h: usize, tau: f32) -> Vec<bool> {
    assert_eq!(gt.len(), w * h, "ground-truth size");
    let tau = tau as f64;
    let g = |x: usize, y: usize| gt[y * w + x] as f64;
    let mut out = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let horizontal = x > 0 && x + 1 < w && (2.0 * g(x, y) - g(x - 1, y) - g(x + 1, y)).abs() > tau;
            let vertical = y > 0 && y + 1 < h && (2.0 * g(x, y) - g(x, y - 1) - g(x, y + 1)).abs() > tau;
            out[y * w + x] = horizontal || vertical;
        }
    }
    out
}

/// Histograms of the predicted edge probability over GT edges and GT non-edges.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EdgeMetrics {
    /// `edges[i]`: GT edge pixels with probability in bin i (`floor(100 p)`, clamped).
    pub edges: Vec<u64>,
    /// The same over GT non-edge pixels.
    pub non_edges: Vec<u64>,
}

impl Default for EdgeMetrics {
    fn default() -> Self {
        EdgeMetrics {
            edges: vec![0; EDGE_BINS],
            non_edges: vec![0; EDGE_BINS],
        }
    }
}

/// Precision, recall and F1 at one threshold (NaN where undefined).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgeScore {
    pub threshold: f64,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    pub true_positives: u64,
    pub false_positives: u64,
    pub false_negatives: u64,
}

fn bin(p: f32) -> usize {
    ((p as f64 * EDGE_BINS as f64).floor().max(0.0) as usize).min(EDGE_BINS - 1)
}

impl EdgeMetrics {
    /// Counts one view: `edge` is the predicted probability map, `gt_edge` the ground
    /// truth, `valid` the pixels that count (valid ground truth). Non-finite
    /// probabilities count as 0 (no edge).
    pub fn of_view(edge: &[f32], gt_edge: &[bool], valid: &[bool]) -> EdgeMetrics {
        assert_eq!(edge.len(), gt_edge.len(), "edge map size");
        assert_eq!(edge.len(), valid.len(), "mask size");
        let mut m = EdgeMetrics::default();
        for i in 0..edge.len() {
            if !valid[i] {
                continue;
            }
            let p = if edge[i].is_finite() { edge[i] } else { 0.0 };
            let hist = if gt_edge[i] { &mut m.edges } else { &mut m.non_edges };
            hist[bin(p)] += 1;
        }
        m
    }

    /// Adds another view's counts.
    pub fn merge(&mut self, o: &EdgeMetrics) {
        for (a, b) in self.edges.iter_mut().zip(&o.edges) {
            *a += b;
        }
        for (a, b) in self.non_edges.iter_mut().zip(&o.non_edges) {
            *a += b;
        }
    }

    /// GT edge pixels counted.
    pub fn gt_edges(&self) -> u64 {
        self.edges.iter().sum()
    }

    /// Pixels counted.
    pub fn pixels(&self) -> u64 {
        self.gt_edges() + self.non_edges.iter().sum::<u64>()
    }

    /// The score with "edge" meaning probability ≥ `k / 100`.
    pub fn score_at_bin(&self, k: usize) -> EdgeScore {
        let tp: u64 = self.edges[k.min(EDGE_BINS)..].iter().sum();
        let fp: u64 = self.non_edges[k.min(EDGE_BINS)..].iter().sum();
        let fneg = self.gt_edges() - tp;
        let div = |a: u64, b: u64| if b == 0 { f64::NAN } else { a as f64 / b as f64 };
        let (precision, recall) = (div(tp, tp + fp), div(tp, tp + fneg));
        let f1 = if precision + recall > 0.0 {
            2.0 * precision * recall / (precision + recall)
        } else {
            f64::NAN
        };
        EdgeScore {
            threshold: k as f64 / EDGE_BINS as f64,
            precision,
            recall,
            f1,
            true_positives: tp,
            false_positives: fp,
            false_negatives: fneg,
        }
    }

    /// The score at [`EDGE_THRESHOLD`].
    pub fn score(&self) -> EdgeScore {
        self.score_at_bin((EDGE_THRESHOLD * EDGE_BINS as f64).round() as usize)
    }

    /// (recall, precision) at every threshold 0.01 … 0.99, from high recall to low;
    /// thresholds with no predicted edge are left out.
    pub fn pr_curve(&self) -> Vec<(f64, f64)> {
        (1..EDGE_BINS)
            .map(|k| self.score_at_bin(k))
            .filter(|s| s.precision.is_finite() && s.recall.is_finite())
            .map(|s| (s.recall, s.precision))
            .collect()
    }

    /// The best F1 over the thresholds and where it is reached.
    pub fn best_f1(&self) -> EdgeScore {
        (1..EDGE_BINS)
            .map(|k| self.score_at_bin(k))
            .filter(|s| s.f1.is_finite())
            .fold(
                self.score(),
                |best, s| if s.f1 > best.f1 || !best.f1.is_finite() { s } else { best },
            )
    }
}
