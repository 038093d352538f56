// Weight gradient of a convolution, deterministic first stage
// (src/nn/conv_train.rs): partial sums over fixed chunks of rows, added up
// in chunk order by reduce_rows.wgsl afterwards.
//
// Both kinds of convolution share one form. A "grid" map g (channels ng,
// size gh x gw) and a "window" map x (channels nwc, size wh x ww):
//   dw[i][c][ky][kx] = sum_{b, gy, gx} g[b, i, gy, gx] * x[b, c, gy*S - pad + ky, gx*S - pad + kx]
// (zero outside x). Conv2d: g = dy, x = the input. ConvTranspose2d
// (stride 2, padding 1): g = the (low-resolution) input, x = dy. Either way
// the row index ((i * nwc + c) * K + ky) * K + kx is PyTorch's weight layout.
//
// One invocation: 8 grid channels x R "row groups" (a window channel c and a
// kernel row ky; K taps each) over the grid rows [chunk * chunk_rows, +chunk_rows)
// of the flattened (b, gy), 8 grid columns at a time: the 64 grid values of
// a step each feed R * K multiply-adds, every window value 8 per tap.
// part[row * nchunks + chunk] = that partial sum.
// K, S, WIN (= 7 S + K window columns) and R are compile-time constants.

struct P {
    batch: u32,
    ng: u32,
    gh: u32,
    gw: u32,
    g_off: u32,
    g_bs: u32,
    nwc: u32,
    wh: u32,
    ww: u32,
    w_off: u32,
    w_bs: u32,
    pad: u32,
    chunk_rows: u32,
    nchunks: u32,
}

@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> gsrc: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<f32>;
@group(0) @binding(3) var<storage, read_write> part: array<f32>;

const KK: u32 = K * K;

// 8 grid pixels x 8 grid channels: p{i}a = channels 0-3 at pixel i, p{i}b = 4-7.
struct Blk {
    p0a: vec4<f32>, p0b: vec4<f32>, p1a: vec4<f32>, p1b: vec4<f32>,
    p2a: vec4<f32>, p2b: vec4<f32>, p3a: vec4<f32>, p3b: vec4<f32>,
    p4a: vec4<f32>, p4b: vec4<f32>, p5a: vec4<f32>, p5b: vec4<f32>,
    p6a: vec4<f32>, p6b: vec4<f32>, p7a: vec4<f32>, p7b: vec4<f32>,
}

// One value for each of 8 pixels (or 8 channels).
struct X8 {
    lo: vec4<f32>,
    hi: vec4<f32>,
}

// Up to 20 consecutive window values of one row (WIN of them loaded).
struct Win {
    q0: vec4<f32>, q1: vec4<f32>, q2: vec4<f32>, q3: vec4<f32>, q4: vec4<f32>,
}

// Accumulators: slot (j, kx) = j * K + kx holds 8 grid channels (a: 0-3, b: 4-7).
struct Slots {
    s0a: vec4<f32>, s0b: vec4<f32>, s1a: vec4<f32>, s1b: vec4<f32>,
    s2a: vec4<f32>, s2b: vec4<f32>, s3a: vec4<f32>, s3b: vec4<f32>,
    s4a: vec4<f32>, s4b: vec4<f32>, s5a: vec4<f32>, s5b: vec4<f32>,
    s6a: vec4<f32>, s6b: vec4<f32>, s7a: vec4<f32>, s7b: vec4<f32>,
    s8a: vec4<f32>, s8b: vec4<f32>, s9a: vec4<f32>, s9b: vec4<f32>,
    s10a: vec4<f32>, s10b: vec4<f32>, s11a: vec4<f32>, s11b: vec4<f32>,
    s12a: vec4<f32>, s12b: vec4<f32>, s13a: vec4<f32>, s13b: vec4<f32>,
    s14a: vec4<f32>, s14b: vec4<f32>, s15a: vec4<f32>, s15b: vec4<f32>,
    s16a: vec4<f32>, s16b: vec4<f32>, s17a: vec4<f32>, s17b: vec4<f32>,
    s18a: vec4<f32>, s18b: vec4<f32>, s19a: vec4<f32>, s19b: vec4<f32>,
    s20a: vec4<f32>, s20b: vec4<f32>, s21a: vec4<f32>, s21b: vec4<f32>,
    s22a: vec4<f32>, s22b: vec4<f32>, s23a: vec4<f32>, s23b: vec4<f32>,
}

