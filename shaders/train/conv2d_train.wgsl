//#import shared/conv_window
// Convolution for training (src/nn/conv_train.rs). Every shape is a run-time
// parameter (uniform block `p`); compile-time constants (set by
// conv_train.rs) select the variant, so the taps unroll into straight-line
// code: kernel size K, stride S, padding PAD, the form (TRANSPOSED), the input
// columns (WIN) and rows (NR) a block reads, and V4: the input and output
// rows start at multiples of 4 elements, so a window is read as NV aligned
// vec4 loads (window value j at element OFF + j) instead of WIN scalar ones
// (OFF = 0), and 4 output columns of a channel are stored as one vec4.
//
// Direct form (TRANSPOSED = false), zero padding outside x:
//   y[b, o, oy, ox] = sum_{i, ky, kx} wp[o][i][ky][kx] * x[b, i, oy*S - PAD + ky, ox*S - PAD + kx]
// Transposed form (TRANSPOSED = true; stride 2, padding PT = (K - 1) / 2; S = PAD = 1 here):
//   y[b, o, Y, X] = sum over (i, yi, xi, ky, kx) with Y = 2 yi - PT + ky, X = 2 xi - PT + kx
//                   of wp[o][i][ky][kx] * x[b, i, yi, xi]
// then + bias[o] (flags bit 0) and + the old y (flags bit 1: accumulate).
//
// Uses: forward of Conv2d (direct) and of ConvTranspose2d (transposed);
// backward data of a stride-1 Conv2d (direct, flipped and transposed
// weights), of a stride-2 Conv2d (transposed) and of ConvTranspose2d (direct,
// stride 2).
//
// wp is the packed weight (conv2d_pack.wgsl): per block of 8 output channels,
// [cin][K*K] pairs of vec4 (channels 0-3, 4-7), zero past the last channel.
//
// One invocation: 8 output channels of 4 rows x 8 columns (direct), or of the
// 2 x 2 outputs of 2 x 8 input pixels (transposed). Per input channel it
// loads the K*K weight pairs and the NR input rows the block needs once, then
// gives every accumulator all its taps at once. On lavapipe every storage
// load is a per-lane gather (a vec4 costs about what a scalar does) and the
// accumulators live in memory, so both counts matter: with V4, 36 to 55
// multiply-adds per load instruction (k3, k5; 25 for k1), each accumulator
// read and written once per input channel.
//
// The helpers take constant index arguments (j, p, ky, kx, qa, qc): once
// inlined, every array index and `if` below is a constant, so the arrays stay
// in registers and the unused taps fold away. They pass pointers to whole
// variables only (naga 30's SPIR-V writer fails on `&v.field` arguments) and
// select nothing with `switch` (lavapipe's compile time and memory explode).
// Branches on constants that hold calls are `//#if` blocks (src/gpu/preprocess.rs),
// dropped from the text: lavapipe inlines every call before it folds, so a dead
// branch costs as much pipeline-creation time as a live one.

struct P {
    batch: u32,
    cin: u32,
    h: u32,
    w: u32,
    in_off: u32,
    in_bs: u32,
    cout: u32,
    oh: u32,
    ow: u32,
    out_off: u32,
    out_bs: u32,
    bias_off: u32,
    flags: u32,
}

// The same buffers as src and dst, for the aligned loads and stores.
//#bindings uniform p: P; read src, wp: array<vec4<f32>>, bias; read_write dst; read src4: array<vec4<f32>>; read_write dst4: array<vec4<f32>>

const KK: u32 = K * K;
// Padding of the transposed form, and its first input row relative to the block's.
const PT: u32 = (K - 1u) / 2u;
const TD0: i32 = -i32(PT / 2u);

// The NR input rows of a block (at most 11: k5, stride 2, 4 output rows).
alias Rows = array<Win, 11>;
// The K*K weight pairs of one input channel: tap t at [2t] (channels 0-3), [2t + 1] (4-7).
alias Wk = array<vec4<f32>, 50>;
// The block's accumulators: output j (a row, or a row pair's quad), pixel i,
// at [2(8j + i)] and [2(8j + i) + 1].
alias Acc = array<vec4<f32>, 128>;

