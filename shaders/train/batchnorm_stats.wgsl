//#import shared/bn_plane
// BatchNorm training statistics, first stage (src/nn/batchnorm.rs): partial
// sums per channel over fixed chunks, written to a [C, chunks] matrix that
// reduce_rows adds up in chunk order.
//   pass 0: sum of x;   pass 1: sum of (x - mean)^2, mean = stats[sum_off + c] / n.
// Chunk k (< cpp) of a plane sums its elements k, k + cpp, k + 2 cpp, ...
// (chunk of them, those < hw), in that order: neighbouring invocations read
// neighbouring elements. Chunks of channel c are ordered (batch item, chunk
// in plane), so the invocation index is also the index of its partial sum.

struct P {
    c: u32,
    b: u32,
    hw: u32,
    chunk: u32,
    cpp: u32,       // chunks per plane
    x_off: u32,
    x_bstride: u32,
    pass_: u32,
    n: u32,         // elements per channel (b * hw)
    sum_off: u32,   // where the channel sums of pass 0 are in `stats`
}

@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> stats: array<f32>;
@group(0) @binding(3) var<storage, read_write> part: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let chunk = opaque(p.chunk, nwg);
    let cpp = opaque(p.cpp, nwg);
    let squares = opaque(p.pass_, nwg) == 1u;
    let n = opaque(p.n, nwg);
    let sum_off = opaque(p.sum_off, nwg);
    let q = chunk_plane(gid, nwg, cpp);
    let base = plane_at(q, opaque(p.x_off, nwg), opaque(p.x_bstride, nwg));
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