// Per-invocation values, passed down.
struct Ctx {
    wh: u32,
    ww: u32,
    nwc: u32,
    pad: u32,
    rg0: u32,
    nrg: u32,
}

// Window value j from column x0 of the row at rb (ok: the row exists), zero
// outside; j is a constant at every call, so the WIN test folds away.
fn ldj(j: u32, rb: u32, ok: bool, x0: i32, w: u32) -> f32 {
    var v = 0.0;
    if (j < WIN) {
        let x = x0 + i32(j);
        let e = src[rb + u32(clamp(x, 0, i32(w) - 1))];
        v = select(0.0, e, ok && x >= 0 && x < i32(w));
    }
    return v;
}

fn load_win(plane: u32, iy: i32, x0: i32, h: u32, w: u32) -> Win {
    let ok = iy >= 0 && iy < i32(h);
    let rb = plane + u32(clamp(iy, 0, i32(h) - 1)) * w;
    return Win(
        vec4<f32>(ldj(0u, rb, ok, x0, w), ldj(1u, rb, ok, x0, w), ldj(2u, rb, ok, x0, w), ldj(3u, rb, ok, x0, w)),
        vec4<f32>(ldj(4u, rb, ok, x0, w), ldj(5u, rb, ok, x0, w), ldj(6u, rb, ok, x0, w), ldj(7u, rb, ok, x0, w)),
        vec4<f32>(ldj(8u, rb, ok, x0, w), ldj(9u, rb, ok, x0, w), ldj(10u, rb, ok, x0, w), ldj(11u, rb, ok, x0, w)),
        vec4<f32>(ldj(12u, rb, ok, x0, w), ldj(13u, rb, ok, x0, w), ldj(14u, rb, ok, x0, w), ldj(15u, rb, ok, x0, w)),
        vec4<f32>(ldj(16u, rb, ok, x0, w), ldj(17u, rb, ok, x0, w), ldj(18u, rb, ok, x0, w), ldj(19u, rb, ok, x0, w)),
    );
}

// Window elements S*i + kx for the 8 grid pixels i (kx a constant at every call).
fn tap(r: Win, kx: u32) -> X8 {
    var t = X8(r.q1, r.q2);
    if (S == 1u) {
        switch kx {
            case 0u: { t = X8(r.q0, r.q1); }
            case 1u: { t = X8(vec4<f32>(r.q0.yzw, r.q1.x), vec4<f32>(r.q1.yzw, r.q2.x)); }
            case 2u: { t = X8(vec4<f32>(r.q0.zw, r.q1.xy), vec4<f32>(r.q1.zw, r.q2.xy)); }
            case 3u: { t = X8(vec4<f32>(r.q0.w, r.q1.xyz), vec4<f32>(r.q1.w, r.q2.xyz)); }
            default: {}
        }
    } else {
        switch kx {
            case 0u: { t = X8(vec4<f32>(r.q0.xz, r.q1.xz), vec4<f32>(r.q2.xz, r.q3.xz)); }
            case 1u: { t = X8(vec4<f32>(r.q0.yw, r.q1.yw), vec4<f32>(r.q2.yw, r.q3.yw)); }
            case 2u: { t = X8(vec4<f32>(r.q0.z, r.q1.xz, r.q2.x), vec4<f32>(r.q2.z, r.q3.xz, r.q4.x)); }
            case 3u: { t = X8(vec4<f32>(r.q0.w, r.q1.yw, r.q2.y), vec4<f32>(r.q2.w, r.q3.yw, r.q4.y)); }
            default: { t = X8(vec4<f32>(r.q1.xz, r.q2.xz), vec4<f32>(r.q3.xz, r.q4.xz)); }
        }
    }
    return t;
}

