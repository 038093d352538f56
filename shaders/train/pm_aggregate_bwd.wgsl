//#import shared/sample_b
// Adaptive spatial cost aggregation, training backward (SPEC 3.3 c, d6;
// src/nn/patchmatch_train.rs). Forward, per hypothesis d and pixel px:
//   sn_k = sample_B(cost_d, X_k), DW_k = sigmoid(4 - 2 clamp(|xn_k - x_d| / sigma, 0, 4))
//   (the depth weights: constants, the original detaches them),
//   Z = sum_k DW_k FW_k,  score_d = sum_k DW_k FW_k sn_k / Z.
// From dscore [NH, HW]:
//   dsn[d, k]  = dscore_d DW_k FW_k / Z          -> [NH, 9, HW], scattered onto
//                the cost by tap_gather;
//   dFW[k]     = sum_d dscore_d DW_k (sn_k - score_d) / Z;
//   dO[2k], dO[2k+1] = sum_d dsn[d, k] dsn_k/dX, dsn_k/dY (the offsets' gradient).
// DW and sn are recomputed exactly as pm_score computes them. One invocation
// per pixel; sums over d in index order.

struct P {
    w: u32,
    h: u32,
    nh: u32,
    ed: u32,
    inv_dmax: f32,
    inv_dmin: f32,
    sigma: f32,
    pad: u32,
}

// hyp: [NH, HW]
// cost: [NH, HW]
// fw: [9, HW]
// offsets: [18, HW]
// dscore: [NH, HW]
// dsn: [NH, 9, HW]
// dfw: [9, HW]
// doff: [18, HW]
//#bindings uniform p: P; read hyp, cost, fw, offsets, dscore; read_write dsn, dfw, doff

fn norm_inv(d: f32, inv_dmax: f32, inv_dmin: f32) -> f32 {
    return (1.0 / d - inv_dmax) / (inv_dmin - inv_dmax);
}

//#entry
    let hw = w * h;
    let live = linear_id(gid, nwg) < hw;
    let px = clamped_id(gid, nwg, hw);
    var sb: array<SampleB, 9>;
    var wf: array<f32, 9>;
    var gfw: array<f32, 9>;
    var gx: array<f32, 9>;
    var gy: array<f32, 9>;
    for (var k = 0u; k < 9u; k++) {
        let pos = eval_position(offsets[2u * k * hw + px], offsets[(2u * k + 1u) * hw + px], px, k, w, ed);
        sb[k] = sample_b(pos.x, pos.y, w, h);
        wf[k] = fw[k * hw + px];
        gfw[k] = 0.0;
        gx[k] = 0.0;
        gy[k] = 0.0;
    }
    for (var d = 0u; d < nh; d++) {
        let plane = d * hw;
        let xd = norm_inv(hyp[plane + px], inv_dmax, inv_dmin);
        var dw: array<f32, 9>;
        var sn: array<f32, 9>;
        var z = 0.0;
        var ssum = 0.0;
        for (var k = 0u; k < 9u; k++) {
            let t = sb[k].t;
            var xn = 0.0;
            var s = 0.0;
            for (var q = 0u; q < 4u; q++) {
                xn += t.wt[q] * norm_inv(hyp[plane + t.idx[q]], inv_dmax, inv_dmin);
                s += t.wt[q] * cost[plane + t.idx[q]];
            }
            let r = clamp(abs(xn - xd) / sigma, 0.0, 4.0);
            dw[k] = sigmoid(4.0 - 2.0 * r);
            sn[k] = s;
            let wk = dw[k] * wf[k];
            z += wk;
            ssum += wk * s;
        }
        let score = ssum / z;
        let g = dscore[plane + px];
        for (var k = 0u; k < 9u; k++) {
            let b = sb[k];
            let ds = g * (dw[k] * wf[k] / z);
            if (live) {
                dsn[(d * 9u + k) * hw + px] = ds;
            }
            gfw[k] += g * dw[k] * (sn[k] - score) / z;
            let c00 = cost[plane + b.t.idx[0]];
            let c01 = cost[plane + b.t.idx[1]];
            let c10 = cost[plane + b.t.idx[2]];
            let c11 = cost[plane + b.t.idx[3]];
            let du = (1.0 - b.fy) * (c01 - c00) + b.fy * (c11 - c10);
            let dv = (1.0 - b.fx) * (c10 - c00) + b.fx * (c11 - c01);
            gx[k] += ds * du * b.gx;
            gy[k] += ds * dv * b.gy;
        }
    }
    for (var k = 0u; k < 9u; k++) {
        if (live) {
            dfw[k * hw + px] = gfw[k];
            doff[2u * k * hw + px] = gx[k];
            doff[(2u * k + 1u) * hw + px] = gy[k];
        }
    }
}
