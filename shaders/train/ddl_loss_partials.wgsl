//#import shared/ddl_loss
// DDL-MVS training loss (SPEC 7), stage 1 of 3: per-chunk partial sums.
// Invocation c adds up pixels [c * chunk, (c + 1) * chunk) of the flattened
// [B, H, W] batch, in order, and writes row k of the [6, nchunks] matrix
// part: 0 valid-pixel count, 1 smoothness-L1(D0 - GT) over valid pixels,
// 2 the edge-aware smoothness T over valid centres, 3 smoothness-L1(edge - E_gt)
// over all pixels (times edge_pos where E_gt = 1), 4 -log(p + 1e-5) of the
// bimodal Laplacian over valid pixels, 5 the same at the other surface's depth
// where a valid pixel's window holds a depth step (shared/ddl_loss.wgsl).
// reduce_rows then sums the rows and ddl_loss_finalize weights them.
// out [B, >= 7, H, W] = (D0, Mu0, Mu1, sigma0, sigma1, pi0, edge, ..);
// gt, mask [B, 1, H, W]; valid where mask > 0.5. The per-pixel maths is the
// same as in ddl_loss_grad.wgsl and loss_cpu (src/train/loss.rs).

//#bindings read out, gt, mask; read_write part

// The six per-pixel terms (rows of part).
struct Terms {
    count: f32,
    depth: f32,
    smoothness: f32,
    edge: f32,
    nll: f32,
    surfaces: f32,
}

fn pixel_terms(q: u32, g: P) -> Terms {
    let plane = g.h * g.w;
    let b = q / plane;
    let yx = q % plane;
    let y = yx / g.w;
    let x = yx % g.w;
    let o = g.out_off + b * g.out_bs + yx;
    let gi = g.gt_off + b * g.gt_bs + yx;
    let valid = mask[g.mask_off + b * g.mask_bs + yx] > 0.5;
    let d = out[o];
    let mu0 = out[o + plane];
    let mu1 = out[o + 2u * plane];
    let s0 = out[o + 3u * plane];
    let s1 = out[o + 4u * plane];
    let pi0 = out[o + 5u * plane];
    let edge = out[o + 6u * plane];
    let gv = gt[gi];
    // smoothness at this centre: |second difference of D0| along y and x
    let in_x = x >= 1u && x + 1u < g.w;
    let in_y = y >= 1u && y + 1u < g.h;
    let sx = 2.0 * d - out[select(o, o - 1u, in_x)] - out[select(o, o + 1u, in_x)];
    let sy = 2.0 * d - out[select(o, o - g.w, in_y)] - out[select(o, o + g.w, in_y)];
    let ax = select(0.0, abs(sx), in_x);
    let ay = select(0.0, abs(sy), in_y);
    let smoothness = (ay + ax) * exp(g.smooth_beta * edge);
    let pr = laplace(pi0, mu0 - gv, s0) + laplace(1.0 - pi0, mu1 - gv, s1);
    let nll = -log(pr + 1e-5);
    var t: Terms;
    t.count = select(0.0, 1.0, valid);
    t.depth = select(0.0, sl1(d - gv, g.beta), valid);
    t.smoothness = select(0.0, smoothness, valid);
    let egt = edge_gt(gi, x, y, g.w, g.h, g.tau);
    t.edge = sl1(edge - egt, g.beta) * (1.0 + (g.edge_pos - 1.0) * egt);
    t.nll = select(0.0, nll, valid);
    let alt = other_surface(g.gt_off + b * g.gt_bs, g.mask_off + b * g.mask_bs, x, y, gv, g.w, g.h, g.radius, g.tau);
    let pa = laplace(pi0, mu0 - alt.x, s0) + laplace(1.0 - pi0, mu1 - alt.x, s1);
    t.surfaces = select(0.0, -log(pa + 1e-5), valid && alt.y > 0.5);
    return t;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    // the run-time values, read from the uniform once
    let g = opaque_params(nwg);
    let n = g.n;
    let chunk = g.chunk;
    let nchunks = g.nchunks;
    let live = linear_id(gid, nwg) < nchunks;
    let c = clamped_id(gid, nwg, nchunks);
    var acc = Terms(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for (var j = 0u; j < chunk; j++) {
        let q = c * chunk + j;
        let t = pixel_terms(min(q, n - 1u), g);
        let inside = q < n;
        acc.count += select(0.0, t.count, inside);
        acc.depth += select(0.0, t.depth, inside);
        acc.smoothness += select(0.0, t.smoothness, inside);
        acc.edge += select(0.0, t.edge, inside);
        acc.nll += select(0.0, t.nll, inside);
        acc.surfaces += select(0.0, t.surfaces, inside);
    }
    if (live) {
        part[c] = acc.count;
        part[nchunks + c] = acc.depth;
        part[2u * nchunks + c] = acc.smoothness;
        part[3u * nchunks + c] = acc.edge;
        part[4u * nchunks + c] = acc.nll;
        part[5u * nchunks + c] = acc.surfaces;
    }
}