// 8 grid values of one channel row from column gx0 on (zero past gw).
fn grid_row(rb: u32, gx0: u32, gw: u32) -> X8 {
    let l = gw - 1u;
    return X8(
        vec4<f32>(select(0.0, gsrc[rb + min(gx0, l)], gx0 < gw), select(0.0, gsrc[rb + min(gx0 + 1u, l)], gx0 + 1u < gw),
            select(0.0, gsrc[rb + min(gx0 + 2u, l)], gx0 + 2u < gw), select(0.0, gsrc[rb + min(gx0 + 3u, l)], gx0 + 3u < gw)),
        vec4<f32>(select(0.0, gsrc[rb + min(gx0 + 4u, l)], gx0 + 4u < gw), select(0.0, gsrc[rb + min(gx0 + 5u, l)], gx0 + 5u < gw),
            select(0.0, gsrc[rb + min(gx0 + 6u, l)], gx0 + 6u < gw), select(0.0, gsrc[rb + min(gx0 + 7u, l)], gx0 + 7u < gw)),
    );
}

// The 8 x 8 grid block: channel rows c = 0..7 at rb + min(c, cmax) * step
// (channels past the last repeat it; their sums are not stored), transposed to pixels.
fn load_grid(rb: u32, step: u32, cmax: u32, gx0: u32, gw: u32) -> Blk {
    let c0 = grid_row(rb, gx0, gw);
    let c1 = grid_row(rb + min(1u, cmax) * step, gx0, gw);
    let c2 = grid_row(rb + min(2u, cmax) * step, gx0, gw);
    let c3 = grid_row(rb + min(3u, cmax) * step, gx0, gw);
    let c4 = grid_row(rb + min(4u, cmax) * step, gx0, gw);
    let c5 = grid_row(rb + min(5u, cmax) * step, gx0, gw);
    let c6 = grid_row(rb + min(6u, cmax) * step, gx0, gw);
    let c7 = grid_row(rb + min(7u, cmax) * step, gx0, gw);
    return Blk(
        vec4<f32>(c0.lo.x, c1.lo.x, c2.lo.x, c3.lo.x), vec4<f32>(c4.lo.x, c5.lo.x, c6.lo.x, c7.lo.x),
        vec4<f32>(c0.lo.y, c1.lo.y, c2.lo.y, c3.lo.y), vec4<f32>(c4.lo.y, c5.lo.y, c6.lo.y, c7.lo.y),
        vec4<f32>(c0.lo.z, c1.lo.z, c2.lo.z, c3.lo.z), vec4<f32>(c4.lo.z, c5.lo.z, c6.lo.z, c7.lo.z),
        vec4<f32>(c0.lo.w, c1.lo.w, c2.lo.w, c3.lo.w), vec4<f32>(c4.lo.w, c5.lo.w, c6.lo.w, c7.lo.w),
        vec4<f32>(c0.hi.x, c1.hi.x, c2.hi.x, c3.hi.x), vec4<f32>(c4.hi.x, c5.hi.x, c6.hi.x, c7.hi.x),
        vec4<f32>(c0.hi.y, c1.hi.y, c2.hi.y, c3.hi.y), vec4<f32>(c4.hi.y, c5.hi.y, c6.hi.y, c7.hi.y),
        vec4<f32>(c0.hi.z, c1.hi.z, c2.hi.z, c3.hi.z), vec4<f32>(c4.hi.z, c5.hi.z, c6.hi.z, c7.hi.z),
        vec4<f32>(c0.hi.w, c1.hi.w, c2.hi.w, c3.hi.w), vec4<f32>(c4.hi.w, c5.hi.w, c6.hi.w, c7.hi.w),
    );
}

// s + sum_i x[i] * g[pixel i] (channels 0-3 in lo, 4-7 in hi), in pixel order.
fn dot8(s: X8, x: X8, g: Blk) -> X8 {
    let lo = s.lo + x.lo.x * g.p0a + x.lo.y * g.p1a + x.lo.z * g.p2a + x.lo.w * g.p3a
        + x.hi.x * g.p4a + x.hi.y * g.p5a + x.hi.z * g.p6a + x.hi.w * g.p7a;
    let hi = s.hi + x.lo.x * g.p0b + x.lo.y * g.p1b + x.lo.z * g.p2b + x.lo.w * g.p3b
        + x.hi.x * g.p4b + x.hi.y * g.p5b + x.hi.z * g.p6b + x.hi.w * g.p7b;
    return X8(lo, hi);
}

