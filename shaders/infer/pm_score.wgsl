//#import shared/eval_taps
// Adaptive spatial aggregation, softmax and depth regression (SPEC 3.3 c, d6-d8).
// For every hypothesis plane d: depth weights from the normalised inverse depth
// sampled at the 9 evaluation positions (variant B), times the feature weights,
// normalised; the cost sampled at the same positions is averaged with them.

// hyp: [NH, H, W]
// cost: [NH, H, W]
// fw: [9, H, W]
// eval_offsets: [18, H, W]
// prob: [NH, H, W]
// depth: [H, W]
//#bindings uniform prm: PmParams; read hyp, cost, fw, eval_offsets; read_write prob, depth


//#entry p < HW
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
