//#import shared/bn_plane
// BatchNorm backward, first stage (src/nn/batchnorm.rs): per channel and
// fixed chunk, the partial sums of g and of (x - mean) * g, where g = dy, or
// dy * (y > 0) after a fused ReLU (PyTorch's relu backward reads the output).
// Chunks as in batchnorm_stats.wgsl; sums of g go to part[0 .. C * chunks],
// sums of (x - mean) * g to part[C * chunks ..].

//#bindings read x, y, dy, stats; read_write part

//#entry
    let q = chunk_plane(gid, nwg, cpp);
    let mean = stats[q.ch];
    let xb = x_at(q, nwg);
    let yb = y_at(q, nwg);
    let db = dy_at(q, nwg);
    var acc_g = 0.0;
    var acc_dot = 0.0;
    for (var j = 0u; j < chunk; j++) {
        let i = q.k + j * cpp;
        let ii = min(i, q.hw - 1u);
        let g = relu_grad(dy[db + ii], y[yb + ii], relu != 0u);
        let inside = i < q.hw;
        acc_g += select(0.0, g, inside);
        acc_dot += select(0.0, (x[xb + ii] - mean) * g, inside);
    }
    if (q.live) {
        part[q.id] = acc_g;
        part[q.total + q.id] = acc_dot;
    }
}