// Slot s (a constant at every call: the switch folds away).
fn dot_slot(s: u32, a: ptr<function, Slots>, x: X8, g: Blk) {
    switch s {
        case 0u: { let t = dot8(X8((*a).s0a, (*a).s0b), x, g); (*a).s0a = t.lo; (*a).s0b = t.hi; }
        case 1u: { let t = dot8(X8((*a).s1a, (*a).s1b), x, g); (*a).s1a = t.lo; (*a).s1b = t.hi; }
        case 2u: { let t = dot8(X8((*a).s2a, (*a).s2b), x, g); (*a).s2a = t.lo; (*a).s2b = t.hi; }
        case 3u: { let t = dot8(X8((*a).s3a, (*a).s3b), x, g); (*a).s3a = t.lo; (*a).s3b = t.hi; }
        case 4u: { let t = dot8(X8((*a).s4a, (*a).s4b), x, g); (*a).s4a = t.lo; (*a).s4b = t.hi; }
        case 5u: { let t = dot8(X8((*a).s5a, (*a).s5b), x, g); (*a).s5a = t.lo; (*a).s5b = t.hi; }
        case 6u: { let t = dot8(X8((*a).s6a, (*a).s6b), x, g); (*a).s6a = t.lo; (*a).s6b = t.hi; }
        case 7u: { let t = dot8(X8((*a).s7a, (*a).s7b), x, g); (*a).s7a = t.lo; (*a).s7b = t.hi; }
        case 8u: { let t = dot8(X8((*a).s8a, (*a).s8b), x, g); (*a).s8a = t.lo; (*a).s8b = t.hi; }
        case 9u: { let t = dot8(X8((*a).s9a, (*a).s9b), x, g); (*a).s9a = t.lo; (*a).s9b = t.hi; }
        case 10u: { let t = dot8(X8((*a).s10a, (*a).s10b), x, g); (*a).s10a = t.lo; (*a).s10b = t.hi; }
        case 11u: { let t = dot8(X8((*a).s11a, (*a).s11b), x, g); (*a).s11a = t.lo; (*a).s11b = t.hi; }
        case 12u: { let t = dot8(X8((*a).s12a, (*a).s12b), x, g); (*a).s12a = t.lo; (*a).s12b = t.hi; }
        case 13u: { let t = dot8(X8((*a).s13a, (*a).s13b), x, g); (*a).s13a = t.lo; (*a).s13b = t.hi; }
        case 14u: { let t = dot8(X8((*a).s14a, (*a).s14b), x, g); (*a).s14a = t.lo; (*a).s14b = t.hi; }
        case 15u: { let t = dot8(X8((*a).s15a, (*a).s15b), x, g); (*a).s15a = t.lo; (*a).s15b = t.hi; }
        case 16u: { let t = dot8(X8((*a).s16a, (*a).s16b), x, g); (*a).s16a = t.lo; (*a).s16b = t.hi; }
        case 17u: { let t = dot8(X8((*a).s17a, (*a).s17b), x, g); (*a).s17a = t.lo; (*a).s17b = t.hi; }
        case 18u: { let t = dot8(X8((*a).s18a, (*a).s18b), x, g); (*a).s18a = t.lo; (*a).s18b = t.hi; }
        case 19u: { let t = dot8(X8((*a).s19a, (*a).s19b), x, g); (*a).s19a = t.lo; (*a).s19b = t.hi; }
        case 20u: { let t = dot8(X8((*a).s20a, (*a).s20b), x, g); (*a).s20a = t.lo; (*a).s20b = t.hi; }
        case 21u: { let t = dot8(X8((*a).s21a, (*a).s21b), x, g); (*a).s21a = t.lo; (*a).s21b = t.hi; }
        case 22u: { let t = dot8(X8((*a).s22a, (*a).s22b), x, g); (*a).s22a = t.lo; (*a).s22b = t.hi; }
        case 23u: { let t = dot8(X8((*a).s23a, (*a).s23b), x, g); (*a).s23a = t.lo; (*a).s23b = t.hi; }
        default: {}
    }
}

