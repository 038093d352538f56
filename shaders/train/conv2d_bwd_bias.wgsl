// Bias gradient of a convolution, deterministic first stage
// (src/nn/conv_train.rs): part[o * nchunks + chunk] = the sum of dy[b, o, y, x]
// over the rows [chunk * chunk_rows, +chunk_rows) of the flattened (b, y),
// row by row, columns in order; reduce_rows.wgsl adds the chunks up.

struct P {
    batch: u32,
    c: u32,
    h: u32,
    w: u32,
    off: u32,
    bs: u32,
    chunk_rows: u32,
    nchunks: u32,
}

@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> dy: array<f32>;
@group(0) @binding(2) var<storage, read_write> part: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    //#opaque_locals
    let n = c * nchunks;
    let live = linear_id(gid, nwg) < n;
    let id = clamped_id(gid, nwg, n);
    let o = id / nchunks;
    let chunk = id % nchunks;
    let row0 = chunk * chunk_rows;
    let row1 = min(row0 + chunk_rows, batch * h);
    var acc = 0.0;
    for (var r = row0; r < row1; r++) {
        let base = off + (r / h) * bs + (o * h + r % h) * w;
        for (var x = 0u; x < w; x++) {
            acc += dy[base + x];
        }
    }
    if (live) {
        part[id] = acc;
    }
}
