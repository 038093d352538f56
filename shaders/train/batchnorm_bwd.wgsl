//#import shared/bn_plane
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
    let relu = opaque(p.relu, nwg) != 0u;
    let q = group_plane(gid, nwg, opaque(p.groups, nwg));
    let mean = coef[q.ch];
    let k = coef[q.c + q.ch];
    let grad_mean = coef[2u * q.c + q.ch];
    let invstd = coef[3u * q.c + q.ch];
    let w = coef[4u * q.c + q.ch];
    let xb = plane_at(q, opaque(p.x_off, nwg), opaque(p.x_bstride, nwg));
    let yb = plane_at(q, opaque(p.y_off, nwg), opaque(p.y_bstride, nwg));
    let db = plane_at(q, opaque(p.dy_off, nwg), opaque(p.dy_bstride, nwg));
    let ob = plane_at(q, opaque(p.dx_off, nwg), opaque(p.dx_bstride, nwg));
    for (var j = 0u; j < V; j++) {
        let i = q.k * V + j;
        let ii = min(i, q.hw - 1u);
        let g = relu_grad(dy[db + ii], y[yb + ii], relu);
        let v = (g - grad_mean - (x[xb + ii] - mean) * k) * invstd * w;
        if (q.live && i < q.hw) {
            dx[ob + i] = v;
        }
    }
}