// Where an invocation reads and writes.
struct Ctx {
    h: u32, w: u32, cin: u32, in_base: u32,     // the input item: [cin, h, w] from in_base
    cout: u32, oh: u32, ow: u32, out_base: u32, // the output item
    bias_off: u32, flags: u32,
    co0: u32, wbase: u32,                        // the first output channel, its first weight vec4
    live: bool,
    // the invocation's lane in its subgroup (SG only)
    lane: u32,
}

// Input row i of the block: row iy0 + i (zero past NR).
fn load_row(i: u32, plane: u32, iy0: i32, x0: i32, c: Ctx) -> Win {
    var r: Win;
    if (i < NR) {
        r = load_win(plane, iy0 + i32(i), x0, c.h, c.w);
    }
    return r;
}

fn load_rows(plane: u32, iy0: i32, x0: i32, c: Ctx) -> Rows {
    return Rows(load_row(0u, plane, iy0, x0, c), load_row(1u, plane, iy0, x0, c), load_row(2u, plane, iy0, x0, c),
        load_row(3u, plane, iy0, x0, c), load_row(4u, plane, iy0, x0, c), load_row(5u, plane, iy0, x0, c),
        load_row(6u, plane, iy0, x0, c), load_row(7u, plane, iy0, x0, c), load_row(8u, plane, iy0, x0, c),
        load_row(9u, plane, iy0, x0, c), load_row(10u, plane, iy0, x0, c));
}

// Weight vec4 j of the channel's K*K pairs (from vec4 index wi; zero past them).
fn wl(j: u32, wi: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    if (j < 2u * KK) {
        v = wp[wi + j];
    }
    return v;
}

fn wl10(j: u32, wi: u32, wk: ptr<function, Wk>) {
    (*wk)[j] = wl(j, wi);
    (*wk)[j + 1u] = wl(j + 1u, wi);
    (*wk)[j + 2u] = wl(j + 2u, wi);
    (*wk)[j + 3u] = wl(j + 3u, wi);
    (*wk)[j + 4u] = wl(j + 4u, wi);
    (*wk)[j + 5u] = wl(j + 5u, wi);
    (*wk)[j + 6u] = wl(j + 6u, wi);
    (*wk)[j + 7u] = wl(j + 7u, wi);
    (*wk)[j + 8u] = wl(j + 8u, wi);
    (*wk)[j + 9u] = wl(j + 9u, wi);
}

// With SG the lanes of a subgroup (all in one channel block: the dispatch
// pads each block's invocations to a multiple of 64) load the pairs between
// them and broadcast each (see conv2d.wgsl); generated by
// src/gpu/unroll.rs, conv_train_weights_sg.
{{LOAD_WK_SG}}

fn load_wk(wi: u32, wk: ptr<function, Wk>) {
    wl10(0u, wi, wk);
//#if K > 1
    wl10(10u, wi, wk);
//#endif
//#if K > 3
    wl10(20u, wi, wk);
    wl10(30u, wi, wk);
    wl10(40u, wi, wk);
//#endif
}

// Input channel ci of a block: its K*K weight pairs into wk, and its NR rows.
fn load_channel(ci: u32, iy0: i32, x0: i32, c: Ctx, wk: ptr<function, Wk>) -> Rows {
    load_wk_any(c.wbase + ci * 2u * KK, c.lane, wk);
    return load_rows(c.in_base + ci * c.h * c.w, iy0, x0, c);
}

// Accumulator pair k += v * weight pair t.
fn mac(a: ptr<function, Acc>, k: u32, v: f32, wk: ptr<function, Wk>, t: u32) {
    (*a)[2u * k] += v * (*wk)[2u * t];
    (*a)[2u * k + 1u] += v * (*wk)[2u * t + 1u];
}

// ---- stores ----

