//#import shared/smooth_l1
// ---- the PatchMatch depth terms' parameter block (pm_depth_loss_partials,
// pm_depth_loss_grad; `PmDepthLossParams` in src/train/pm_loss.rs) ----
// One PatchMatch output D [B, H, W] against its stage's ground truth and mask
// (views: item b of a map starts at off + b * bs); valid where mask > 0.5.

struct P {
    n: u32, hw: u32,            // B H W, H W
    chunk: u32, nchunks: u32,   // pixels per partial sum, partial sums
    d_off: u32, d_bs: u32,
    gt_off: u32, gt_bs: u32,
    mask_off: u32, mask_bs: u32,
    dd_off: u32, dd_bs: u32,    // the gradient's view
    term: u32,                  // the slot of the terms buffer this output owns
    pad0: u32,
    beta: f32, weight: f32,     // smooth-L1 threshold, the term's weight in the total
}

// Pixel q of the flattened batch: (d - gt, valid).
fn depth_error(q: u32, hw: u32, d_off: u32, d_bs: u32, gt_off: u32, gt_bs: u32, mask_off: u32, mask_bs: u32) -> vec2<f32> {
    let b = q / hw;
    let yx = q % hw;
    let e = depth[d_off + b * d_bs + yx] - gt[gt_off + b * gt_bs + yx];
    return vec2<f32>(e, select(0.0, 1.0, mask[mask_off + b * mask_bs + yx] > 0.5));
}
