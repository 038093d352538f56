// Feature weights FW [9, H, W] (SPEC 3.2.5): sample the reference feature at the
// 9 evaluation positions (variant B), group-correlate with the centre feature,
// then sigmoid(MLP). Features are channel-interleaved [H, W, C].

@group(0) @binding(0) var<storage, read> feat: array<f32>;         // [H, W, C]
@group(0) @binding(1) var<storage, read> eval_offsets: array<f32>; // [18, H, W]
@group(0) @binding(2) var<storage, read> mlpw: array<f32>;
@group(0) @binding(3) var<storage, read_write> fw_out: array<f32>; // [9, H, W]

const HW: u32 = H * W;
const CG: u32 = C / G;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let p = linear_id(gid, nwg);
    if (p >= HW) {
        return;
    }
    let x = f32(p % W);
    let y = f32(p / W);
    var centre: array<f32, C>;
    for (var c = 0u; c < C; c++) {
        centre[c] = feat[p * C + c];
    }
    for (var k = 0u; k < 9u; k++) {
        let base = grid9(k) * f32(ED);
        let t = taps_variant_b(x + base.y + eval_offsets[(2u * k) * HW + p], y + base.x + eval_offsets[(2u * k + 1u) * HW + p], W, H);
        var corr: array<f32, G>;
        for (var g = 0u; g < G; g++) {
            var acc = 0.0;
            for (var j = 0u; j < CG; j++) {
                let c = g * CG + j;
                let s = t.wt[0] * feat[t.idx[0] * C + c] + t.wt[1] * feat[t.idx[1] * C + c]
                      + t.wt[2] * feat[t.idx[2] * C + c] + t.wt[3] * feat[t.idx[3] * C + c];
                acc += s * centre[c];
            }
            corr[g] = acc / f32(CG);
        }
        fw_out[k * HW + p] = sigmoid(mlp_eval(corr));
    }
}