fn store1(v: f32, oy: u32, ox: u32, co: u32, c: Ctx) {
    let ok = c.live && oy < c.oh && ox < c.ow && co < c.cout;
    let cc = min(co, c.cout - 1u);
    let idx = c.out_base + (cc * c.oh + min(oy, c.oh - 1u)) * c.ow + min(ox, c.ow - 1u);
    var r = v;
    if ((c.flags & 1u) != 0u) {
        r += bias[c.bias_off + cc];
    }
    if ((c.flags & 2u) != 0u) {
        r += dst[idx];
    }
    if (ok) {
        dst[idx] = r;
    }
}

// Channels co0..co0+7 of pixel (oy, ox): accumulator pair k.
fn store_px(a: ptr<function, Acc>, k: u32, oy: u32, ox: u32, c: Ctx) {
    let va = (*a)[2u * k];
    let vb = (*a)[2u * k + 1u];
    store1(va.x, oy, ox, c.co0, c);
    store1(va.y, oy, ox, c.co0 + 1u, c);
    store1(va.z, oy, ox, c.co0 + 2u, c);
    store1(va.w, oy, ox, c.co0 + 3u, c);
    store1(vb.x, oy, ox, c.co0 + 4u, c);
    store1(vb.y, oy, ox, c.co0 + 5u, c);
    store1(vb.z, oy, ox, c.co0 + 6u, c);
    store1(vb.w, oy, ox, c.co0 + 7u, c);
}

// Output j of the block: pixel i at row oy, column ox0 + i * step.
fn store_out(a: ptr<function, Acc>, j: u32, oy: u32, ox0: u32, step: u32, c: Ctx) {
    store_px(a, 8u * j, oy, ox0, c);
    store_px(a, 8u * j + 1u, oy, ox0 + step, c);
    store_px(a, 8u * j + 2u, oy, ox0 + 2u * step, c);
    store_px(a, 8u * j + 3u, oy, ox0 + 3u * step, c);
    store_px(a, 8u * j + 4u, oy, ox0 + 4u * step, c);
    store_px(a, 8u * j + 5u, oy, ox0 + 5u * step, c);
    store_px(a, 8u * j + 6u, oy, ox0 + 6u * step, c);
    store_px(a, 8u * j + 7u, oy, ox0 + 7u * step, c);
}

// (V4) Columns ox..ox+3 (ox a multiple of 4) of channel co, row oy.
fn store4(v: vec4<f32>, oy: u32, ox: u32, co: u32, c: Ctx) {
    let ok = c.live && oy < c.oh && ox < c.ow && co < c.cout;
    let cc = min(co, c.cout - 1u);
    let idx = c.out_base + (cc * c.oh + min(oy, c.oh - 1u)) * c.ow + min(ox, c.ow - 4u);
    var r = v;
    if ((c.flags & 1u) != 0u) {
        r += vec4<f32>(bias[c.bias_off + cc]);
    }
    if ((c.flags & 2u) != 0u) {
        r += dst4[idx / 4u];
    }
    if (ok) {
        dst4[idx / 4u] = r;
    }
}

// Channel ch of accumulator group k (of pixel group k .. k + 3).
fn ch4(a: ptr<function, Acc>, k: u32, ch: u32) -> vec4<f32> {
    let q = ch / 4u;
    let e = ch % 4u;
    return vec4<f32>((*a)[2u * k + q][e], (*a)[2u * (k + 1u) + q][e], (*a)[2u * (k + 2u) + q][e], (*a)[2u * (k + 3u) + q][e]);
}

// (V4) Channel ch of direct output row j: columns ox0..ox0+7.
fn d_store_ch(ch: u32, j: u32, a: ptr<function, Acc>, oy: u32, ox0: u32, c: Ctx) {
    store4(ch4(a, 8u * j, ch), oy, ox0, c.co0 + ch, c);
    store4(ch4(a, 8u * j + 4u, ch), oy, ox0 + 4u, c.co0 + ch, c);
}