fn get_slot(s: u32, a: ptr<function, Slots>) -> X8 {
    var v = X8(vec4<f32>(0.0), vec4<f32>(0.0));
    switch s {
        case 0u: { v = X8((*a).s0a, (*a).s0b); }
        case 1u: { v = X8((*a).s1a, (*a).s1b); }
        case 2u: { v = X8((*a).s2a, (*a).s2b); }
        case 3u: { v = X8((*a).s3a, (*a).s3b); }
        case 4u: { v = X8((*a).s4a, (*a).s4b); }
        case 5u: { v = X8((*a).s5a, (*a).s5b); }
        case 6u: { v = X8((*a).s6a, (*a).s6b); }
        case 7u: { v = X8((*a).s7a, (*a).s7b); }
        case 8u: { v = X8((*a).s8a, (*a).s8b); }
        case 9u: { v = X8((*a).s9a, (*a).s9b); }
        case 10u: { v = X8((*a).s10a, (*a).s10b); }
        case 11u: { v = X8((*a).s11a, (*a).s11b); }
        case 12u: { v = X8((*a).s12a, (*a).s12b); }
        case 13u: { v = X8((*a).s13a, (*a).s13b); }
        case 14u: { v = X8((*a).s14a, (*a).s14b); }
        case 15u: { v = X8((*a).s15a, (*a).s15b); }
        case 16u: { v = X8((*a).s16a, (*a).s16b); }
        case 17u: { v = X8((*a).s17a, (*a).s17b); }
        case 18u: { v = X8((*a).s18a, (*a).s18b); }
        case 19u: { v = X8((*a).s19a, (*a).s19b); }
        case 20u: { v = X8((*a).s20a, (*a).s20b); }
        case 21u: { v = X8((*a).s21a, (*a).s21b); }
        case 22u: { v = X8((*a).s22a, (*a).s22b); }
        case 23u: { v = X8((*a).s23a, (*a).s23b); }
        default: {}
    }
    return v;
}

// Window channel and kernel row of row group j of this invocation (idle
// groups past the last repeat it; their sums are not stored).
fn group_of(j: u32, c: Ctx) -> vec2<u32> {
    let rg = min(c.rg0 + j, c.nrg - 1u);
    return vec2<u32>(rg / K, rg % K);
}

// Row group j at grid row gy, columns from gx0 (window batch-item base wbase).
fn group_step(j: u32, a: ptr<function, Slots>, g: Blk, wbase: u32, gy: u32, x0: i32, c: Ctx) {
    if (j < R) {
        let ck = group_of(j, c);
        let iy = i32(gy * S + ck.y) - i32(c.pad);
        let r = load_win(wbase + ck.x * c.wh * c.ww, iy, x0, c.wh, c.ww);
        if (K > 0u) { dot_slot(j * K, a, tap(r, 0u), g); }
        if (K > 1u) { dot_slot(j * K + 1u, a, tap(r, 1u), g); }
        if (K > 2u) { dot_slot(j * K + 2u, a, tap(r, 2u), g); }
        if (K > 3u) { dot_slot(j * K + 3u, a, tap(r, 3u), g); }
        if (K > 4u) { dot_slot(j * K + 4u, a, tap(r, 4u), g); }
    }
}

// part[(row0 + i * i_stride) * nchunks + chunk] = v[i] for the grid channels i that exist.
fn store8(v: X8, row0: u32, i_stride: u32, n_i: u32, ok: bool, chunk: u32, nchunks: u32) {
    let at = row0 * nchunks + chunk;
    let step = i_stride * nchunks;
    if (ok && n_i > 0u) { part[at] = v.lo.x; }
    if (ok && n_i > 1u) { part[at + step] = v.lo.y; }
    if (ok && n_i > 2u) { part[at + 2u * step] = v.lo.z; }
    if (ok && n_i > 3u) { part[at + 3u * step] = v.lo.w; }
    if (ok && n_i > 4u) { part[at + 4u * step] = v.hi.x; }
    if (ok && n_i > 5u) { part[at + 5u * step] = v.hi.y; }
    if (ok && n_i > 6u) { part[at + 6u * step] = v.hi.z; }
    if (ok && n_i > 7u) { part[at + 7u * step] = v.hi.w; }
}

