// DDL-MVS mixture output activations, training backward: dout [B, 7, H, W]
// (d loss / d (depth, Mu0, Mu1, sigma0, sigma1, pi0, edge)) to dZ [B, 6, H, W].
// The depth gradient joins the chosen mode's centre (mode channel 7 of the
// forward output: 1 = mode 0); tanh' = 1 - tanh^2, sigmoid' = s (1 - s); the
// sigma clamp passes the gradient where 0.01 <= s <= 1 (PyTorch's clamp).
// One invocation per pixel; Z's activations are recomputed as the forward does.

struct P {
    n: u32, // B * H * W
    h: u32,
    w: u32,
    z_off: u32,
    z_bs: u32,
    out_off: u32,
    out_bs: u32,
    dout_off: u32,
    dout_bs: u32,
    dz_off: u32,
    dz_bs: u32,
}

//#bindings uniform p: P; read z, out, drange, dout; read_write dz

// d sigma / d Z * upstream for sigma = clamp(s, 0.01, 1) * r.
fn sigma_grad(zv: f32, g: f32, r: f32) -> f32 {
    let s = sigmoid(zv);
    let passes = s >= 0.01 && s <= 1.0;
    return select(0.0, g * r * (s * (1.0 - s)), passes);
}

//#entry id < n
    let plane = h * w;
    let b = id / plane;
    let yx = id % plane;
    let zi = z_off + b * z_bs + yx;
    let gi = dout_off + b * dout_bs + yx;
    let r = drange[2u * b + 1u];
    let m0 = out[out_off + b * out_bs + yx + 7u * plane] > 0.5;
    let gd = dout[gi];
    let mu0 = tanh_stable(z[zi]);
    let mu1 = tanh_stable(z[zi + plane]);
    let pi0 = sigmoid(z[zi + 4u * plane]);
    let edge = sigmoid(z[zi + 5u * plane]);
    let g0 = (dout[gi + plane] + select(0.0, gd, m0)) * r * (1.0 - mu0 * mu0);
    let g1 = (dout[gi + 2u * plane] + select(gd, 0.0, m0)) * r * (1.0 - mu1 * mu1);
    let g2 = sigma_grad(z[zi + 2u * plane], dout[gi + 3u * plane], r);
    let g3 = sigma_grad(z[zi + 3u * plane], dout[gi + 4u * plane], r);
    let g4 = dout[gi + 5u * plane] * (pi0 * (1.0 - pi0));
    let g5 = dout[gi + 6u * plane] * (edge * (1.0 - edge));
    let o = dz_off + b * dz_bs + yx;
    if (live) {
        dz[o] = g0;
        dz[o + plane] = g1;
        dz[o + 2u * plane] = g2;
        dz[o + 3u * plane] = g3;
        dz[o + 4u * plane] = g4;
        dz[o + 5u * plane] = g5;
    }
}
