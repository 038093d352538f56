//#import shared/bn_plane
// BatchNorm training-mode output (src/nn/batchnorm.rs): y = fma(x, alpha, shift)
// per channel with the batch statistics' alpha and shift, then ReLU when
// relu = 1. Each invocation does V consecutive elements of one plane, so the
// two per-channel loads are shared.

const V: u32 = 8u;

struct P {
    c: u32,
    b: u32,
    hw: u32,
    groups: u32,    // invocations per plane: ceil(hw / V)
    x_off: u32,
    x_bstride: u32,
    y_off: u32,
    y_bstride: u32,
    relu: u32,
}

@group(0) @binding(0) var<uniform> p: P;
// read_write so that x and y may be views of one buffer (wgpu refuses one
// buffer bound read-only and read-write in the same dispatch).
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read> stats: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let relu = opaque(p.relu, nwg) != 0u;
    let q = group_plane(gid, nwg, opaque(p.groups, nwg));
    let alpha = stats[2u * q.c + q.ch];
    let shift = stats[3u * q.c + q.ch];
    let xb = plane_at(q, opaque(p.x_off, nwg), opaque(p.x_bstride, nwg));
    let yb = plane_at(q, opaque(p.y_off, nwg), opaque(p.y_bstride, nwg));
    for (var j = 0u; j < V; j++) {
        let i = q.k * V + j;
        let v = fma(x[xb + min(i, q.hw - 1u)], alpha, shift);
        let out = select(v, max(v, 0.0), relu);
        if (q.live && i < q.hw) {
            y[yb + i] = out;
        }
    }
}
