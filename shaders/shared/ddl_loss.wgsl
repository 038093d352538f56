//#import shared/ddl_loss_params
//#import shared/smooth_l1
// The per-pixel maths that ddl_loss_partials and ddl_loss_grad share (SPEC 7
// and the two terms beyond it, src/train/loss.rs). The kernels declare `gt`
// and `mask`.

// Laplacian density pi * exp(-|e| / s) / (2 s).
fn laplace(pi: f32, e: f32, s: f32) -> f32 {
    return pi * exp(-abs(e) / s) / (2.0 * s);
}

// Edge ground truth at flat GT index gi (column x, row y): a second
// difference of GT above tau along x or y; first/last column (row) never.
fn edge_gt(gi: u32, x: u32, y: u32, w: u32, h: u32, tau: f32) -> f32 {
    let in_x = x >= 1u && x + 1u < w;
    let in_y = y >= 1u && y + 1u < h;
    let c = 2.0 * gt[gi];
    let hx = abs(c - gt[select(gi, gi - 1u, in_x)] - gt[select(gi, gi + 1u, in_x)]) > tau;
    let hy = abs(c - gt[select(gi, gi - w, in_y)] - gt[select(gi, gi + w, in_y)]) > tau;
    return select(0.0, 1.0, (in_x && hx) || (in_y && hy));
}

// The other surface at a valid pixel (x, y) of GT value gv: over the valid
// pixels of the (2 radius + 1)^2 window (clamped to the map), lo = the least
// and hi = the greatest GT; where hi - lo > tau the window holds a depth step
// and the other surface is the farther of hi and lo from gv (hi on a tie).
// Returns (depth, 1) there, (gv, 0) elsewhere. gb, mb: the batch item's
// first GT and mask index.
fn other_surface(gb: u32, mb: u32, x: u32, y: u32, gv: f32, w: u32, h: u32, radius: u32, tau: f32) -> vec2<f32> {
    let x0 = select(0u, x - radius, x >= radius);
    let y0 = select(0u, y - radius, y >= radius);
    let x1 = min(x + radius, w - 1u);
    let y1 = min(y + radius, h - 1u);
    var lo = gv;
    var hi = gv;
    for (var yy = y0; yy <= y1; yy++) {
        for (var xx = x0; xx <= x1; xx++) {
            let i = yy * w + xx;
            let v = gt[gb + i];
            let ok = mask[mb + i] > 0.5;
            lo = select(lo, min(lo, v), ok);
            hi = select(hi, max(hi, v), ok);
        }
    }
    let step = hi - lo > tau;
    let alt = select(lo, hi, hi - gv >= gv - lo);
    return vec2<f32>(select(gv, alt, step), select(0.0, 1.0, step));
}