// (V4) Channel ch of the transposed block's output row 2 rr + qa: columns
// ox0..ox0+15 interleave quads j (even columns) and j + 1 (odd).
fn t_store_ch(ch: u32, rr: u32, qa: u32, a: ptr<function, Acc>, oy: u32, ox0: u32, c: Ctx) {
    let j = 4u * rr + 2u * qa;
    let ev0 = ch4(a, 8u * j, ch);
    let ev1 = ch4(a, 8u * j + 4u, ch);
    let od0 = ch4(a, 8u * (j + 1u), ch);
    let od1 = ch4(a, 8u * (j + 1u) + 4u, ch);
    store4(vec4<f32>(ev0.x, od0.x, ev0.y, od0.y), oy, ox0, c.co0 + ch, c);
    store4(vec4<f32>(ev0.z, od0.z, ev0.w, od0.w), oy, ox0 + 4u, c.co0 + ch, c);
    store4(vec4<f32>(ev1.x, od1.x, ev1.y, od1.y), oy, ox0 + 8u, c.co0 + ch, c);
    store4(vec4<f32>(ev1.z, od1.z, ev1.w, od1.w), oy, ox0 + 12u, c.co0 + ch, c);
}

// (V4) All 8 channels of one output row.
fn d_store_row(j: u32, a: ptr<function, Acc>, oy: u32, ox0: u32, c: Ctx) {
    d_store_ch(0u, j, a, oy, ox0, c);
    d_store_ch(1u, j, a, oy, ox0, c);
    d_store_ch(2u, j, a, oy, ox0, c);
    d_store_ch(3u, j, a, oy, ox0, c);
    d_store_ch(4u, j, a, oy, ox0, c);
    d_store_ch(5u, j, a, oy, ox0, c);
    d_store_ch(6u, j, a, oy, ox0, c);
    d_store_ch(7u, j, a, oy, ox0, c);
}

fn t_store_row(rr: u32, qa: u32, a: ptr<function, Acc>, oy: u32, ox0: u32, c: Ctx) {
    t_store_ch(0u, rr, qa, a, oy, ox0, c);
    t_store_ch(1u, rr, qa, a, oy, ox0, c);
    t_store_ch(2u, rr, qa, a, oy, ox0, c);
    t_store_ch(3u, rr, qa, a, oy, ox0, c);
    t_store_ch(4u, rr, qa, a, oy, ox0, c);
    t_store_ch(5u, rr, qa, a, oy, ox0, c);
    t_store_ch(6u, rr, qa, a, oy, ox0, c);
    t_store_ch(7u, rr, qa, a, oy, ox0, c);
}

// ---- direct form: output row j of the block reads input rows j*S + ky ----

fn d_tap(kx: u32, ky: u32, j: u32, i: u32, a: ptr<function, Acc>, rs: ptr<function, Rows>, wk: ptr<function, Wk>) {
    if (kx < K) {
        let e = OFF + i * S + kx;
        mac(a, 8u * j + i, (*rs)[j * S + ky][e / 4u][e % 4u], wk, ky * K + kx);
    }
}

fn d_row(ky: u32, j: u32, i: u32, a: ptr<function, Acc>, rs: ptr<function, Rows>, wk: ptr<function, Wk>) {
    if (ky < K) {
        d_tap(0u, ky, j, i, a, rs, wk);
//#if K > 1
        d_tap(1u, ky, j, i, a, rs, wk);
        d_tap(2u, ky, j, i, a, rs, wk);
//#endif
//#if K > 3
        d_tap(3u, ky, j, i, a, rs, wk);
        d_tap(4u, ky, j, i, a, rs, wk);
//#endif
    }
}

// All taps of the channel for output row j, pixel i.
fn d_px(j: u32, i: u32, a: ptr<function, Acc>, rs: ptr<function, Rows>, wk: ptr<function, Wk>) {
    d_row(0u, j, i, a, rs, wk);
//#if K > 1
    d_row(1u, j, i, a, rs, wk);
    d_row(2u, j, i, a, rs, wk);
//#endif
//#if K > 3
    d_row(3u, j, i, a, rs, wk);
    d_row(4u, j, i, a, rs, wk);
//#endif
}

