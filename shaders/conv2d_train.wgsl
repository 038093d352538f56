// Convolution for training (src/nn/conv_train.rs). Every shape is a run-time
// parameter (uniform block `p`); only the kernel size K, the stride S, the
// input columns one row of an invocation reads (WIN) and the form
// (TRANSPOSED) are compile-time constants, so the taps unroll into
// straight-line code.
//
// Direct form (TRANSPOSED = false), zero padding outside x:
//   y[b, o, oy, ox] = sum_{i, ky, kx} wp[o][i][ky][kx] * x[b, i, oy*S - pad + ky, ox*S - pad + kx]
// Transposed form (TRANSPOSED = true; stride 2, padding PT = (K - 1) / 2; S = 1 here):
//   y[b, o, Y, X] = sum over (i, yi, xi, ky, kx) with Y = 2 yi - PT + ky, X = 2 xi - PT + kx
//                   of wp[o][i][ky][kx] * x[b, i, yi, xi]
// then + bias[o] (flags bit 0) and + the old y (flags bit 1: accumulate).
//
// Uses: forward of Conv2d (direct) and of ConvTranspose2d (transposed);
// backward-data of a stride-1 Conv2d (direct, flipped and transposed weights),
// of a stride-2 Conv2d (transposed) and of ConvTranspose2d (direct, stride 2).
//
// wp is the packed weight (conv2d_pack.wgsl): per block of 8 output channels,
// [cin][K*K] pairs of vec4 (channels 0-3, 4-7), zero past the last channel.
// One invocation: 8 output channels x 2 rows x 8 columns (direct), or the
// 2 x 2 outputs of 1 x 8 input pixels (transposed). Every load (storage loads
// are per-lane gathers on lavapipe) feeds 8 to 16 multiply-adds.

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
    pad: u32,
    bias_off: u32,
    flags: u32,
}

@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read> wp: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> dst: array<f32>;

const KK: u32 = K * K;
// Padding of the transposed form.
const PT: u32 = (K - 1u) / 2u;

// 8 output pixels x 8 channels: p{i}a = channels 0-3 of pixel i, p{i}b = 4-7.
struct Acc {
    p0a: vec4<f32>, p0b: vec4<f32>, p1a: vec4<f32>, p1b: vec4<f32>,
    p2a: vec4<f32>, p2b: vec4<f32>, p3a: vec4<f32>, p3b: vec4<f32>,
    p4a: vec4<f32>, p4b: vec4<f32>, p5a: vec4<f32>, p5b: vec4<f32>,
    p6a: vec4<f32>, p6b: vec4<f32>, p7a: vec4<f32>, p7b: vec4<f32>,
}

// One input value for each of 8 pixels.
struct X8 {
    lo: vec4<f32>,
    hi: vec4<f32>,
}

// Up to 20 consecutive input values of one row (WIN of them loaded).
struct Win {
    q0: vec4<f32>, q1: vec4<f32>, q2: vec4<f32>, q3: vec4<f32>, q4: vec4<f32>,
}

// Where an invocation reads and writes (per-invocation values, passed down).
struct Ctx {
    h: u32,
    w: u32,
    cin: u32,
    in_base: u32,
    cout: u32,
    oh: u32,
    ow: u32,
    out_base: u32,
    pad: u32,
    bias_off: u32,
    flags: u32,
    co0: u32,
    wbase: u32,
    live: bool,
}

fn fma8(a: ptr<function, Acc>, x: X8, wa: vec4<f32>, wb: vec4<f32>) {
    (*a).p0a += x.lo.x * wa; (*a).p0b += x.lo.x * wb;
    (*a).p1a += x.lo.y * wa; (*a).p1b += x.lo.y * wb;
    (*a).p2a += x.lo.z * wa; (*a).p2b += x.lo.z * wb;
    (*a).p3a += x.lo.w * wa; (*a).p3b += x.lo.w * wb;
    (*a).p4a += x.hi.x * wa; (*a).p4b += x.hi.x * wb;
    (*a).p5a += x.hi.y * wa; (*a).p5b += x.hi.y * wb;
    (*a).p6a += x.hi.z * wa; (*a).p6b += x.hi.z * wb;
    (*a).p7a += x.hi.w * wa; (*a).p7b += x.hi.w * wb;
}

