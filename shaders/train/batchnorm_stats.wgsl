//#import shared/bn_plane
// BatchNorm training statistics, first stage (src/nn/batchnorm.rs): partial
// sums per channel over fixed chunks, written to a [C, chunks] matrix that
// reduce_rows adds up in chunk order.
//   pass 0: sum of x;   pass 1: sum of (x - mean)^2, mean = stats[sum_off + c] / n.
// Chunk k (< cpp) of a plane sums its elements k, k + cpp, k + 2 cpp, ...
// (chunk of them, those < hw), in that order: neighbouring invocations read
// neighbouring elements. Chunks of channel c are ordered (batch item, chunk
// in plane), so the invocation index is also the index of its partial sum.

//#bindings read x, stats; read_write part

//#entry
    let squares = pass_ == 1u;
    let q = chunk_plane(gid, nwg, cpp);
    let base = x_at(q, nwg);
    let mean = select(0.0, stats[sum_off + q.ch] / f32(n), squares);
    var acc = 0.0;
    for (var j = 0u; j < chunk; j++) {
        let i = q.k + j * cpp;
        let d = x[base + min(i, q.hw - 1u)] - mean;
        let t = select(d, d * d, squares);
        acc += select(0.0, t, i < q.hw);
    }
    if (q.live) {
        part[q.id] = acc;
    }
}