fn d_out(j: u32, a: ptr<function, Acc>, rs: ptr<function, Rows>, wk: ptr<function, Wk>) {
    d_px(j, 0u, a, rs, wk);
    d_px(j, 1u, a, rs, wk);
    d_px(j, 2u, a, rs, wk);
    d_px(j, 3u, a, rs, wk);
    d_px(j, 4u, a, rs, wk);
    d_px(j, 5u, a, rs, wk);
    d_px(j, 6u, a, rs, wk);
    d_px(j, 7u, a, rs, wk);
}

fn direct(oy0: u32, ox0: u32, c: Ctx) {
    var a: Acc;
    let x0 = i32(ox0 * S) - i32(PAD);
    let iy0 = i32(oy0 * S) - i32(PAD);
    for (var ci = 0u; ci < c.cin; ci++) {
        var wk: Wk;
        var rs = load_channel(ci, iy0, x0, c, &wk);
        d_out(0u, &a, &rs, &wk);
        d_out(1u, &a, &rs, &wk);
        d_out(2u, &a, &rs, &wk);
        d_out(3u, &a, &rs, &wk);
    }
//#if V4
    d_store_row(0u, &a, oy0, ox0, c);
    d_store_row(1u, &a, oy0 + 1u, ox0, c);
    d_store_row(2u, &a, oy0 + 2u, ox0, c);
    d_store_row(3u, &a, oy0 + 3u, ox0, c);
//#else
    store_out(&a, 0u, oy0, ox0, 1u, c);
    store_out(&a, 1u, oy0 + 1u, ox0, 1u, c);
    store_out(&a, 2u, oy0 + 2u, ox0, 1u, c);
    store_out(&a, 3u, oy0 + 3u, ox0, 1u, c);
//#endif
}

// ---- transposed form: input rows m0 + r (r = 0, 1) give output quads
// j = 4r + 2 qa + qc; pixel i of quad j is output (2(m0 + r) + qa, 2(n0 + i) + qc).
// It takes the taps with ky = qa + PT and kx = qc + PT (mod 2), from input
// (m0 + r + dy, n0 + i + dx), dy = (qa + PT - ky) / 2, dx = (qc + PT - kx) / 2
// (each -1, 0 or 1). The block's rows start at input row m0 + TD0, its
// columns at n0 - 1. ----

fn t_tap(kx: u32, ky: u32, r: u32, qa: u32, qc: u32, i: u32, a: ptr<function, Acc>, rs: ptr<function, Rows>, wk: ptr<function, Wk>) {
    if (ky < K && kx < K && (ky + PT) % 2u == qa && (kx + PT) % 2u == qc) {
        let dy = (i32(qa + PT) - i32(ky)) / 2;
        let dx = (i32(qc + PT) - i32(kx)) / 2;
        let e = OFF + u32(i32(i) + 1 + dx);
        mac(a, 8u * (4u * r + 2u * qa + qc) + i, (*rs)[u32(i32(r) + dy - TD0)][e / 4u][e % 4u], wk, ky * K + kx);
    }
}

fn t_row(ky: u32, r: u32, qa: u32, qc: u32, i: u32, a: ptr<function, Acc>, rs: ptr<function, Rows>, wk: ptr<function, Wk>) {
    t_tap(0u, ky, r, qa, qc, i, a, rs, wk);
//#if K > 1
    t_tap(1u, ky, r, qa, qc, i, a, rs, wk);
    t_tap(2u, ky, r, qa, qc, i, a, rs, wk);
//#endif
//#if K > 3
    t_tap(3u, ky, r, qa, qc, i, a, rs, wk);
    t_tap(4u, ky, r, qa, qc, i, a, rs, wk);
//#endif
}

fn t_px(r: u32, qa: u32, qc: u32, i: u32, a: ptr<function, Acc>, rs: ptr<function, Rows>, wk: ptr<function, Wk>) {
    t_row(0u, r, qa, qc, i, a, rs, wk);
//#if K > 1
    t_row(1u, r, qa, qc, i, a, rs, wk);
    t_row(2u, r, qa, qc, i, a, rs, wk);
//#endif
//#if K > 3
    t_row(3u, r, qa, qc, i, a, rs, wk);
    t_row(4u, r, qa, qc, i, a, rs, wk);
//#endif
}

