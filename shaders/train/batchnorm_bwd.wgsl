// BatchNorm backward, input gradient (src/nn/batchnorm.rs), PyTorch's CPU
// arithmetic: dx = (g - grad_mean - (x - mean) * k) * invstd * gamma, with
// g = dy, or dy * (y > 0) after a fused ReLU. Per-channel coefficients from
// batchnorm_bwd_finalize.wgsl. V consecutive elements of one plane per
// invocation share the five coefficient loads.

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
    dy_off: u32,
    dy_bstride: u32,
    dx_off: u32,
    dx_bstride: u32,
    relu: u32,
}

@group(0) @binding(0) var<uniform> p: P;
// x, y and dy are only read; read_write so that any of them may share a
// buffer with dx (e.g. ranges of one gradient buffer).
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read_write> dy: array<f32>;
@group(0) @binding(4) var<storage, read> coef: array<f32>;
@group(0) @binding(5) var<storage, read_write> dx: array<f32>;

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
    let dy_off = opaque(p.dy_off, nwg);
    let dy_bstride = opaque(p.dy_bstride, nwg);
    let dx_off = opaque(p.dx_off, nwg);
    let dx_bstride = opaque(p.dx_bstride, nwg);
    let relu = opaque(p.relu, nwg) != 0u;
    let total = b * c * groups;
    let live = linear_id(gid, nwg) < total;
    let id = clamped_id(gid, nwg, total);
    let k_ = id % groups;
    let ch = (id / groups) % c;
    let item = id / (groups * c);
    let mean = coef[ch];
    let k = coef[c + ch];
    let grad_mean = coef[2u * c + ch];
    let invstd = coef[3u * c + ch];
    let w = coef[4u * c + ch];
    let xb = x_off + item * x_bstride + ch * hw;
    let yb = y_off + item * y_bstride + ch * hw;
    let db = dy_off + item * dy_bstride + ch * hw;
    let ob = dx_off + item * dx_bstride + ch * hw;
    for (var j = 0u; j < V; j++) {
        let i = k_ * V + j;
        let ii = min(i, hw - 1u);
        let d = dy[db + ii];
        let g = select(d, select(d, 0.0, y[yb + ii] <= 0.0), relu);
        let v = (g - grad_mean - (x[xb + ii] - mean) * k) * invstd * w;
        if (live && i < hw) {
            dx[ob + i] = v;
        }
    }
}
