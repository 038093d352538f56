// ---- folded per-pixel MLP G -> 16 -> 8 -> 1 over the binding `mlpw` ----
// Weights as vec4 (see Mlp::packed): W0 transposed [G][16] (4 vec4 per group),
// b0 (4), W1 transposed [16][8] (2 vec4 per input), b1 (2), w2 (2), b2 (x of 1).
// A kernel may accumulate the hidden layer one group at a time (mlp_start,
// mlp_add, mlp_finish; pm_similarity, whose group loop lavapipe unrolls, ran
// 1.25x slower through mlp_eval), or call mlp_eval on a group vector when
// the MLP would otherwise sit inside a loop.

struct Hidden16 {
    a: vec4<f32>,
    b: vec4<f32>,
    c: vec4<f32>,
    d: vec4<f32>,
}

const MLP_B0: u32 = 4u * G;
const MLP_W1: u32 = MLP_B0 + 4u;
const MLP_B1: u32 = MLP_W1 + 32u;
const MLP_W2: u32 = MLP_B1 + 2u;
const MLP_B2: u32 = MLP_W2 + 2u;

fn mlp_start() -> Hidden16 {
    return Hidden16(mlpw[MLP_B0], mlpw[MLP_B0 + 1u], mlpw[MLP_B0 + 2u], mlpw[MLP_B0 + 3u]);
}

// Adds group g's input value x to the first layer.
fn mlp_add(h: Hidden16, g: u32, x: f32) -> Hidden16 {
    let o = 4u * g;
    return Hidden16(fma(mlpw[o], vec4<f32>(x), h.a), fma(mlpw[o + 1u], vec4<f32>(x), h.b),
                    fma(mlpw[o + 2u], vec4<f32>(x), h.c), fma(mlpw[o + 3u], vec4<f32>(x), h.d));
}

fn mlp_col(acc: array<vec4<f32>, 2>, j: u32, x: f32) -> array<vec4<f32>, 2> {
    let o = MLP_W1 + 2u * j;
    return array<vec4<f32>, 2>(fma(mlpw[o], vec4<f32>(x), acc[0]), fma(mlpw[o + 1u], vec4<f32>(x), acc[1]));
}

// Second and third layers (no final activation).
fn mlp_finish(h: Hidden16) -> f32 {
    let a = max(h.a, vec4<f32>(0.0));
    let b = max(h.b, vec4<f32>(0.0));
    let c = max(h.c, vec4<f32>(0.0));
    let d = max(h.d, vec4<f32>(0.0));
    var o = array<vec4<f32>, 2>(mlpw[MLP_B1], mlpw[MLP_B1 + 1u]);
    o = mlp_col(o, 0u, a.x); o = mlp_col(o, 1u, a.y); o = mlp_col(o, 2u, a.z); o = mlp_col(o, 3u, a.w);
    o = mlp_col(o, 4u, b.x); o = mlp_col(o, 5u, b.y); o = mlp_col(o, 6u, b.z); o = mlp_col(o, 7u, b.w);
    o = mlp_col(o, 8u, c.x); o = mlp_col(o, 9u, c.y); o = mlp_col(o, 10u, c.z); o = mlp_col(o, 11u, c.w);
    o = mlp_col(o, 12u, d.x); o = mlp_col(o, 13u, d.y); o = mlp_col(o, 14u, d.z); o = mlp_col(o, 15u, d.w);
    return dot(mlpw[MLP_W2], max(o[0], vec4<f32>(0.0))) + dot(mlpw[MLP_W2 + 1u], max(o[1], vec4<f32>(0.0))) + mlpw[MLP_B2].x;
}

// The whole MLP on a group vector x (entries from G on are ignored) as
// straight-line code. Called outside loops, its uniform-buffer loads stay
// scalar on lavapipe; inside a loop they would be loaded lane by lane.
fn mlp_eval(x: array<f32, 8>) -> f32 {
    var h = mlp_start();
    h = mlp_add(h, 0u, x[0]);
    h = mlp_add(h, 1u, x[1]);
    h = mlp_add(h, 2u, x[2]);
    h = mlp_add(h, 3u, x[3]);
    if (G > 4u) {
        h = mlp_add(h, 4u, x[4]);
        h = mlp_add(h, 5u, x[5]);
        h = mlp_add(h, 6u, x[6]);
        h = mlp_add(h, 7u, x[7]);
    }
    return mlp_finish(h);
}
