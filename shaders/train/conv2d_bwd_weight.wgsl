//#import shared/conv_window
// Weight gradient of a convolution, deterministic first stage
// (src/nn/conv_train.rs): partial sums over fixed chunks of rows, added up
// in chunk order by reduce_rows.wgsl afterwards.
//
// Both kinds of convolution share one form. A "grid" map g (channels ng,
// size gh x gw) and a "window" map x (channels nwc, size wh x ww):
//   dw[i][c][ky][kx] = sum_{b, gy, gx} g[b, i, gy, gx] * x[b, c, gy*S - PAD + ky, gx*S - PAD + kx]
// (zero outside x). Conv2d: g = dy, x = its input. ConvTranspose2d
// (stride 2, padding 1): g = its (low-resolution) input, x = dy. Either way
// the row index ((i * nwc + c) * K + ky) * K + kx is PyTorch's weight layout.
//
// One invocation: GB grid channels (8 or 16) x R "row groups" (a window
// channel c and a kernel row ky, K taps each) over the grid rows
// [chunk * chunk_rows, + chunk_rows) of the flattened (b, gy), 8 grid columns
// at a time: each of the 8 x GB grid values of a step feeds R * K
// multiply-adds, each window value GB per tap, and each accumulator takes
// 8 of them at once.
//   part[row * nchunks + chunk] = that partial sum.
// Compile-time constants (set by conv_train.rs): K, S, PAD, WIN (= 7 S + K
// window columns), R, GB, and V4: both maps' rows start at multiples of 4
// elements, so grid rows and windows are read as aligned vec4 loads (window
// value j at element OFF + j; NV vec4s) instead of scalar ones (OFF = 0). The
// helpers' index arguments are constants at every call, so every array index
// and `if` folds (no `switch`: see conv2d_train.wgsl); blocks that hold calls
// and depend on constants only are `//#if` blocks, dropped from the text.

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
    chunk_rows: u32,
    nchunks: u32,
}

// The same buffers as gsrc and src, for the aligned loads.
//#bindings uniform p: P; read gsrc, src; read_write part; read gsrc4: array<vec4<f32>>, src4: array<vec4<f32>>

const KK: u32 = K * K;
// vec4s of grid channels.
const GQ: u32 = GB / 4u;

// The grid block: pixel i, channels 4q..4q+3 at [4i + q].
alias Grid = array<vec4<f32>, 32>;
// Accumulators: slot s = j * K + kx (row group j, tap kx), channels 4q.. at [4s + q].
alias Slots = array<vec4<f32>, 96>;

// Per-invocation values.
struct Ctx {
    wh: u32,
    ww: u32,
    nwc: u32,
    rg0: u32,
    nrg: u32,
}

// Grid value of pixel gx (zero past gw) in the row at r.
fn gval(r: u32, gx: u32, gw: u32) -> f32 {
    return select(0.0, gsrc[r + min(gx, gw - 1u)], gx < gw);
}

// Grid pixels gx..gx+3 (a multiple of 4; zero past gw) in the row at r (a multiple of 4).
fn gvec(r: u32, gx: u32, gw: u32) -> vec4<f32> {
    return select(vec4<f32>(0.0), gsrc4[(r + min(gx, gw - 4u)) / 4u], gx < gw);
}

// Grid channel c (row at rb + min(c, cmax) * step: channels past the last
// repeat it, their sums are not stored), columns gx0..gx0+7.
fn grid_channel(c: u32, g: ptr<function, Grid>, rb: u32, step: u32, cmax: u32, gx0: u32, gw: u32) {
    if (c < GB) {
        let r = rb + min(c, cmax) * step;
        var v0: vec4<f32>;
        var v1: vec4<f32>;
//#if V4
        v0 = gvec(r, gx0, gw);
        v1 = gvec(r, gx0 + 4u, gw);
//#else
        v0 = vec4<f32>(gval(r, gx0, gw), gval(r, gx0 + 1u, gw), gval(r, gx0 + 2u, gw), gval(r, gx0 + 3u, gw));
        v1 = vec4<f32>(gval(r, gx0 + 4u, gw), gval(r, gx0 + 5u, gw), gval(r, gx0 + 6u, gw), gval(r, gx0 + 7u, gw));
//#endif
        (*g)[c / 4u][c % 4u] = v0.x;
        (*g)[4u + c / 4u][c % 4u] = v0.y;
        (*g)[8u + c / 4u][c % 4u] = v0.z;
        (*g)[12u + c / 4u][c % 4u] = v0.w;
        (*g)[16u + c / 4u][c % 4u] = v1.x;
        (*g)[20u + c / 4u][c % 4u] = v1.y;
        (*g)[24u + c / 4u][c % 4u] = v1.z;
        (*g)[28u + c / 4u][c % 4u] = v1.w;
    }
}

