//! Tiling a whole view (issue 21, part 1): when a view is too large for the device, the
//! network runs on overlapping windows of the reference image, each against crops of the
//! source images that hold every point the window can see, and each window's interior is
//! pasted into the full-size maps (src/engine/tiled.rs).
//!
//! A window's source crop: PatchMatch's hypotheses lie between the depth bounds (the
//! stratified samples, the perturbations clamped in inverse depth, propagation blending
//! them), so every source position the warps sample is inside the projection of the
//! window's frustum between `depth_min` and `depth_max`, the convex hull of its 8 corners
//! projected. The crop is that box plus [`SOURCE_MARGIN`] (FeatureNet's receptive field,
//! bilinear taps), aligned to the network's factor 8 so the crop's features are the full
//! image's. Every window has one size and every source crop another, so one set of
//! pipelines serves the whole view.
//!
//! A window holds its tile with [`VIEW_HALO`] pixels of context either side. PatchMatch's
//! propagation and evaluation offsets are learned and unbounded, so no halo makes the tiled
//! maps equal the whole view's bit for bit; the halo was chosen by measuring the agreement
//! (tests/view_tiles.rs).

use crate::io::camera::Camera;
use crate::model::projection::warp_rows;
use crate::model::tiling::{ALIGN, Tile, plan_tiles};
use crate::nn::rect::Rect;

/// Context around a window's tile, in image pixels (a multiple of [`ALIGN`]).
pub const VIEW_HALO: usize = 128;

/// Pixels added around a source crop's frustum box: the bilinear taps at stage 1 and
/// rounding (the crop's features are cut from the whole image's, so FeatureNet's receptive
/// field needs no margin).
pub fn source_margin() -> usize {
    16
}

/// Window side the planner picks when nothing forces another (image pixels; a window is
/// this plus two halos, about 2.3 MP).
pub const VIEW_TILE: usize = 1280;

/// One window and the crop of each source view it reads.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewTile {
    pub tile: Tile,
    /// Per source view, in that image's pixels.
    pub sources: Vec<Rect>,
}

/// The windows of a view, with the window size and the source crop size they share.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewTilePlan {
    pub tiles: Vec<ViewTile>,
    /// `(h, w)` of every window.
    pub window: (usize, usize),
    /// `(h, w)` of every source crop.
    pub source: (usize, usize),
    /// The largest tile side it was planned with.
    pub tile: usize,
}

/// The box `[x0, y0, x1, y1]` (source pixels) holding the projection of `window`'s frustum
/// between the reference's depth bounds, or `None` if part of it is behind the source.
pub fn frustum_box(reference: &Camera, source: &Camera, window: Rect) -> Option<[f64; 4]> {
    let rows = warp_rows(reference, source, 0)?;
    let (x0, y0) = (window.x as f64, window.y as f64);
    let (x1, y1) = ((window.x + window.w - 1) as f64, (window.y + window.h - 1) as f64);
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for (x, y) in [(x0, y0), (x1, y0), (x0, y1), (x1, y1)] {
        for d in [reference.depth_min as f64, reference.depth_max as f64] {
            let q: [f64; 3] = [0, 1, 2].map(|i| {
                let r = rows[i].map(f64::from);
                (r[0] * x + r[1] * y + r[2]) * d + r[3]
            });
            if q[2].is_nan() || q[2] <= 1e-6 {
                return None;
            }
            let (u, v) = (q[0] / q[2], q[1] / q[2]);
            b = [b[0].min(u), b[1].min(v), b[2].max(u), b[3].max(v)];
        }
    }
    b.iter().all(|v| v.is_finite()).then_some(b)
}

/// The aligned span `[lo, hi)` of one axis of a box plus `margin`, within `0..size`.
fn span(lo: f64, hi: f64, margin: usize, size: usize) -> (usize, usize) {
    let a = ((lo.floor() - margin as f64).max(0.0) as usize).min(size) / ALIGN * ALIGN;
    let b = ((hi.ceil() + 1.0 + margin as f64).max(0.0) as usize).min(size).div_ceil(ALIGN) * ALIGN;
    let a = a.min(size - ALIGN);
    (a, b.max(a + ALIGN).min(size))
}

/// A crop's row and column spans `((y0, y1), (x0, x1))`, `None` when the whole image.
type Spans = Option<((usize, usize), (usize, usize))>;

/// A crop of `len` starting at `start` or earlier so it stays inside `0..size`.
fn place(start: usize, len: usize, size: usize) -> usize {
    start.min(size - len)
}

