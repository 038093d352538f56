// ---- where an invocation of a BatchNorm kernel works (batchnorm_stats,
// batchnorm_train, batchnorm_bwd_reduce, batchnorm_bwd) ----
// The kernels run over maps [b, c, hw] (batch item, channel, pixel) whose
// sizes and places are in the uniform block `p` (bn_params.wgsl).

//#import shared/bn_params

struct Plane {
    c: u32,
    b: u32,
    hw: u32,
    // invocations in all; this one's index, clamped to the last (see clamped_id)
    total: u32,
    id: u32,
    // the invocation is one of the `total` (its stores are kept)
    live: bool,
    // its channel and batch item, and its place in their plane (chunk or group)
    ch: u32,
    item: u32,
    k: u32,
}

// The sizes, and the invocation's index over the `per_plane` invocations of
// each of the b * c planes; its place (ch, item, k) is filled in by the callers.
fn invocation(gid: vec3<u32>, nwg: vec3<u32>, per_plane: u32) -> Plane {
    let c = opaque(p.c, nwg);
    let b = opaque(p.b, nwg);
    let hw = opaque(p.hw, nwg);
    let total = c * b * per_plane;
    return Plane(c, b, hw, total, clamped_id(gid, nwg, total), linear_id(gid, nwg) < total, 0u, 0u, 0u);
}

// Chunk k (< cpp) of plane (item, ch); invocations ordered (channel, batch
// item, chunk), so the index is also that of the chunk's partial sum.
fn chunk_plane(gid: vec3<u32>, nwg: vec3<u32>, cpp: u32) -> Plane {
    var q = invocation(gid, nwg, cpp);
    q.ch = q.id / (cpp * q.b);
    q.item = (q.id / cpp) % q.b;
    q.k = q.id % cpp;
    return q;
}

// Group k (< groups) of plane (item, ch); invocations ordered (batch item,
// channel, group).
fn group_plane(gid: vec3<u32>, nwg: vec3<u32>, groups: u32) -> Plane {
    var q = invocation(gid, nwg, groups);
    q.ch = (q.id / groups) % q.c;
    q.item = q.id / (groups * q.c);
    q.k = q.id % groups;
    return q;
}

// Where the invocation's plane starts in a map at `off` with batch stride
// `bstride`.
fn plane_at(q: Plane, off: u32, bstride: u32) -> u32 {
    return off + q.item * bstride + q.ch * q.hw;
}

// Where the invocation's plane starts in the maps x, y, dy and dx.
fn x_at(q: Plane, nwg: vec3<u32>) -> u32 {
    return plane_at(q, opaque(p.x_off, nwg), opaque(p.x_bstride, nwg));
}

fn y_at(q: Plane, nwg: vec3<u32>) -> u32 {
    return plane_at(q, opaque(p.y_off, nwg), opaque(p.y_bstride, nwg));
}

fn dy_at(q: Plane, nwg: vec3<u32>) -> u32 {
    return plane_at(q, opaque(p.dy_off, nwg), opaque(p.dy_bstride, nwg));
}

fn dx_at(q: Plane, nwg: vec3<u32>) -> u32 {
    return plane_at(q, opaque(p.dx_off, nwg), opaque(p.dx_bstride, nwg));
}

// The gradient g of a BatchNorm output: dy, or dy * (y > 0) after a fused
// ReLU (PyTorch's relu backward reads the output).
fn relu_grad(dy: f32, y: f32, relu: bool) -> f32 {
    return select(dy, select(dy, 0.0, y <= 0.0), relu);
}
