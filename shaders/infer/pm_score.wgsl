//#import shared/eval_taps
// Adaptive spatial aggregation, softmax and depth regression (SPEC 3.3 c, d6-d8).
// For every hypothesis plane d: depth weights from the normalised inverse depth
// sampled at the 9 evaluation positions (variant B), times the feature weights,
// normalised; the cost sampled at the same positions is averaged with them.

@group(0) @binding(0) var<uniform> prm: PmParams;
@group(0) @binding(1) var<storage, read> hyp: array<f32>;          // [NH, H, W]
@group(0) @binding(2) var<storage, read> cost: array<f32>;         // [NH, H, W]
@group(0) @binding(3) var<storage, read> fw: array<f32>;           // [9, H, W]
@group(0) @binding(4) var<storage, read> eval_offsets: array<f32>; // [18, H, W]
@group(0) @binding(5) var<storage, read_write> prob: array<f32>;   // [NH, H, W]
@group(0) @binding(6) var<storage, read_write> depth: array<f32>;  // [H, W]


@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let live = linear_id(gid, nwg) < HW;
    let p = clamped_id(gid, nwg, HW);
    var taps: array<Taps, 9>;
    var wf: array<f32, 9>;
    for (var k = 0u; k < 9u; k++) {
        taps[k] = eval_taps(p, k);
        wf[k] = fw[k * HW + p];
    }
    var score: array<f32, NH>;
    var smax = -3.0e38;
    for (var d = 0u; d < NH; d++) {
        let plane = d * HW;
        let xd = norm_inv_depth(hyp[plane + p], prm);
        var wsum = 0.0;
        var ssum = 0.0;
        for (var k = 0u; k < 9u; k++) {
            let t = taps[k];
            var xn = 0.0;
            var sn = 0.0;
            for (var q = 0u; q < 4u; q++) {
                xn += t.wt[q] * norm_inv_depth(hyp[plane + t.idx[q]], prm);
                sn += t.wt[q] * cost[plane + t.idx[q]];
            }
            let r = clamp(abs(xn - xd) / SIGMA, 0.0, 4.0);
            let w = sigmoid(4.0 - 2.0 * r) * wf[k];
            wsum += w;
            ssum += w * sn;
        }
        score[d] = ssum / wsum;
        smax = max(smax, score[d]);
    }
    var esum = 0.0;
    for (var d = 0u; d < NH; d++) {
        score[d] = exp(score[d] - smax);
        esum += score[d];
    }
    var expect = 0.0;
    for (var d = 0u; d < NH; d++) {
        let pr = score[d] / esum;
        if (live) {
            prob[d * HW + p] = pr;
        }
        if (INVERSE) {
            expect += f32(d) * pr;
        } else {
            expect += pr * hyp[d * HW + p];
        }
    }
    var result = expect;
    if (INVERSE) {
        let a = 1.0 / hyp[p];
        let b = 1.0 / hyp[(NH - 1u) * HW + p];
        result = 1.0 / (a + expect / f32(NH - 1u) * (b - a));
    }
    if (live) {
        depth[p] = result;
    }
}
