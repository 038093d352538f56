// DDL-MVS mixture output activations, training forward (SPEC 4.2), batched,
// shapes at run time. One invocation per pixel of Z [B, 6, H, W]:
//   mu_k = tanh(Z_k), sigma_k = clamp(sigmoid(Z_{2+k}), 0.01, 1) * R,
//   pi0 = sigmoid(Z4), edge = sigmoid(Z5), U = Dn[y / 2][x / 2],
//   Mu_k = (U + mu_k) * R + dmin, mode = 1 where pi0 / sigma0 > (1 - pi0) / sigma1
//   (strict: ties choose mode 1), depth = mode ? Mu0 : Mu1.
// out [B, 8, H, W] = (depth, Mu0, Mu1, sigma0, sigma1, pi0, edge, mode).
// range holds (dmin, R = dmax - dmin) per batch item. Same maths as ddl_output.wgsl.

struct P {
    n: u32, // B * H * W
    h: u32,
    w: u32,
    dh: u32, // Dn plane
    dw: u32,
    z_off: u32,
    z_bs: u32,
    dn_off: u32,
    dn_bs: u32,
    out_off: u32,
    out_bs: u32,
}

//#bindings uniform p: P; read z, dn, drange; read_write out

//#entry id < n
    let plane = h * w;
    let b = id / plane;
    let yx = id % plane;
    let y = yx / w;
    let x = yx % w;
    let zi = z_off + b * z_bs + yx;
    let dmin = drange[2u * b];
    let r = drange[2u * b + 1u];
    let up = dn[dn_off + b * dn_bs + (y / 2u) * dw + x / 2u];
    let mu0 = tanh_stable(z[zi]);
    let mu1 = tanh_stable(z[zi + plane]);
    let s0 = clamp(sigmoid(z[zi + 2u * plane]), 0.01, 1.0) * r;
    let s1 = clamp(sigmoid(z[zi + 3u * plane]), 0.01, 1.0) * r;
    let pi0 = sigmoid(z[zi + 4u * plane]);
    let edge = sigmoid(z[zi + 5u * plane]);
    let m0 = pi0 / s0 > (1.0 - pi0) / s1;
    let c0 = (up + mu0) * r + dmin;
    let c1 = (up + mu1) * r + dmin;
    let o = out_off + b * out_bs + yx;
    if (live) {
        out[o] = select(c1, c0, m0);
        out[o + plane] = c0;
        out[o + 2u * plane] = c1;
        out[o + 3u * plane] = s0;
        out[o + 4u * plane] = s1;
        out[o + 5u * plane] = pi0;
        out[o + 6u * plane] = edge;
        out[o + 7u * plane] = select(0.0, 1.0, m0);
    }
}