// Input value j of a window starting at column x0 of the row at `rb`
// (`ok`: the row exists); zero outside the image. j is a constant at every
// call, so the WIN test folds away.
fn ldj(j: u32, rb: u32, ok: bool, x0: i32, w: u32) -> f32 {
    var v = 0.0;
    if (j < WIN) {
        let x = x0 + i32(j);
        let e = src[rb + u32(clamp(x, 0, i32(w) - 1))];
        v = select(0.0, e, ok && x >= 0 && x < i32(w));
    }
    return v;
}

// The WIN input values of row iy from column x0 on (channel plane at `plane`).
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

// Window elements S*i + kx for the 8 pixels i (kx a constant at every call).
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

// Channels co0..co0+7 of pixel (oy, ox).
fn store_px(va: vec4<f32>, vb: vec4<f32>, oy: u32, ox: u32, c: Ctx) {
    store1(va.x, oy, ox, c.co0, c);
    store1(va.y, oy, ox, c.co0 + 1u, c);
    store1(va.z, oy, ox, c.co0 + 2u, c);
    store1(va.w, oy, ox, c.co0 + 3u, c);
    store1(vb.x, oy, ox, c.co0 + 4u, c);
    store1(vb.y, oy, ox, c.co0 + 5u, c);
    store1(vb.z, oy, ox, c.co0 + 6u, c);
    store1(vb.w, oy, ox, c.co0 + 7u, c);
}

// Pixel i of the block at column ox0 + i * step.
fn store_acc(a: Acc, oy: u32, ox0: u32, step: u32, c: Ctx) {
    store_px(a.p0a, a.p0b, oy, ox0, c);
    store_px(a.p1a, a.p1b, oy, ox0 + step, c);
    store_px(a.p2a, a.p2b, oy, ox0 + 2u * step, c);
    store_px(a.p3a, a.p3b, oy, ox0 + 3u * step, c);
    store_px(a.p4a, a.p4b, oy, ox0 + 4u * step, c);
    store_px(a.p5a, a.p5b, oy, ox0 + 5u * step, c);
    store_px(a.p6a, a.p6b, oy, ox0 + 6u * step, c);
    store_px(a.p7a, a.p7b, oy, ox0 + 7u * step, c);
}

// ---- direct form ----

// Tap kx of one kernel row for both output rows (weights at vec4 index wi).
fn dtap(kx: u32, a0: ptr<function, Acc>, a1: ptr<function, Acc>, r0: Win, r1: Win, wi: u32) {
    if (kx < K) {
        let wa = wp[wi + 2u * kx];
        let wb = wp[wi + 2u * kx + 1u];
        fma8(a0, tap(r0, kx), wa, wb);
        fma8(a1, tap(r1, kx), wa, wb);
    }
}

fn direct(oy0: u32, ox0: u32, c: Ctx) {
    var a0: Acc;
    var a1: Acc;
    let x0 = i32(ox0 * S) - i32(c.pad);
    let hw = c.h * c.w;
    var plane = c.in_base;
    var wi = c.wbase;
    for (var ci = 0u; ci < c.cin; ci++) {
        for (var ky = 0u; ky < K; ky++) {
            let iy0 = i32(oy0 * S + ky) - i32(c.pad);
            let r0 = load_win(plane, iy0, x0, c.h, c.w);
            let r1 = load_win(plane, iy0 + i32(S), x0, c.h, c.w);
            dtap(0u, &a0, &a1, r0, r1, wi);
            dtap(1u, &a0, &a1, r0, r1, wi);
            dtap(2u, &a0, &a1, r0, r1, wi);
            dtap(3u, &a0, &a1, r0, r1, wi);
            dtap(4u, &a0, &a1, r0, r1, wi);
            wi += 2u * K;
        }
        plane += hw;
    }
    store_acc(a0, oy0, ox0, 1u, c);
    store_acc(a1, oy0 + 1u, ox0, 1u, c);
}

// ---- transposed form ----

// Output quads: q{a}{c} holds row parity a, column parity c.
struct Quads {
    q00: Acc,
    q01: Acc,
    q10: Acc,
    q11: Acc,
}

