//#import shared/bn_plane
// BatchNorm training-mode output (src/nn/batchnorm.rs): y = fma(x, alpha, shift)
// per channel with the batch statistics' alpha and shift, then ReLU when
// relu = 1. Each invocation does V consecutive elements of one plane, so the
// two per-channel loads are shared.

const V: u32 = 8u;

// read_write so that x and y may be views of one buffer (wgpu refuses one
// buffer bound read-only and read-write in the same dispatch).
//#bindings read_write x; read stats; read_write y

//#entry
    let q = group_plane(gid, nwg, groups);
    let alpha = stats[2u * q.c + q.ch];
    let shift = stats[3u * q.c + q.ch];
    let xb = x_at(q, nwg);
    let yb = y_at(q, nwg);
    for (var j = 0u; j < V; j++) {
        let i = q.k * V + j;
        let v = fma(x[xb + min(i, q.hw - 1u)], alpha, shift);
        let out = select(v, max(v, 0.0), relu != 0u);
        if (q.live && i < q.hw) {
            y[yb + i] = out;
        }
    }
}
