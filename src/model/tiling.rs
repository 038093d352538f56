//! Tiling the full-resolution refinement (issue 21): the shared front end and either
//! head run on overlapping windows of the image, each window's interior pasted into the
//! full-size outputs. Every layer is a convolution (eval-mode BatchNorm is a per-channel
//! affine) or a per-pixel map, so a window whose halo covers the receptive field and
//! whose corner is aligned to the network's largest down-sampling factor computes the
//! interior's pixels from the same values in the same order as the whole image does.
//!
//! Everything here is a pure function of sizes, tested on the CPU: the receptive field
//! ([`halo`]), the bytes per pixel ([`refine_cost`]), the windows ([`plan_tiles`]) and the
//! choice between the whole image and tiles of which size ([`plan_refinement`]). FeatureNet
//! (convolutions, BatchNorm, ReLU, 1x1 convolutions and bilinear up-samplings between
//! aligned levels) is tiled the same way ([`plan_features`]).

use crate::error::Result;
use crate::gpu::CommandList;
use crate::model::head_layers::{CONCATS, FRONT_END, HEAD_LAYERS, HeadKind, HeadLayer, LayerInput, LayerOp, LayerOutput};
use crate::nn::featurenet_train::CONVS as FEATURE_LAYERS;
use crate::nn::rect::Rect;

/// Tile corners and window sizes are multiples of this: the DDL U-Net halves three times.
pub const ALIGN: usize = 8;

/// The largest buffer per image pixel of a view run whole: the PatchMatch stages'
/// aggregated similarity volumes (stage 1: 4 groups x 8 hypotheses at 1/2 size). A view
/// runs whole when this times its pixels fits one storage binding, else in windows
/// (src/model/view_tiles.rs).
pub const UNTILED_BYTES_PER_PX: u64 = 32;

/// Hands a recorded list over (e.g. submits it) between windows and stages, so
/// that its scratch returns to the pool.
pub type Flush<'a> = &'a dyn Fn(&CommandList) -> Result<()>;

/// The smallest output tile the planner picks by itself (a window is this plus two halos).
pub const MIN_TILE: usize = 32;

/// One layer as the planner sees it: where it reads, how far and what it writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Step {
    /// Down-sampling factor of its input and output against the image.
    in_scale: usize,
    out_scale: usize,
    /// How many input pixels either side of a position it reads.
    radius: usize,
    channels: usize,
    /// Channels of the buffer it writes (a whole concatenation below full size).
    binding_channels: usize,
}

/// PatchmatchNet's residual tail after the front end: conv3 (16 -> 8, k3) on `cat0`, res (8 -> 1, k3).
const RESIDUAL_TAIL: [(usize, usize); 2] = [(8, 3), (1, 3)];

fn steps_of(layers: &[HeadLayer]) -> Vec<Step> {
    let mut out: Vec<Step> = Vec::new();
    for l in layers {
        let in_scale = match l.input {
            LayerInput::Image => 1,
            LayerInput::DepthNorm => 2,
            LayerInput::Prev => out.last().map_or(1, |s| s.out_scale),
            LayerInput::Concat(k) => CONCATS[k.0].scale,
        };
        let (radius, out_scale) = match l.op {
            LayerOp::DeconvBn => (1, in_scale / 2),
            LayerOp::ConvBn | LayerOp::ConvBias => (l.k / 2, in_scale * l.stride),
        };
        let binding_channels = match l.output {
            LayerOutput::Concat(k, _) if CONCATS[k.0].scale > 1 => CONCATS[k.0].channels,
            _ => l.cout,
        };
        out.push(Step {
            in_scale,
            out_scale,
            radius,
            channels: l.cout,
            binding_channels,
        });
    }
    out
}

/// The layers the refinement of `head` runs, front end included.
fn steps(head: HeadKind) -> Vec<Step> {
    match head {
        HeadKind::Ddl => steps_of(&HEAD_LAYERS),
        HeadKind::PatchmatchNet => {
            let mut s = steps_of(FRONT_END);
            for (cout, k) in RESIDUAL_TAIL {
                s.push(Step {
                    in_scale: 1,
                    out_scale: 1,
                    radius: k / 2,
                    channels: cout,
                    binding_channels: cout,
                });
            }
            s
        }
    }
}

/// Bytes per image pixel of a map of `c` channels at down-sampling `scale`.
fn per_px(c: usize, scale: usize) -> f64 {
    4.0 * c as f64 / (scale * scale) as f64
}

/// The halo a window needs on each side, in image pixels: the receptive field's radius
/// along the layer chain (each layer's radius times its input scale; the skips are
/// shorter paths), plus one step of the coarsest scale for the rounding of strided
/// layers, rounded up to [`ALIGN`].
pub fn halo(head: HeadKind) -> usize {
    chain_halo(&steps(head))
}

fn chain_halo(s: &[Step]) -> usize {
    let reach: usize = s.iter().map(|x| x.radius * x.in_scale).sum();
    let coarsest = s.iter().map(|x| x.out_scale.max(x.in_scale)).max().unwrap_or(1);
    (reach + coarsest).div_ceil(ALIGN) * ALIGN
}

