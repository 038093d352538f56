//#import shared/ddl_loss
// DDL-MVS training loss (SPEC 7), stage 3 of 3: dout [B, 7, H, W], the
// gradient of the total loss with respect to out's channels
// (D0, Mu0, Mu1, sigma0, sigma1, pi0, edge), the surfaces term included
// (ddl_loss_partials.wgsl). N comes from terms[5] (written
// by ddl_loss_finalize on the device), nothing from the host: the list may be
// replayed every step. One invocation per pixel, gathering the smoothness
// stencils of the five centres that touch its depth (itself, x -+ 1, y -+ 1).
// Same per-pixel maths as ddl_loss_partials.wgsl and loss_cpu.

//#bindings read out, gt, mask, terms; read_write dout

// d [-log(p + 1e-5)] / d (Mu0, Mu1, sigma0, sigma1, pi0) times scale, at the
// target depth t: p = pi0 a0 + (1 - pi0) a1.
struct NllGrad {
    mu0: f32,
    mu1: f32,
    s0: f32,
    s1: f32,
    pi0: f32,
}

fn nll_grad(mu0: f32, mu1: f32, s0: f32, s1: f32, pi0: f32, t: f32, scale: f32) -> NllGrad {
    let e0 = mu0 - t;
    let e1 = mu1 - t;
    let a0 = laplace(1.0, e0, s0);
    let a1 = laplace(1.0, e1, s1);
    let pr = pi0 * a0 + (1.0 - pi0) * a1;
    let k = -scale / (pr + 1e-5);
    let k0 = k * pi0 * a0;
    let k1 = k * (1.0 - pi0) * a1;
    return NllGrad(-k0 * sign(e0) / s0, -k1 * sign(e1) / s1, k0 * (abs(e0) / s0 - 1.0) / s0, k1 * (abs(e1) / s1 - 1.0) / s1, k * (a0 - a1));
}

// Flat index base + off (off may be negative).
fn at(base: u32, off: i32) -> u32 {
    return u32(i32(base) + off);
}

// d|2c - m - q| / dc times the edge weight, where the stencil counts (else 0).
fn arm(c: f32, m: f32, q: f32, wgt: f32, on: bool) -> f32 {
    return select(0.0, sign(2.0 * c - m - q) * wgt, on);
}

//#entry id < n
    let count = terms[5];
    let inv_n = select(0.0, 1.0 / count, count > 0.0);
    let cs = w_smooth * inv_n;
    let plane = h * w;
    let b = id / plane;
    let yx = id % plane;
    let y = yx / w;
    let x = yx % w;
    let o = out_off + b * out_bs + yx;
    let mi = mask_off + b * mask_bs + yx;
    let gi = gt_off + b * gt_bs + yx;
    let eo = o + 6u * plane;
    let iw = i32(w);
    // neighbour offsets, 0 where off the map
    let l1 = select(0, -1, x >= 1u);
    let l2 = select(0, -2, x >= 2u);
    let r1 = select(0, 1, x + 1u < w);
    let r2 = select(0, 2, x + 2u < w);
    let u1 = select(0, -iw, y >= 1u);
    let u2 = select(0, -2 * iw, y >= 2u);
    let d1 = select(0, iw, y + 1u < h);
    let d2 = select(0, 2 * iw, y + 2u < h);
    let dc = out[o];
    let dl1 = out[at(o, l1)];
    let dl2 = out[at(o, l2)];
    let dr1 = out[at(o, r1)];
    let dr2 = out[at(o, r2)];
    let du1 = out[at(o, u1)];
    let du2 = out[at(o, u2)];
    let dd1 = out[at(o, d1)];
    let dd2 = out[at(o, d2)];
    let ec = out[eo];
    let wc = exp(smooth_beta * ec);
    let wl = exp(smooth_beta * out[at(eo, l1)]);
    let wr = exp(smooth_beta * out[at(eo, r1)]);
    let wu = exp(smooth_beta * out[at(eo, u1)]);
    let wd = exp(smooth_beta * out[at(eo, d1)]);
    let vc = mask[mi] > 0.5;
    let vl = mask[at(mi, l1)] > 0.5;
    let vr = mask[at(mi, r1)] > 0.5;
    let vu = mask[at(mi, u1)] > 0.5;
    let vd = mask[at(mi, d1)] > 0.5;
    // which stencils count: valid centre, centre on an interior column / row
    let in_x = x >= 1u && x + 1u < w;
    let in_y = y >= 1u && y + 1u < h;
    let on_l = vl && x >= 2u;
    let on_r = vr && x + 2u < w;
    let on_u = vu && y >= 2u;
    let on_d = vd && y + 2u < h;
    let centre = arm(dc, dl1, dr1, wc, vc && in_x) + arm(dc, du1, dd1, wc, vc && in_y);
    let around = arm(dl1, dl2, dc, wl, on_l) + arm(dr1, dc, dr2, wr, on_r) + arm(du1, du2, dc, wu, on_u) + arm(dd1, dc, dd2, wd, on_d);
    let g_smooth = cs * (2.0 * centre - around);
    let ax = select(0.0, abs(2.0 * dc - dl1 - dr1), in_x);
    let ay = select(0.0, abs(2.0 * dc - du1 - dd1), in_y);
    let g_edge_smooth = select(0.0, cs * smooth_beta * wc * (ay + ax), vc);
    // depth, edge
    let gv = gt[gi];
    let g_depth = select(0.0, w_depth * inv_n * dsl1(dc - gv, beta), vc) + g_smooth;
    let egt = edge_gt(gi, x, y, w, h, tau);
    let g_edge = w_edge * dsl1(ec - egt, beta) * (1.0 + (edge_pos - 1.0) * egt) / npx + g_edge_smooth;
    // bimodal Laplacian NLL at GT, and at the other surface where there is one
    let mu0 = out[o + plane];
    let mu1 = out[o + 2u * plane];
    let s0 = out[o + 3u * plane];
    let s1 = out[o + 4u * plane];
    let pi0 = out[o + 5u * plane];
    let gb = nll_grad(mu0, mu1, s0, s1, pi0, gv, w_bimodal * inv_n);
    let alt = other_surface(gt_off + b * gt_bs, mask_off + b * mask_bs, x, y, gv, w, h, radius, tau);
    let sa = nll_grad(mu0, mu1, s0, s1, pi0, alt.x, w_surfaces * inv_n);
    let on = vc && alt.y > 0.5;
    let q = dout_off + b * dout_bs + yx;
    // select, not multiply: a masked-out pixel may hold any values
    if (live) {
        dout[q] = g_depth;
        dout[q + plane] = select(0.0, gb.mu0, vc) + select(0.0, sa.mu0, on);
        dout[q + 2u * plane] = select(0.0, gb.mu1, vc) + select(0.0, sa.mu1, on);
        dout[q + 3u * plane] = select(0.0, gb.s0, vc) + select(0.0, sa.s0, on);
        dout[q + 4u * plane] = select(0.0, gb.s1, vc) + select(0.0, sa.s1, on);
        dout[q + 5u * plane] = select(0.0, gb.pi0, vc) + select(0.0, sa.pi0, on);
        dout[q + 6u * plane] = g_edge;
    }
}