// Stores the partial sums of row group j (grid channels g0.., n_i of them).
fn group_store(j: u32, a: ptr<function, Slots>, g0: u32, n_i: u32, chunk: u32, nchunks: u32, live: bool, c: Ctx) {
    if (j < R) {
        let ck = group_of(j, c);
        let ok = live && c.rg0 + j < c.nrg;
        let row0 = ((g0 * c.nwc + ck.x) * K + ck.y) * K;
        let i_stride = c.nwc * KK;
        if (K > 0u) { store8(get_slot(j * K, a), row0, i_stride, n_i, ok, chunk, nchunks); }
        if (K > 1u) { store8(get_slot(j * K + 1u, a), row0 + 1u, i_stride, n_i, ok, chunk, nchunks); }
        if (K > 2u) { store8(get_slot(j * K + 2u, a), row0 + 2u, i_stride, n_i, ok, chunk, nchunks); }
        if (K > 3u) { store8(get_slot(j * K + 3u, a), row0 + 3u, i_stride, n_i, ok, chunk, nchunks); }
        if (K > 4u) { store8(get_slot(j * K + 4u, a), row0 + 4u, i_stride, n_i, ok, chunk, nchunks); }
    }
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let batch = p.batch;
    let ng = p.ng;
    let gh = p.gh;
    let gw = p.gw;
    let g_off = p.g_off;
    let g_bs = p.g_bs;
    let nwc = p.nwc;
    let wh = p.wh;
    let ww = p.ww;
    let w_off = p.w_off;
    let w_bs = p.w_bs;
    let pad = p.pad;
    let chunk_rows = p.chunk_rows;
    let nchunks = p.nchunks;
    // invocations: (chunk, row-group block, grid-channel block), the last fastest
    let ngb = (ng + 7u) / 8u;
    let nrg = nwc * K;
    let nrb = (nrg + R - 1u) / R;
    let n = nchunks * nrb * ngb;
    let live = linear_id(gid, nwg) < n;
    let id = clamped_id(gid, nwg, n);
    let g0 = (id % ngb) * 8u;
    let rb = (id / ngb) % nrb;
    let chunk = id / (ngb * nrb);
    let c = Ctx(wh, ww, nwc, pad, rb * R, nrg);
    let ghw = gh * gw;
    let row0 = chunk * chunk_rows;
    let row1 = min(row0 + chunk_rows, batch * gh);
    let nxb = (gw + 7u) / 8u;
    let cmax = ng - 1u - g0;
    var a: Slots;
    for (var r = row0; r < row1; r++) {
        let b = r / gh;
        let gy = r % gh;
        let grb = g_off + b * g_bs + g0 * ghw + gy * gw;
        let wbase = w_off + b * w_bs;
        for (var xb = 0u; xb < nxb; xb++) {
            let gx0 = xb * 8u;
            let g = load_grid(grb, ghw, cmax, gx0, gw);
            let x0 = i32(gx0 * S) - i32(pad);
            group_step(0u, &a, g, wbase, gy, x0, c);
            group_step(1u, &a, g, wbase, gy, x0, c);
            group_step(2u, &a, g, wbase, gy, x0, c);
            group_step(3u, &a, g, wbase, gy, x0, c);
            group_step(4u, &a, g, wbase, gy, x0, c);
            group_step(5u, &a, g, wbase, gy, x0, c);
            group_step(6u, &a, g, wbase, gy, x0, c);
            group_step(7u, &a, g, wbase, gy, x0, c);
            group_step(8u, &a, g, wbase, gy, x0, c);
            group_step(9u, &a, g, wbase, gy, x0, c);
            group_step(10u, &a, g, wbase, gy, x0, c);
            group_step(11u, &a, g, wbase, gy, x0, c);
            group_step(12u, &a, g, wbase, gy, x0, c);
            group_step(13u, &a, g, wbase, gy, x0, c);
            group_step(14u, &a, g, wbase, gy, x0, c);
            group_step(15u, &a, g, wbase, gy, x0, c);
        }
    }
    group_store(0u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(1u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(2u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(3u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(4u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(5u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(6u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(7u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(8u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(9u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(10u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(11u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(12u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(13u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(14u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
    group_store(15u, &a, g0, min(ng - g0, 8u), chunk, nchunks, live, c);
}
