//! Training samples for the DDL head, on the host and independent of the GPU: a
//! view (reference image, stage-1 depth, ground truth, mask, depth range), random
//! crops with optional horizontal mirroring, batches stacked into dense arrays,
//! and the depth-unit mapping that makes SPEC 7's fixed loss thresholds mean what
//! they mean on DTU.

use crate::error::{Error, Result};
use crate::tensor::HostTensor;
use crate::train::rng::Rng;

/// Crop sizes must be multiples of this: the U-Net halves the resolution three times.
pub const CROP_MULTIPLE: usize = 8;

/// One training view at full (stage-0) resolution `H×W`, with `H` and `W` even.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainView {
    /// Reference image, [3, H, W], RGB in [0, 1].
    pub image: HostTensor,
    /// Stage-1 (PatchMatch) depth, [H/2, W/2]: the head's depth input.
    pub depth_stage1: HostTensor,
    /// Ground-truth depth, [H, W].
    pub depth_gt: HostTensor,
    /// Validity mask of the ground truth, [H, W] (valid where > 0.5).
    pub mask: HostTensor,
    /// Near end of the view's depth range.
    pub depth_min: f32,
    /// Far end of the view's depth range (> `depth_min`).
    pub depth_max: f32,
}

/// Check that `t` has exactly `want` as shape, naming the field.
fn check_shape(field: &str, t: &HostTensor, want: &[usize]) -> Result<()> {
    if t.shape != want {
        return Err(Error::Invalid(format!(
            "training view: `{field}` has shape {:?}, expected {want:?}",
            t.shape
        )));
    }
    Ok(())
}

/// Check that every value of `t` is finite, naming the field and the first bad value.
fn check_finite(field: &str, t: &HostTensor) -> Result<()> {
    match t.data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        Some((i, v)) => Err(Error::Invalid(format!("training view: `{field}` holds {v} at flat index {i}"))),
        None => Ok(()),
    }
}

impl TrainView {
    /// A validated view: shapes as documented on the fields, `H`, `W` even and
    /// positive, image values in [0, 1], depths finite, finite `depth_min < depth_max`.
    pub fn new(
        image: HostTensor,
        depth_stage1: HostTensor,
        depth_gt: HostTensor,
        mask: HostTensor,
        depth_min: f32,
        depth_max: f32,
    ) -> Result<TrainView> {
        let view = TrainView {
            image,
            depth_stage1,
            depth_gt,
            mask,
            depth_min,
            depth_max,
        };
        view.validate()?;
        Ok(view)
    }

    /// Check the invariants listed on [`TrainView::new`].
    pub fn validate(&self) -> Result<()> {
        let s = &self.image.shape;
        if s.len() != 3 || s[0] != 3 || s[1] == 0 || s[2] == 0 || !s[1].is_multiple_of(2) || !s[2].is_multiple_of(2) {
            return Err(Error::Invalid(format!(
                "training view: `image` has shape {s:?}, expected [3, H, W] with H and W even and positive"
            )));
        }
        let (h, w) = (s[1], s[2]);
        check_shape("depth_stage1", &self.depth_stage1, &[h / 2, w / 2])?;
        check_shape("depth_gt", &self.depth_gt, &[h, w])?;
        check_shape("mask", &self.mask, &[h, w])?;
        if let Some((i, v)) = self.image.data.iter().enumerate().find(|(_, v)| !(0.0..=1.0).contains(*v)) {
            return Err(Error::Invalid(format!(
                "training view: `image` value {v} at flat index {i} is outside [0, 1]"
            )));
        }
        check_finite("depth_stage1", &self.depth_stage1)?;
        check_finite("depth_gt", &self.depth_gt)?;
        check_finite("mask", &self.mask)?;
        let (lo, hi) = (self.depth_min, self.depth_max);
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(Error::Invalid(format!(
                "training view: depth range [{lo}, {hi}] needs finite depth_min < depth_max"
            )));
        }
        Ok(())
    }

    /// Image height `H`.
    pub fn height(&self) -> usize {
        self.image.shape[1]
    }

    /// Image width `W`.
    pub fn width(&self) -> usize {
        self.image.shape[2]
    }
}

