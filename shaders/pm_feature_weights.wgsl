// Feature weights FW [9, H, W] (SPEC 3.2.5): sample the reference feature at the
// 9 evaluation positions (variant B), group-correlate with the centre feature,
// then sigmoid(MLP). Features are channel-interleaved [H, W, C] as vec4.

@group(0) @binding(0) var<storage, read> feat: array<vec4<f32>>;   // [H, W, C/4]
@group(0) @binding(1) var<storage, read> eval_offsets: array<f32>; // [18, H, W]
@group(0) @binding(2) var<uniform> mlpw: array<vec4<f32>, 4u * G + 45u>;
@group(0) @binding(3) var<storage, read_write> fw_out: array<f32>; // [9, H, W]

const HW: u32 = H * W;
const C4: u32 = C / 4u;
const CG4: u32 = C4 / G;

fn sample_feat(t: Taps, v: u32) -> vec4<f32> {
    return t.wt[0] * feat[t.idx[0] * C4 + v] + t.wt[1] * feat[t.idx[1] * C4 + v]
         + t.wt[2] * feat[t.idx[2] * C4 + v] + t.wt[3] * feat[t.idx[3] * C4 + v];
}

// Group correlations of the centre feature with the one sampled at evaluation
// position k (entries from G on unused).
fn correlations(p: u32, k: u32) -> array<f32, 8> {
    let t = eval_taps(p, k);
    var c = array<f32, 8>();
    for (var g = 0u; g < G; g++) {
        var acc = 0.0;
        for (var j = 0u; j < CG4; j++) {
            let v = g * CG4 + j;
            acc += dot(sample_feat(t, v), feat[p * C4 + v]);
        }
        c[g] = acc / f32(4u * CG4);
    }
    return c;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let live = linear_id(gid, nwg) < HW;
    let p = clamped_id(gid, nwg, HW);
    // the nine MLPs unrolled, outside any loop (see mlp_eval)
    let w0 = sigmoid(mlp_eval(correlations(p, 0u)));
    let w1 = sigmoid(mlp_eval(correlations(p, 1u)));
    let w2 = sigmoid(mlp_eval(correlations(p, 2u)));
    let w3 = sigmoid(mlp_eval(correlations(p, 3u)));
    let w4 = sigmoid(mlp_eval(correlations(p, 4u)));
    let w5 = sigmoid(mlp_eval(correlations(p, 5u)));
    let w6 = sigmoid(mlp_eval(correlations(p, 6u)));
    let w7 = sigmoid(mlp_eval(correlations(p, 7u)));
    let w8 = sigmoid(mlp_eval(correlations(p, 8u)));
    if (live) {
        fw_out[p] = w0;
        fw_out[HW + p] = w1;
        fw_out[2u * HW + p] = w2;
        fw_out[3u * HW + p] = w3;
        fw_out[4u * HW + p] = w4;
        fw_out[5u * HW + p] = w5;
        fw_out[6u * HW + p] = w6;
        fw_out[7u * HW + p] = w7;
        fw_out[8u * HW + p] = w8;
    }
}