fn grid_quad(q: u32, g: ptr<function, Grid>, rb: u32, step: u32, cmax: u32, gx0: u32, gw: u32) {
    grid_channel(4u * q, g, rb, step, cmax, gx0, gw);
    grid_channel(4u * q + 1u, g, rb, step, cmax, gx0, gw);
    grid_channel(4u * q + 2u, g, rb, step, cmax, gx0, gw);
    grid_channel(4u * q + 3u, g, rb, step, cmax, gx0, gw);
}

// Element of window value S*i + kx.
fn wel(r: Win, i: u32, kx: u32) -> f32 {
    let e = OFF + S * i + kx;
    return r[e / 4u][e % 4u];
}

// Slot s, channel quad q += sum over the 8 pixels i of window value S*i + kx times the grid.
fn dot_quad(q: u32, s: u32, kx: u32, r: Win, a: ptr<function, Slots>, g: ptr<function, Grid>) {
    if (q < GQ) {
        (*a)[4u * s + q] = (*a)[4u * s + q]
            + wel(r, 0u, kx) * (*g)[q] + wel(r, 1u, kx) * (*g)[4u + q]
            + wel(r, 2u, kx) * (*g)[8u + q] + wel(r, 3u, kx) * (*g)[12u + q]
            + wel(r, 4u, kx) * (*g)[16u + q] + wel(r, 5u, kx) * (*g)[20u + q]
            + wel(r, 6u, kx) * (*g)[24u + q] + wel(r, 7u, kx) * (*g)[28u + q];
    }
}

fn dot_tap(kx: u32, j: u32, r: Win, a: ptr<function, Slots>, g: ptr<function, Grid>) {
    if (kx < K) {
        dot_quad(0u, j * K + kx, kx, r, a, g);
        dot_quad(1u, j * K + kx, kx, r, a, g);
//#if GB > 8
        dot_quad(2u, j * K + kx, kx, r, a, g);
        dot_quad(3u, j * K + kx, kx, r, a, g);
//#endif
    }
}

// Window channel and kernel row of row group j of this invocation (idle
// groups past the last repeat it; their sums are not stored).
fn group_of(j: u32, c: Ctx) -> vec2<u32> {
    let rg = min(c.rg0 + j, c.nrg - 1u);
    return vec2<u32>(rg / K, rg % K);
}

// Row group j at grid row gy, columns from x0 (window batch-item base wbase).
fn group_step(j: u32, a: ptr<function, Slots>, g: ptr<function, Grid>, wbase: u32, gy: u32, x0: i32, c: Ctx) {
    if (j < R) {
        let ck = group_of(j, c);
        let iy = i32(gy * S + ck.y) - i32(PAD);
        let r = load_win(wbase + ck.x * c.wh * c.ww, iy, x0, c.wh, c.ww);
        dot_tap(0u, j, r, a, g);
//#if K > 1
        dot_tap(1u, j, r, a, g);
        dot_tap(2u, j, r, a, g);
//#endif
//#if K > 3
        dot_tap(3u, j, r, a, g);
        dot_tap(4u, j, r, a, g);
//#endif
    }
}

// part[(row0 + i * i_stride) * nchunks + chunk] = grid channel 4q + i of slot s,
// for the grid channels that exist (n_i of the invocation's).
fn store_quad(q: u32, s: u32, a: ptr<function, Slots>, row0: u32, i_stride: u32, n_i: u32, ok: bool, chunk: u32, nchunks: u32) {
    if (q < GQ) {
        let v = (*a)[4u * s + q];
        let step = i_stride * nchunks;
        let at = (row0 + 4u * q * i_stride) * nchunks + chunk;
        if (ok && 4u * q < n_i) { part[at] = v.x; }
        if (ok && 4u * q + 1u < n_i) { part[at + step] = v.y; }
        if (ok && 4u * q + 2u < n_i) { part[at + 2u * step] = v.z; }
        if (ok && 4u * q + 3u < n_i) { part[at + 3u * step] = v.w; }
    }
}

fn store_tap(kx: u32, j: u32, a: ptr<function, Slots>, row0: u32, i_stride: u32, n_i: u32, ok: bool, chunk: u32, nchunks: u32) {
    if (kx < K) {
        store_quad(0u, j * K + kx, a, row0 + kx, i_stride, n_i, ok, chunk, nchunks);
        store_quad(1u, j * K + kx, a, row0 + kx, i_stride, n_i, ok, chunk, nchunks);
//#if GB > 8
        store_quad(2u, j * K + kx, a, row0 + kx, i_stride, n_i, ok, chunk, nchunks);
        store_quad(3u, j * K + kx, a, row0 + kx, i_stride, n_i, ok, chunk, nchunks);
//#endif
    }
}