/// A crop of a [`TrainView`]: itself a view (of the crop's size), plus where it came from.
#[derive(Clone, Debug, PartialEq)]
pub struct Crop {
    /// Top row of the crop in the source view (even).
    pub y0: usize,
    /// Left column of the crop in the source view (even).
    pub x0: usize,
    /// Whether the crop was mirrored horizontally.
    pub flipped: bool,
    /// The cropped (and possibly mirrored) data; `depth_min`/`depth_max` are the source's.
    pub view: TrainView,
}

/// Copy rows `y0..y0+h`, columns `x0..x0+w` of each of the `planes` planes of a
/// `[planes, H, W]` array, mirroring each row when `flip`.
fn crop_planes(
    src: &[f32],
    planes: usize,
    (src_h, src_w): (usize, usize),
    (y0, x0): (usize, usize),
    (h, w): (usize, usize),
    flip: bool,
) -> Vec<f32> {
    let mut out = Vec::with_capacity(planes * h * w);
    for p in 0..planes {
        for y in 0..h {
            let row = (p * src_h + y0 + y) * src_w + x0;
            let src_row = &src[row..row + w];
            if flip {
                out.extend(src_row.iter().rev());
            } else {
                out.extend_from_slice(src_row);
            }
        }
    }
    out
}

/// Check a crop size: positive multiples of [`CROP_MULTIPLE`] that fit the view.
fn check_crop_size(view: &TrainView, crop_h: usize, crop_w: usize) -> Result<()> {
    if crop_h == 0 || crop_w == 0 || !crop_h.is_multiple_of(CROP_MULTIPLE) || !crop_w.is_multiple_of(CROP_MULTIPLE) {
        return Err(Error::Invalid(format!(
            "crop size {crop_h}x{crop_w} (h x w): both must be positive multiples of {CROP_MULTIPLE}"
        )));
    }
    let (h, w) = (view.height(), view.width());
    if crop_h > h || crop_w > w {
        return Err(Error::Invalid(format!(
            "crop size {crop_h}x{crop_w} (h x w) is larger than the view, {h}x{w}"
        )));
    }
    Ok(())
}

/// The crop of `view` with top-left corner (`y0`, `x0`) (both even) and size
/// `crop_h`×`crop_w` (positive multiples of 8 that fit), mirrored horizontally
/// when `flip`. The stage-1 depth is cropped at (`y0/2`, `x0/2`) with half the
/// size, so full-resolution pixel (y, x) still lies over half-resolution pixel
/// (⌊y/2⌋, ⌊x/2⌋) after cropping and after mirroring (W even: column x ↦ W−1−x
/// maps ⌊x/2⌋ ↦ W/2−1−⌊x/2⌋). Mirroring is a legitimate augmentation here: the head
/// sees only the image and the depth, never a camera.
pub fn crop_at(view: &TrainView, y0: usize, x0: usize, crop_h: usize, crop_w: usize, flip: bool) -> Result<Crop> {
    check_crop_size(view, crop_h, crop_w)?;
    let (h, w) = (view.height(), view.width());
    if !y0.is_multiple_of(2) || !x0.is_multiple_of(2) || y0 + crop_h > h || x0 + crop_w > w {
        return Err(Error::Invalid(format!(
            "crop {crop_h}x{crop_w} at (y0 {y0}, x0 {x0}) needs an even corner and must lie inside the view, {h}x{w}"
        )));
    }
    let full = |t: &HostTensor, planes: usize| crop_planes(&t.data, planes, (h, w), (y0, x0), (crop_h, crop_w), flip);
    let half = crop_planes(
        &view.depth_stage1.data,
        1,
        (h / 2, w / 2),
        (y0 / 2, x0 / 2),
        (crop_h / 2, crop_w / 2),
        flip,
    );
    let cropped = TrainView {
        image: HostTensor::new(vec![3, crop_h, crop_w], full(&view.image, 3)),
        depth_stage1: HostTensor::new(vec![crop_h / 2, crop_w / 2], half),
        depth_gt: HostTensor::new(vec![crop_h, crop_w], full(&view.depth_gt, 1)),
        mask: HostTensor::new(vec![crop_h, crop_w], full(&view.mask, 1)),
        depth_min: view.depth_min,
        depth_max: view.depth_max,
    };
    Ok(Crop {
        y0,
        x0,
        flipped: flip,
        view: cropped,
    })
}

