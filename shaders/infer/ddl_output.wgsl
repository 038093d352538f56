// DDL-MVS head output (SPEC 4.2): activations of the six-channel map Z, the
// mode selection by pi / sigma, and the metric depth / mode centres.
// Z [6, H, W]; Dn [H/2, W/2] the normalised stage-1 depth; coef = (dmin, R, -, -).
// mix [6, H, W] = (Mu0, Mu1, sigma0, sigma1, pi0, edge), depth / mode [H, W];
// mode = 1 where mode 0 has the higher peak (pi0 / sigma0 > pi1 / sigma1, strict).

//#bindings uniform coef: vec4<f32>; read dn, z; read_write depth, mix, mode


//#entry id < N
    let y = id / W;
    let x = id % W;
    let dmin = coef.x;
    let r = coef.y;
    let up = dn[(y / 2u) * (W / 2u) + x / 2u];
    let mu0 = tanh_stable(z[id]);
    let mu1 = tanh_stable(z[N + id]);
    let s0 = clamp(sigmoid(z[2u * N + id]), 0.01, 1.0) * r;
    let s1 = clamp(sigmoid(z[3u * N + id]), 0.01, 1.0) * r;
    let pi0 = sigmoid(z[4u * N + id]);
    let edge = sigmoid(z[5u * N + id]);
    let m0 = pi0 / s0 > (1.0 - pi0) / s1;
    let c0 = (up + mu0) * r + dmin;
    let c1 = (up + mu1) * r + dmin;
    if (live) {
        depth[id] = select(c1, c0, m0);
        mix[id] = c0;
        mix[N + id] = c1;
        mix[2u * N + id] = s0;
        mix[3u * N + id] = s1;
        mix[4u * N + id] = pi0;
        mix[5u * N + id] = edge;
        mode[id] = select(0.0, 1.0, m0);
    }
}