// Stores the partial sums of row group j (grid channels g0.., n_i of them).
fn group_store(j: u32, a: ptr<function, Slots>, g0: u32, n_i: u32, chunk: u32, nchunks: u32, live: bool, c: Ctx) {
    if (j < R) {
        let ck = group_of(j, c);
        let ok = live && c.rg0 + j < c.nrg;
        let row0 = ((g0 * c.nwc + ck.x) * K + ck.y) * K;
        let i_stride = c.nwc * KK;
        store_tap(0u, j, a, row0, i_stride, n_i, ok, chunk, nchunks);
//#if K > 1
        store_tap(1u, j, a, row0, i_stride, n_i, ok, chunk, nchunks);
        store_tap(2u, j, a, row0, i_stride, n_i, ok, chunk, nchunks);
//#endif
//#if K > 3
        store_tap(3u, j, a, row0, i_stride, n_i, ok, chunk, nchunks);
        store_tap(4u, j, a, row0, i_stride, n_i, ok, chunk, nchunks);
//#endif
    }
}

//#entry
    // invocations: (chunk, row-group block, grid-channel block), the last fastest
    let ngb = (ng + GB - 1u) / GB;
    let nrg = nwc * K;
    let nrb = (nrg + R - 1u) / R;
    let n = nchunks * nrb * ngb;
    let live = linear_id(gid, nwg) < n;
    let id = clamped_id(gid, nwg, n);
    let g0 = (id % ngb) * GB;
    let rb = (id / ngb) % nrb;
    let chunk = id / (ngb * nrb);
    let c = Ctx(wh, ww, nwc, rb * R, nrg);
    let ghw = gh * gw;
    let cmax = ng - 1u - g0;
    let row0 = chunk * chunk_rows;
    let row1 = min(row0 + chunk_rows, batch * gh);
    let nxb = (gw + 7u) / 8u;
    var a: Slots;
    for (var r = row0; r < row1; r++) {
        let b = r / gh;
        let gy = r % gh;
        let grb = g_off + b * g_bs + g0 * ghw + gy * gw;
        let wbase = w_off + b * w_bs;
        for (var xb = 0u; xb < nxb; xb++) {
            let gx0 = xb * 8u;
            var g: Grid;
            grid_quad(0u, &g, grb, ghw, cmax, gx0, gw);
            grid_quad(1u, &g, grb, ghw, cmax, gx0, gw);
//#if GB > 8
            grid_quad(2u, &g, grb, ghw, cmax, gx0, gw);
            grid_quad(3u, &g, grb, ghw, cmax, gx0, gw);
//#endif
            let x0 = i32(gx0 * S) - i32(PAD);
            group_step(0u, &a, &g, wbase, gy, x0, c);
            group_step(1u, &a, &g, wbase, gy, x0, c);
            group_step(2u, &a, &g, wbase, gy, x0, c);
            group_step(3u, &a, &g, wbase, gy, x0, c);
//#if R > 4
            group_step(4u, &a, &g, wbase, gy, x0, c);
            group_step(5u, &a, &g, wbase, gy, x0, c);
            group_step(6u, &a, &g, wbase, gy, x0, c);
            group_step(7u, &a, &g, wbase, gy, x0, c);
//#endif
//#if R > 8
            group_step(8u, &a, &g, wbase, gy, x0, c);
            group_step(9u, &a, &g, wbase, gy, x0, c);
            group_step(10u, &a, &g, wbase, gy, x0, c);
            group_step(11u, &a, &g, wbase, gy, x0, c);
            group_step(12u, &a, &g, wbase, gy, x0, c);
            group_step(13u, &a, &g, wbase, gy, x0, c);
            group_step(14u, &a, &g, wbase, gy, x0, c);
            group_step(15u, &a, &g, wbase, gy, x0, c);
//#endif
        }
    }
    let n_i = min(ng - g0, GB);
    group_store(0u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(1u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(2u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(3u, &a, g0, n_i, chunk, nchunks, live, c);
//#if R > 4
    group_store(4u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(5u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(6u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(7u, &a, g0, n_i, chunk, nchunks, live, c);
//#endif
//#if R > 8
    group_store(8u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(9u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(10u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(11u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(12u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(13u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(14u, &a, g0, n_i, chunk, nchunks, live, c);
    group_store(15u, &a, g0, n_i, chunk, nchunks, live, c);
//#endif
}