/// A random `crop_h`×`crop_w` crop of `view` (see [`crop_at`]): `y0` then `x0` drawn
/// uniformly among the even positions that fit, mirrored when `flip` (the caller
/// draws the flip, e.g. `rng.below(2) == 1`). Errors, naming the sizes, when a size
/// is not a positive multiple of 8 or is larger than the view.
pub fn sample_crop(view: &TrainView, crop_h: usize, crop_w: usize, flip: bool, rng: &mut Rng) -> Result<Crop> {
    check_crop_size(view, crop_h, crop_w)?;
    let y0 = 2 * rng.below((view.height() - crop_h) / 2 + 1);
    let x0 = 2 * rng.below((view.width() - crop_w) / 2 + 1);
    crop_at(view, y0, x0, crop_h, crop_w, flip)
}

/// A batch of equally sized crops as dense arrays (item-major, planar).
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    /// [B, 3, H, W].
    pub image: HostTensor,
    /// [B, H/2, W/2].
    pub depth_stage1: HostTensor,
    /// [B, H, W].
    pub depth_gt: HostTensor,
    /// [B, H, W].
    pub mask: HostTensor,
    /// Per item `[depth_min, depth_max − depth_min]` (the head's `dmin` and `R`).
    pub range: Vec<[f32; 2]>,
}

impl Batch {
    /// Number of items `B`.
    pub fn len(&self) -> usize {
        self.range.len()
    }

    /// True for a batch of no items (never made by [`stack_batch`]).
    pub fn is_empty(&self) -> bool {
        self.range.is_empty()
    }

    /// Crop height `H`.
    pub fn height(&self) -> usize {
        self.image.shape[2]
    }

    /// Crop width `W`.
    pub fn width(&self) -> usize {
        self.image.shape[3]
    }

    /// `range` flattened: `dmin_0, R_0, dmin_1, R_1, …` (2·B values).
    pub fn range_flat(&self) -> Vec<f32> {
        self.range.iter().flatten().copied().collect()
    }
}

/// Stack crops (all the same size, at least one) into a [`Batch`], in order.
/// Panics with the sizes when the crops differ in size or there are none.
pub fn stack_batch(crops: &[Crop]) -> Batch {
    assert!(!crops.is_empty(), "stack_batch: a batch needs at least one crop");
    let (h, w) = (crops[0].view.height(), crops[0].view.width());
    for (i, c) in crops.iter().enumerate() {
        let (ch, cw) = (c.view.height(), c.view.width());
        assert!(
            (ch, cw) == (h, w),
            "stack_batch: crop {i} is {ch}x{cw} but crop 0 is {h}x{w}; a batch needs one size"
        );
    }
    let b = crops.len();
    let cat = |f: fn(&TrainView) -> &HostTensor, item: &[usize]| {
        let data: Vec<f32> = crops.iter().flat_map(|c| f(&c.view).data.iter().copied()).collect();
        HostTensor::new([&[b][..], item].concat(), data)
    };
    Batch {
        image: cat(|v| &v.image, &[3, h, w]),
        depth_stage1: cat(|v| &v.depth_stage1, &[h / 2, w / 2]),
        depth_gt: cat(|v| &v.depth_gt, &[h, w]),
        mask: cat(|v| &v.mask, &[h, w]),
        range: crops
            .iter()
            .map(|c| [c.view.depth_min, c.view.depth_max - c.view.depth_min])
            .collect(),
    }
}

/// A random batch of `batch` crops: for each item, a view drawn uniformly from
/// `views`, then — when `random_flip` — a fair coin for mirroring, then its crop
/// position ([`sample_crop`]). Deterministic for a given `rng` state.
pub fn sample_batch(views: &[TrainView], batch: usize, crop_h: usize, crop_w: usize, random_flip: bool, rng: &mut Rng) -> Result<Batch> {
    if views.is_empty() || batch == 0 {
        return Err(Error::Invalid(format!(
            "sample_batch: need at least one view and one item (got {} views, batch {batch})",
            views.len()
        )));
    }
    let mut crops = Vec::with_capacity(batch);
    for _ in 0..batch {
        let view = &views[rng.below(views.len())];
        let flip = random_flip && rng.below(2) == 1;
        crops.push(sample_crop(view, crop_h, crop_w, flip, rng)?);
    }
    Ok(stack_batch(&crops))
}