/// What one window of a tiled pass (the refinement, FeatureNet) holds on the device, per
/// pixel of the window, and what the full-size outputs it pastes into hold.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WindowCost {
    /// Every tensor of one pass over a window (inputs cropped, layers, outputs).
    pub bytes_per_px: f64,
    /// The largest single buffer.
    pub largest_per_px: f64,
    /// The full-size outputs a tiled run pastes into (depth; the DDL mixture and mode;
    /// FeatureNet's three levels).
    pub output_per_px: f64,
    /// The largest of them (the DDL mixture [6, H, W]; the depth; the 1/2-size features).
    pub output_largest_per_px: f64,
}

/// [`WindowCost`] of `head`.
pub fn refine_cost(head: HeadKind) -> WindowCost {
    let s = steps(head);
    // the image crop [3, h, w], the stage-1 depth crop and its normalised copy at 1/2
    let inputs = per_px(3, 1) + 2.0 * per_px(1, 2);
    // after the last layer (Z, or the residual r): DDL depth, mixture [6], mode; residual depth
    let outputs: &[usize] = match head {
        HeadKind::Ddl => &[1, 6, 1],
        HeadKind::PatchmatchNet => &[1],
    };
    let layers: f64 = s.iter().map(|x| per_px(x.channels, x.out_scale)).sum();
    let largest = s
        .iter()
        .map(|x| per_px(x.binding_channels, x.out_scale))
        .chain(outputs.iter().map(|&c| per_px(c, 1)))
        .fold(per_px(3, 1), f64::max);
    let (full_outputs, full_largest) = match head {
        HeadKind::Ddl => (per_px(1 + 6 + 1, 1), per_px(6, 1)),
        HeadKind::PatchmatchNet => (per_px(1, 1), per_px(1, 1)),
    };
    WindowCost {
        bytes_per_px: inputs + layers + outputs.iter().map(|&c| per_px(c, 1)).sum::<f64>(),
        largest_per_px: largest,
        output_per_px: full_outputs,
        output_largest_per_px: full_largest,
    }
}

/// One window of a tiled run: the output pixels `out` it contributes, computed on the
/// window `src` (which contains `out` with a halo wherever the image goes on).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tile {
    pub out: Rect,
    pub src: Rect,
}

impl Tile {
    /// `out` in the window's coordinates.
    pub fn inner(&self) -> Rect {
        Rect::new(self.out.y - self.src.y, self.out.x - self.src.x, self.out.h, self.out.w)
    }
}

/// One axis of [`plan_tiles`]: (output start, output length, window start) per tile,
/// and the window's length.
fn axis(len: usize, tile: usize, halo: usize) -> (Vec<(usize, usize, usize)>, usize) {
    let n = len.div_ceil(tile);
    // tiles as even as the alignment allows, never larger than asked
    let t = len.div_ceil(n).div_ceil(ALIGN) * ALIGN;
    let window = len.min(t + 2 * halo);
    let spans = (0..n)
        .map(|i| i * t)
        .take_while(|&start| start < len)
        .map(|start| (start, t.min(len - start), start.saturating_sub(halo).min(len - window)))
        .collect();
    (spans, window)
}

/// The windows covering an `h` x `w` image (multiples of [`ALIGN`]) with output tiles of at
/// most `tile` pixels a side (rounded up to [`ALIGN`]) and `halo` pixels of context. Every
/// window has the same size: at the image's borders it is shifted inwards rather than cut,
/// so one set of buffers and pipelines serves every tile. Row by row, top left first.
pub fn plan_tiles(h: usize, w: usize, tile: usize, halo: usize) -> Vec<Tile> {
    assert!(
        h.is_multiple_of(ALIGN) && w.is_multiple_of(ALIGN) && halo.is_multiple_of(ALIGN),
        "plan_tiles: {h}x{w}, halo {halo} not aligned"
    );
    let tile = tile.max(ALIGN).div_ceil(ALIGN) * ALIGN;
    let (rows, wh) = axis(h, tile, halo);
    let (cols, ww) = axis(w, tile, halo);
    let mut tiles = Vec::with_capacity(rows.len() * cols.len());
    for &(y, th, sy) in &rows {
        for &(x, tw, sx) in &cols {
            tiles.push(Tile {
                out: Rect::new(y, x, th, tw),
                src: Rect::new(sy, sx, wh, ww),
            });
        }
    }
    tiles
}

/// What the device allows a tiled pass: one buffer's size and the bytes it may hold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TileBudget {
    /// The largest storage binding (WebGPU's default: 128 MiB).
    pub binding: u64,
    /// Device bytes left for the pass (the budget less what is already held).
    pub memory: u64,
}

/// How a pass (the refinement, FeatureNet) runs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TilePlan {
    /// On the whole image at once.
    Whole,
    /// On these windows (see [`plan_tiles`]), largest output tile `tile`.
    Tiled { tile: usize, tiles: Vec<Tile> },
}

