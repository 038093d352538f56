// Deterministic second stage of every training reduction: row r of a
// [rows, chunks] matrix of partial sums is added up in chunk order, one
// invocation per row, so the result never depends on scheduling.
// out[out_off + r] = scale * sum_c part[in_off + r * chunks + c] (+ out[..] when accumulate = 1).

struct P {
    rows: u32,
    chunks: u32,
    in_off: u32,
    out_off: u32,
    scale: f32,
    accumulate: u32,
}

@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> part: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let rows = opaque(p.rows, nwg);
    let chunks = opaque(p.chunks, nwg);
    let in_off = opaque(p.in_off, nwg);
    let out_off = opaque(p.out_off, nwg);
    let scale = opaque_f32(p.scale, nwg);
    let accumulate = opaque(p.accumulate, nwg) != 0u;
    let live = linear_id(gid, nwg) < rows;
    let r = clamped_id(gid, nwg, rows);
    var acc = 0.0;
    for (var c = 0u; c < chunks; c++) {
        acc += part[in_off + r * chunks + c];
    }
    var v = acc * scale;
    if (accumulate) {
        v += dst[out_off + r];
    }
    if (live) {
        dst[out_off + r] = v;
    }
}
