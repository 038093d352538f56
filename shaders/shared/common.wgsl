// ---- common prelude, prepended to every kernel after its constants ----

// Linear invocation index of a 1-D kernel whose workgroups may fold into y.
fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

// Kernels do not `return` early for the invocations past their last item:
// lavapipe runs everything after a divergent return (and everything inside a
// loop) under an execution mask, and then loads even uniform-buffer values
// lane by lane: the similarity MLP ran 3x slower so. Instead the index is
// clamped to the last item, the work is done, and only the stores are guarded
// by `linear_id(..) < n`. For the same reason the MLPs run outside loops
// (mlp_eval).
fn clamped_id(gid: vec3<u32>, nwg: vec3<u32>, n: u32) -> u32 {
    return min(linear_id(gid, nwg), n - 1u);
}

// a / b for a divisor known only at run time (a < 2^28, a / b < 2^20): an f32
// division, off by at most one, then one correction step. lavapipe has no
// vector integer division and divides lane by lane: the resize kernel's index
// decoding (two divisions) ran 1.4-1.5x slower with u32 division than with
// baked divisors.
fn div_rt(a: u32, b: u32) -> u32 {
    let q = u32(f32(a) / f32(b));
    let r = i32(a - q * b);
    return select(select(q, q + 1u, r >= i32(b)), q - 1u, r < 0);
}

// A run-time value as the kernel reads it: `v`, in a form the driver cannot
// trace back to the uniform buffer alone (num_workgroups is never 0).
// lavapipe (Mesa 22.3) inlines uniform values that steer loops and branches
// and compiles a new shader variant whenever they change, at each dispatch:
// with run-time channel counts that made every convolution layer a compile
// (3 s per demo view with the shader cache off, against 0.4 s).
fn opaque(v: u32, nwg: vec3<u32>) -> u32 {
    return select(v, 0u, nwg.x == 0u);
}

// The same for a float run-time value (a loss weight, a threshold).
fn opaque_f32(v: f32, nwg: vec3<u32>) -> f32 {
    return select(v, 0.0, nwg.x == 0u);
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// tanh that stays finite for large |x| (exp(2x) overflows in the naive form).
fn tanh_stable(x: f32) -> f32 {
    let e = exp(-2.0 * abs(x));
    return sign(x) * (1.0 - e) / (1.0 + e);
}

// Four bilinear taps into a plane of `w` x `h` texels: flat indices y*w+x and weights.
struct Taps {
    idx: vec4<u32>,
    wt: vec4<f32>,
}

// Taps outside the plane get weight 0 (zero padding; after border clamping only
// a zero-weight tap can fall outside).
fn bilinear_taps(u: f32, v: f32, w: u32, h: u32) -> Taps {
    let x0 = floor(u);
    let y0 = floor(v);
    let fx = u - x0;
    let fy = v - y0;
    let ix = vec4<i32>(i32(x0), i32(x0) + 1, i32(x0), i32(x0) + 1);
    let iy = vec4<i32>(i32(y0), i32(y0), i32(y0) + 1, i32(y0) + 1);
    let inside = (ix >= vec4<i32>(0)) & (ix < vec4<i32>(i32(w))) & (iy >= vec4<i32>(0)) & (iy < vec4<i32>(i32(h)));
    let wt = select(vec4<f32>(0.0), vec4<f32>((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy), inside);
    let cx = clamp(ix, vec4<i32>(0), vec4<i32>(i32(w) - 1));
    let cy = clamp(iy, vec4<i32>(0), vec4<i32>(i32(h) - 1));
    return Taps(vec4<u32>(cy) * w + vec4<u32>(cx), wt);
}

// Sampling variant A (SPEC 0.1): warping, align_corners=True, zero padding.
// Reproduces torch's normalise / un-normalise round trip in f32.
fn taps_variant_a(px: f32, py: f32, w: u32, h: u32) -> Taps {
    let xn = px / ((f32(w) - 1.0) / 2.0) - 1.0;
    let yn = py / ((f32(h) - 1.0) / 2.0) - 1.0;
    // torch's CPU grid sampler un-normalises as (c + 1) * ((size - 1) / 2)
    let u = (xn + 1.0) * ((f32(w) - 1.0) / 2.0);
    let v = (yn + 1.0) * ((f32(h) - 1.0) / 2.0);
    return bilinear_taps(u, v, w, h);
}

// Sampling variant B (SPEC 0.1): align_corners=False with the (W-1) normalisation,
// border padding (coordinates clamped to the image).
fn taps_variant_b(px: f32, py: f32, w: u32, h: u32) -> Taps {
    let xn = px / ((f32(w) - 1.0) / 2.0) - 1.0;
    let yn = py / ((f32(h) - 1.0) / 2.0) - 1.0;
    // torch's CPU grid sampler un-normalises as (c + 1) * (size / 2) - 0.5
    let u = clamp((xn + 1.0) * (f32(w) / 2.0) - 0.5, 0.0, f32(w) - 1.0);
    let v = clamp((yn + 1.0) * (f32(h) / 2.0) - 0.5, 0.0, f32(h) - 1.0);
    return bilinear_taps(u, v, w, h);
}

// The 3x3 neighbourhood (row offset, column offset) in PatchmatchNet's order.
fn grid9(k: u32) -> vec2<f32> {
    return vec2<f32>(f32(k / 3u) - 1.0, f32(k % 3u) - 1.0);
}

// The 8 propagation neighbours (3x3 without the centre), (row, column).
fn ring8(k: u32) -> vec2<f32> {
    let j = select(k, k + 1u, k >= 4u);
    return grid9(j);
}
// Parameters of one PatchMatch stage of one reference view.
struct PmParams {
    depth: vec4<f32>, // (1/dmax, 1/dmin, dmin, dmax)
    misc: vec4<f32>,  // (perturbation step in inverse depth, fixed jitter in [0,1) or -1 for random, -, -)
    seed: vec4<u32>,  // (random seed, window x, window y, whole view's width or 0), at this stage's scale
}

// Packed folded MLP "G -> 16 -> 8 -> 1" (1x1x1 Conv3d + BN + ReLU twice, then a
// biased 8 -> 1 conv): [W0 16xG][b0 16][W1 8x16][b1 8][w2 8][b2].
fn mlp_offsets(g: u32) -> vec4<u32> {
    let b0 = 16u * g;
    let w1 = b0 + 16u;
    let b1 = w1 + 128u;
    let w2 = b1 + 8u;
    return vec4<u32>(b0, w1, b1, w2);
}

// Normalised inverse depth in [0, 1] (0 = far end).
fn norm_inv_depth(d: f32, p: PmParams) -> f32 {
    return (1.0 / d - p.depth.x) / (p.depth.y - p.depth.x);
}

// PCG-style integer hash for seeded, reproducible jitter.
fn hash_u32(v: u32) -> u32 {
    var s = v * 747796405u + 2891336453u;
    let w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

fn uniform01(seed: u32, pixel: u32, k: u32) -> f32 {
    let h = hash_u32(hash_u32(hash_u32(seed) ^ pixel) ^ (k * 0x9e3779b9u));
    return f32(h >> 8u) / 16777216.0;
}
// ---- end of prelude ----
