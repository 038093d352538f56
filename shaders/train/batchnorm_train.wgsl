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
    let c = opaque(p.c, nwg);
    let b = opaque(p.b, nwg);
    let hw = opaque(p.hw, nwg);
    let groups = opaque(p.groups, nwg);
    let x_off = opaque(p.x_off, nwg);
    let x_bstride = opaque(p.x_bstride, nwg);
    let y_off = opaque(p.y_off, nwg);
    let y_bstride = opaque(p.y_bstride, nwg);
    let relu = opaque(p.relu, nwg) != 0u;
    let total = b * c * groups;
    let live = linear_id(gid, nwg) < total;
    let id = clamped_id(gid, nwg, total);
    let k = id % groups;
    let ch = (id / groups) % c;
    let item = id / (groups * c);
    let alpha = stats[2u * c + ch];
    let shift = stats[3u * c + ch];
    let xb = x_off + item * x_bstride + ch * hw;
    let yb = y_off + item * y_bstride + ch * hw;
    for (var j = 0u; j < V; j++) {
        let i = k * V + j;
        let v = fma(x[xb + min(i, hw - 1u)], alpha, shift);
        let out = select(v, max(v, 0.0), relu);
        if (live && i < hw) {
            y[yb + i] = out;
        }
    }
}