/// Why no plan fits: the smallest tiled run's needs against the budget.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NoFit {
    /// Bytes the smallest tiled run would hold, and its largest buffer.
    pub memory: u64,
    pub largest: u64,
}

/// Bytes a run holds and its largest buffer: the whole image (`tiles` = `None`) or windows.
fn needs(cost: &WindowCost, (h, w): (usize, usize), tiles: Option<&[Tile]>) -> (u64, u64) {
    let px = (h * w) as f64;
    match tiles {
        None => ((cost.bytes_per_px * px) as u64, (cost.largest_per_px * px) as u64),
        Some(t) => {
            let win = t.first().map_or(0, |t| t.src.area()) as f64;
            let memory = cost.output_per_px * px + cost.bytes_per_px * win;
            let largest = (cost.largest_per_px * win).max(cost.output_largest_per_px * px);
            (memory as u64, largest as u64)
        }
    }
}

/// The refinement's plan for an `h` x `w` view: the whole image when it fits `budget`,
/// else the largest tiles (a multiple of [`MIN_TILE`]) that do; `forced` tiles at that size
/// whatever fits (tests, `DDLMVS_TILE`).
pub fn plan_refinement(head: HeadKind, size: (usize, usize), budget: TileBudget, forced: Option<usize>) -> Result<TilePlan, NoFit> {
    plan_windows(&refine_cost(head), halo(head), size, budget, forced)
}

/// [`plan_refinement`] for FeatureNet on an `h` x `w` image.
pub fn plan_features(size: (usize, usize), budget: TileBudget, forced: Option<usize>) -> Result<TilePlan, NoFit> {
    plan_windows(&feature_cost(), feature_halo(), size, budget, forced)
}

/// The plan of a tiled pass of `cost` and `halo` (see [`plan_refinement`]).
fn plan_windows(
    cost: &WindowCost,
    halo: usize,
    (h, w): (usize, usize),
    budget: TileBudget,
    forced: Option<usize>,
) -> Result<TilePlan, NoFit> {
    if let Some(t) = forced {
        return Ok(TilePlan::Tiled {
            tile: t,
            tiles: plan_tiles(h, w, t, halo),
        });
    }
    let fits = |(memory, largest): (u64, u64)| memory <= budget.memory && largest <= budget.binding;
    if fits(needs(cost, (h, w), None)) {
        return Ok(TilePlan::Whole);
    }
    let mut tile = h.max(w).div_ceil(MIN_TILE) * MIN_TILE;
    loop {
        let tiles = plan_tiles(h, w, tile, halo);
        let need = needs(cost, (h, w), Some(&tiles));
        if fits(need) {
            return Ok(TilePlan::Tiled { tile, tiles });
        }
        if tile <= MIN_TILE {
            return Err(NoFit {
                memory: need.0,
                largest: need.1,
            });
        }
        tile -= MIN_TILE;
    }
}

/// FeatureNet's layers (conv0..conv10) as the planner sees them, then the FPN: two
/// bilinear up-samplings (1/8 to 1/4, 1/4 to 1/2; one coarse pixel either side) between
/// 1x1 convolutions.
fn feature_steps() -> Vec<Step> {
    let mut out: Vec<Step> = Vec::new();
    let mut scale = 1;
    for &(_, cout, k, stride) in &FEATURE_LAYERS {
        out.push(Step {
            in_scale: scale,
            out_scale: scale * stride,
            radius: k / 2,
            channels: cout,
            binding_channels: cout,
        });
        scale *= stride;
    }
    // f3 (1x1, 64 at 1/8), t2 (64 at 1/4, the first up-sampling added in), f2 (32 at 1/4),
    // t1 (two halves of 32 at 1/2, the second up-sampling added in), f1 (16 at 1/2)
    for (in_scale, out_scale, radius, channels, binding) in [
        (8, 8, 0, 64, 64),
        (8, 4, 1, 64, 64),
        (4, 4, 0, 32, 32),
        (4, 2, 1, 64, 32),
        (2, 2, 0, 16, 16),
    ] {
        out.push(Step {
            in_scale,
            out_scale,
            radius,
            channels,
            binding_channels: binding,
        });
    }
    out
}

/// FeatureNet's halo (see [`halo`]).
pub fn feature_halo() -> usize {
    chain_halo(&feature_steps())
}

/// [`WindowCost`] of FeatureNet: the image crop and every layer's output per window pixel;
/// the three pyramid levels (16 channels at 1/2, 32 at 1/4, 64 at 1/8) full size.
pub fn feature_cost() -> WindowCost {
    let s = feature_steps();
    let largest = s
        .iter()
        .map(|x| per_px(x.binding_channels, x.out_scale))
        .fold(per_px(3, 1), f64::max);
    WindowCost {
        bytes_per_px: per_px(3, 1) + s.iter().map(|x| per_px(x.channels, x.out_scale)).sum::<f64>(),
        largest_per_px: largest,
        output_per_px: per_px(16, 2) + per_px(32, 4) + per_px(64, 8),
        output_largest_per_px: per_px(16, 2),
    }
}