/// Windows of at most `tile` pixels a side (plus [`VIEW_HALO`]) over an `h × w` view
/// (multiples of 8) and the source crops each needs. Sources must have the reference's size.
pub fn plan_view_tiles(reference: &Camera, sources: &[Camera], (h, w): (usize, usize), tile: usize) -> ViewTilePlan {
    let tiles = plan_tiles(h, w, tile, VIEW_HALO);
    let margin = source_margin();
    // each tile's needed span per source, then one crop size for all
    let spans: Vec<Vec<Spans>> = tiles
        .iter()
        .map(|t| {
            sources
                .iter()
                .map(|s| frustum_box(reference, s, t.src).map(|b| (span(b[1], b[3], margin, h), span(b[0], b[2], margin, w))))
                .collect()
        })
        .collect();
    let need = spans.iter().flatten().fold((ALIGN, ALIGN), |(nh, nw), sp| match sp {
        Some(((y0, y1), (x0, x1))) => (nh.max(y1 - y0), nw.max(x1 - x0)),
        None => (h, w),
    });
    let source = (need.0.min(h), need.1.min(w));
    let tiles = tiles
        .into_iter()
        .zip(spans)
        .map(|(tile, sp)| ViewTile {
            tile,
            sources: sp
                .into_iter()
                .map(|s| {
                    let ((y0, _), (x0, _)) = s.unwrap_or(((0, h), (0, w)));
                    Rect::new(place(y0, source.0, h), place(x0, source.1, w), source.0, source.1)
                })
                .collect(),
        })
        .collect::<Vec<_>>();
    let window = tiles.first().map_or((h, w), |t| (t.tile.src.h, t.tile.src.w));
    ViewTilePlan {
        tiles,
        window,
        source,
        tile,
    }
}

/// `camera` for the crop of its image starting at `(y, x)`: the principal point moves.
pub fn crop_camera(camera: &Camera, crop: Rect) -> Camera {
    let mut c = *camera;
    c.intrinsic[0][2] -= crop.x as f32;
    c.intrinsic[1][2] -= crop.y as f32;
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera(tx: f32) -> Camera {
        let mut extrinsic = [[0f32; 4]; 4];
        for (i, row) in extrinsic.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        extrinsic[0][3] = tx;
        Camera {
            extrinsic,
            intrinsic: [[1000.0, 0.0, 800.0], [0.0, 1000.0, 600.0], [0.0, 0.0, 1.0]],
            depth_min: 4.0,
            depth_max: 8.0,
        }
    }

    #[test]
    fn crops_hold_every_sample_of_their_window() {
        let (r, s) = (camera(0.0), camera(-0.5));
        let plan = plan_view_tiles(&r, &[s], (1200, 1600), 512);
        println!(
            "{} windows of {:?}, source crops of {:?}",
            plan.tiles.len(),
            plan.window,
            plan.source
        );
        let rows = warp_rows(&r, &s, 0).unwrap();
        for t in &plan.tiles {
            let c = t.sources[0];
            assert!(c.y % 8 == 0 && c.x % 8 == 0 && c.y + c.h <= 1200 && c.x + c.w <= 1600);
            assert_eq!((c.h, c.w), plan.source);
            // every window pixel at any depth in range projects inside the crop, with the margin
            for (y, x) in [
                (t.tile.src.y, t.tile.src.x),
                (t.tile.src.y + t.tile.src.h - 1, t.tile.src.x + t.tile.src.w - 1),
            ] {
                for d in [4.0f32, 5.5, 8.0] {
                    let q = [0, 1, 2].map(|i| (rows[i][0] * x as f32 + rows[i][1] * y as f32 + rows[i][2]) * d + rows[i][3]);
                    let (u, v) = (q[0] / q[2], q[1] / q[2]);
                    let inside_image = u >= 0.0 && v >= 0.0 && u < 1600.0 && v < 1200.0;
                    let m = source_margin() as f32;
                    let inside_crop = |a: f32, lo: usize, len: usize, size: usize| {
                        (a >= lo as f32 + m || lo == 0) && (a + m < (lo + len) as f32 || lo + len == size)
                    };
                    assert!(
                        !inside_image || (inside_crop(u, c.x, c.w, 1600) && inside_crop(v, c.y, c.h, 1200)),
                        "({x}, {y}) at {d} projects to ({u}, {v}), outside {c:?} less its margin"
                    );
                }
            }
        }
        // the principal point moves with the crop
        let c = crop_camera(&r, Rect::new(16, 24, 64, 64));
        assert_eq!((c.intrinsic[0][2], c.intrinsic[1][2]), (776.0, 584.0));
    }
}
