//#import shared/bn_plane
// BatchNorm backward, input gradient (src/nn/batchnorm.rs), PyTorch's CPU
// arithmetic: dx = (g - grad_mean - (x - mean) * k) * invstd * gamma, with
// g = dy, or dy * (y > 0) after a fused ReLU. Per-channel coefficients from
// batchnorm_bwd_finalize.wgsl. V consecutive elements of one plane per
// invocation share the five coefficient loads.

const V: u32 = 8u;

// x, y and dy are only read; read_write so that any of them may share a
// buffer with dx (e.g. ranges of one gradient buffer).
//#bindings read_write x, y, dy; read coef; read_write dx

//#entry
    let q = group_plane(gid, nwg, groups);
    let mean = coef[q.ch];
    let k = coef[q.c + q.ch];
    let grad_mean = coef[2u * q.c + q.ch];
    let invstd = coef[3u * q.c + q.ch];
    let w = coef[4u * q.c + q.ch];
    let xb = x_at(q, nwg);
    let yb = y_at(q, nwg);
    let db = dy_at(q, nwg);
    let ob = dx_at(q, nwg);
    for (var j = 0u; j < V; j++) {
        let i = q.k * V + j;
        let ii = min(i, q.hw - 1u);
        let g = relu_grad(dy[db + ii], y[yb + ii], relu != 0u);
        let v = (g - grad_mean - (x[xb + ii] - mean) * k) * invstd * w;
        if (q.live && i < q.hw) {
            dx[ob + i] = v;
        }
    }
}