// Tap (ky, kx) for output row parity a: column parity c = (kx + PT) % 2 reads
// the input column offset dx = (c + PT - kx) / 2 (-1, 0 or 1).
fn ttap(kx: u32, a: u32, q: ptr<function, Quads>, r: Win, wi: u32) {
    if (kx < K) {
        let c = (kx + PT) % 2u;
        let dx = (i32(c + PT) - i32(kx)) / 2;
        let t = tap(r, u32(1 + dx));
        let wa = wp[wi + 2u * kx];
        let wb = wp[wi + 2u * kx + 1u];
        if (a == 0u && c == 0u) {
            var v = (*q).q00; fma8(&v, t, wa, wb); (*q).q00 = v;
        } else if (a == 0u) {
            var v = (*q).q01; fma8(&v, t, wa, wb); (*q).q01 = v;
        } else if (c == 0u) {
            var v = (*q).q10; fma8(&v, t, wa, wb); (*q).q10 = v;
        } else {
            var v = (*q).q11; fma8(&v, t, wa, wb); (*q).q11 = v;
        }
    }
}

// Kernel row ky feeds output row parity a = (ky + PT) % 2 from input row
// m + dy, dy = (a + PT - ky) / 2.
fn trow(ky: u32, q: ptr<function, Quads>, plane: u32, m: u32, x0: i32, c: Ctx, wi: u32) {
    if (ky < K) {
        let a = (ky + PT) % 2u;
        let dy = (i32(a + PT) - i32(ky)) / 2;
        let r = load_win(plane, i32(m) + dy, x0, c.h, c.w);
        let wk = wi + 2u * K * ky;
        ttap(0u, a, q, r, wk);
        ttap(1u, a, q, r, wk);
        ttap(2u, a, q, r, wk);
        ttap(3u, a, q, r, wk);
        ttap(4u, a, q, r, wk);
    }
}

fn transposed(m: u32, n0: u32, c: Ctx) {
    var q: Quads;
    let x0 = i32(n0) - 1;
    let hw = c.h * c.w;
    var plane = c.in_base;
    var wi = c.wbase;
    for (var ci = 0u; ci < c.cin; ci++) {
        trow(0u, &q, plane, m, x0, c, wi);
        trow(1u, &q, plane, m, x0, c, wi);
        trow(2u, &q, plane, m, x0, c, wi);
        trow(3u, &q, plane, m, x0, c, wi);
        trow(4u, &q, plane, m, x0, c, wi);
        plane += hw;
        wi += 2u * KK;
    }
    store_acc(q.q00, 2u * m, 2u * n0, 2u, c);
    store_acc(q.q01, 2u * m, 2u * n0 + 1u, 2u, c);
    store_acc(q.q10, 2u * m + 1u, 2u * n0, 2u, c);
    store_acc(q.q11, 2u * m + 1u, 2u * n0 + 1u, 2u, c);
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let batch = p.batch;
    let cin = p.cin;
    let h = p.h;
    let w = p.w;
    let in_off = p.in_off;
    let in_bs = p.in_bs;
    let cout = p.cout;
    let oh = p.oh;
    let ow = p.ow;
    let out_off = p.out_off;
    let out_bs = p.out_bs;
    let pad = p.pad;
    let bias_off = p.bias_off;
    let flags = p.flags;
    // invocations: (channel block, batch item, row block, column block)
    let nyb = (oh + 1u) / 2u;
    var nxb = (ow + 7u) / 8u;
    if (TRANSPOSED) {
        nxb = ((ow + 1u) / 2u + 7u) / 8u;
    }
    let ncb = (cout + 7u) / 8u;
    let n = ncb * batch * nyb * nxb;
    let live = linear_id(gid, nwg) < n;
    let id = clamped_id(gid, nwg, n);
    let xb = id % nxb;
    let yb = (id / nxb) % nyb;
    let b = (id / (nxb * nyb)) % batch;
    let cb = id / (nxb * nyb * batch);
    let c = Ctx(h, w, cin, in_off + b * in_bs, cout, oh, ow, out_off + b * out_bs, pad, bias_off, flags,
        cb * 8u, cb * cin * KK * 2u, live);
    if (TRANSPOSED) {
        transposed(yb, xb * 8u, c);
    } else {
        direct(yb * 2u, xb * 8u, c);
    }
}
