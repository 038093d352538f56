//#import shared/bn_plane
// BatchNorm backward, first stage (src/nn/batchnorm.rs): per channel and
// fixed chunk, the partial sums of g and of (x - mean) * g, where g = dy, or
// dy * (y > 0) after a fused ReLU (PyTorch's relu backward reads the output).
// Chunks as in batchnorm_stats.wgsl; sums of g go to part[0 .. C * chunks],
// sums of (x - mean) * g to part[C * chunks ..].

struct P {
    c: u32,
    b: u32,
    hw: u32,
    chunk: u32,
    cpp: u32,
    x_off: u32,
    x_bstride: u32,
    y_off: u32,
    y_bstride: u32,
    dy_off: u32,
    dy_bstride: u32,
    relu: u32,
}

@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> y: array<f32>;
@group(0) @binding(3) var<storage, read> dy: array<f32>;
@group(0) @binding(4) var<storage, read> stats: array<f32>;
@group(0) @binding(5) var<storage, read_write> part: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let chunk = opaque(p.chunk, nwg);
    let cpp = opaque(p.cpp, nwg);
    let relu = opaque(p.relu, nwg) != 0u;
    let q = chunk_plane(gid, nwg, cpp);
    let mean = stats[q.ch];
    let xb = plane_at(q, opaque(p.x_off, nwg), opaque(p.x_bstride, nwg));
    let yb = plane_at(q, opaque(p.y_off, nwg), opaque(p.y_bstride, nwg));
    let db = plane_at(q, opaque(p.dy_off, nwg), opaque(p.dy_bstride, nwg));
    var acc_g = 0.0;
    var acc_dot = 0.0;
    for (var j = 0u; j < chunk; j++) {
        let i = q.k + j * cpp;
        let ii = min(i, q.hw - 1u);
        let g = relu_grad(dy[db + ii], y[yb + ii], relu);
        let inside = i < q.hw;
        acc_g += select(0.0, g, inside);
        acc_dot += select(0.0, (x[xb + ii] - mean) * g, inside);
    }
    if (q.live) {
        part[q.id] = acc_g;
        part[q.total + q.id] = acc_dot;
    }
}