fn t_out(r: u32, qa: u32, qc: u32, a: ptr<function, Acc>, rs: ptr<function, Rows>, wk: ptr<function, Wk>) {
    t_px(r, qa, qc, 0u, a, rs, wk);
    t_px(r, qa, qc, 1u, a, rs, wk);
    t_px(r, qa, qc, 2u, a, rs, wk);
    t_px(r, qa, qc, 3u, a, rs, wk);
    t_px(r, qa, qc, 4u, a, rs, wk);
    t_px(r, qa, qc, 5u, a, rs, wk);
    t_px(r, qa, qc, 6u, a, rs, wk);
    t_px(r, qa, qc, 7u, a, rs, wk);
}

fn transposed(m0: u32, n0: u32, c: Ctx) {
    var a: Acc;
    let x0 = i32(n0) - i32(PAD);
    let iy0 = i32(m0) + TD0;
    for (var ci = 0u; ci < c.cin; ci++) {
        var wk: Wk;
        var rs = load_channel(ci, iy0, x0, c, &wk);
        t_out(0u, 0u, 0u, &a, &rs, &wk);
        t_out(0u, 0u, 1u, &a, &rs, &wk);
        t_out(0u, 1u, 0u, &a, &rs, &wk);
        t_out(0u, 1u, 1u, &a, &rs, &wk);
        t_out(1u, 0u, 0u, &a, &rs, &wk);
        t_out(1u, 0u, 1u, &a, &rs, &wk);
        t_out(1u, 1u, 0u, &a, &rs, &wk);
        t_out(1u, 1u, 1u, &a, &rs, &wk);
    }
    let oy = 2u * m0;
    let ox = 2u * n0;
//#if V4
    t_store_row(0u, 0u, &a, oy, ox, c);
    t_store_row(0u, 1u, &a, oy + 1u, ox, c);
    t_store_row(1u, 0u, &a, oy + 2u, ox, c);
    t_store_row(1u, 1u, &a, oy + 3u, ox, c);
//#else
    store_out(&a, 0u, oy, ox, 2u, c);
    store_out(&a, 1u, oy, ox + 1u, 2u, c);
    store_out(&a, 2u, oy + 1u, ox, 2u, c);
    store_out(&a, 3u, oy + 1u, ox + 1u, 2u, c);
    store_out(&a, 4u, oy + 2u, ox, 2u, c);
    store_out(&a, 5u, oy + 2u, ox + 1u, 2u, c);
    store_out(&a, 6u, oy + 3u, ox, 2u, c);
    store_out(&a, 7u, oy + 3u, ox + 1u, 2u, c);
//#endif
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>{{SG_ARG}}) {
    //#opaque_locals
    // invocations: (channel block, batch item, row block, column block)
    var nyb = (oh + 3u) / 4u;
    var nxb = (ow + 7u) / 8u;
    if (TRANSPOSED) {
        nyb = (oh + 3u) / 4u;
        nxb = ((ow + 1u) / 2u + 7u) / 8u;
    }
    let ncb = (cout + 7u) / 8u;
    // invocations per channel block (with SG a multiple of 64, so that no
    // subgroup spans two blocks)
    let count = batch * nyb * nxb;
    let per = select(count, (count + 63u) / 64u * 64u, SG);
    let n = ncb * per;
    let cb = clamped_id(gid, nwg, n) / per;
    let rem = clamped_id(gid, nwg, n) - cb * per;
    let live = linear_id(gid, nwg) < n && rem < count;
    let id = min(rem, count - 1u);
    let xb = id % nxb;
    let yb = (id / nxb) % nyb;
    let b = id / (nxb * nyb);
    let c = Ctx(h, w, cin, in_off + b * in_bs, cout, oh, ow, out_off + b * out_bs, bias_off, flags,
        cb * 8u, cb * cin * KK * 2u, live, {{LANE}});
//#if TRANSPOSED
    transposed(yb * 2u, xb * 8u, c);
//#else
    direct(yb * 4u, xb * 8u, c);
//#endif
}