// ---------------------------------------------------------------------------------------
// Depth units

/// The depth range (in millimetres) of a DTU view, roughly: the scale SPEC 7's loss
/// thresholds were chosen for.
pub const DTU_DEPTH_RANGE: f32 = 500.0;

/// The factor that maps a view's depths into "DTU millimetres": `500 / (dmax − dmin)`.
///
/// Why: SPEC 7's loss has fixed thresholds in depth units — smooth-L1 with β = 1
/// (quadratic below one unit, linear above) and the edge ground truth's τ = 5 on
/// second differences — chosen for DTU, whose depths are in millimetres over a range
/// of about 500 mm. On a scene in metres (temple: a range of ~0.17) every error would
/// sit deep in smooth-L1's quadratic zone and no depth step would ever exceed τ.
/// Scaling the depths (stage-1 depth, ground truth, `depth_min`, `depth_max`) by a
/// common factor changes nothing else: the head's depth input is the normalised
/// `(D − dmin)/(dmax − dmin)`, which the factor cancels out of, and its metric
/// outputs (refined depth, μ, σ) are made metric through `R = dmax − dmin`, so they
/// scale by the same factor (edge and π do not change at all). The head is thus
/// scale-equivariant, and the factor only decides what the fixed thresholds mean:
/// with it, they mean on every scene what they mean on DTU. Apply it before training
/// and evaluation; divide metric outputs by it to get back to the scene's units.
///
/// Panics unless `depth_min < depth_max`, both finite.
pub fn depth_scale_for(depth_min: f32, depth_max: f32) -> f32 {
    assert!(
        depth_min.is_finite() && depth_max.is_finite() && depth_min < depth_max,
        "depth_scale_for needs finite depth_min < depth_max, got [{depth_min}, {depth_max}]"
    );
    DTU_DEPTH_RANGE / (depth_max - depth_min)
}

/// A depth-unit change by a positive factor (see [`depth_scale_for`] for why).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UnitScale {
    /// Training-unit depth = factor × scene-unit depth.
    pub factor: f32,
}

impl UnitScale {
    /// No change (e.g. data already in DTU-like millimetres, as the reference tensors).
    pub fn identity() -> UnitScale {
        UnitScale { factor: 1.0 }
    }

    /// The scale of [`depth_scale_for`] for a view's depth range; an error for a bad range.
    pub fn for_range(depth_min: f32, depth_max: f32) -> Result<UnitScale> {
        if !(depth_min.is_finite() && depth_max.is_finite() && depth_min < depth_max) {
            return Err(Error::Invalid(format!(
                "depth range [{depth_min}, {depth_max}] needs finite depth_min < depth_max"
            )));
        }
        Ok(UnitScale {
            factor: depth_scale_for(depth_min, depth_max),
        })
    }

    /// A scene-unit depth in training units.
    pub fn to_training(self, depth: f32) -> f32 {
        depth * self.factor
    }

    /// A training-unit depth (or σ, or any metric head output) back in scene units.
    pub fn to_scene(self, depth: f32) -> f32 {
        depth / self.factor
    }

    /// Scale a view's stage-1 depth, ground truth and depth range (image and mask unchanged).
    pub fn apply(self, view: &mut TrainView) {
        for d in view.depth_stage1.data.iter_mut().chain(view.depth_gt.data.iter_mut()) {
            *d *= self.factor;
        }
        view.depth_min *= self.factor;
        view.depth_max *= self.factor;
    }
}

impl TrainView {
    /// This view in training units ([`depth_scale_for`] of its own range), with the scale used.
    pub fn into_training_units(mut self) -> Result<(TrainView, UnitScale)> {
        let s = UnitScale::for_range(self.depth_min, self.depth_max)?;
        s.apply(&mut self);
        Ok((self, s))
    }
}
