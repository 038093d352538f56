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

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let p = linear_id(gid, nwg);
    if (p >= HW) {
        return;
    }
    for (var k = 0u; k < 9u; k++) {
        let t = eval_taps(p, k);
        var h = mlp_start();
        for (var g = 0u; g < G; g++) {
            var acc = 0.0;
            for (var j = 0u; j < CG4; j++) {
                let v = g * CG4 + j;
                acc += dot(sample_feat(t, v), feat[p * C4 + v]);
            }
            h = mlp_add(h, g, acc / f32(4u * CG4));
        }
        fw_out[k * HW + p] = sigmoid(mlp_finish(h));
    }
}
