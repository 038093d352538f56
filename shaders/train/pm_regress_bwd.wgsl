// PatchMatch depth regression, training backward (SPEC 3.3 d7-d8;
// src/nn/patchmatch_train.rs). From the probabilities P [B, NH, HW] the
// forward wrote, the hypotheses Dh [B, NH, HW] and the upstream gradient of
// the regressed depth gD [B, HW]:
//   expectation  D = sum_d P_d Dh_d:
//     dscore_d = gD P_d (Dh_d - D), dDh_d = gD P_d;
//   inverse (stage 1)  D = 1 / (a + t (b - a)), t = sum_d d P_d / (NH - 1),
//   a = 1/Dh_0, b = 1/Dh_{NH-1}, gu = -gD D^2:
//     dscore_d = gu (b - a) / (NH - 1) P_d (d - sum_e e P_e),
//     dDh_0 = -gu (1 - t) a^2, dDh_{NH-1} = -gu t b^2, others 0.
// The softmax backward is folded in (dscore = P (dP - sum P dP)). One
// invocation per pixel; sums run over the hypotheses in index order.

struct P {
    n: u32, // B * HW
    hw: u32,
    nh: u32,
    inverse: u32,
}

//#bindings uniform p: P; read prob, hyp, ddepth; read_write dscore, dhyp

//#entry
    let inv = inverse != 0u;
    let live = linear_id(gid, nwg) < n;
    let id = clamped_id(gid, nwg, n);
    let base = (id / hw) * nh * hw + id % hw;
    let g = ddepth[id];
    var e = 0.0;
    for (var d = 0u; d < nh; d++) {
        let pr = prob[base + d * hw];
        e += select(pr * hyp[base + d * hw], f32(d) * pr, inv);
    }
    let last = base + (nh - 1u) * hw;
    let a = 1.0 / hyp[base];
    let b = 1.0 / hyp[last];
    let t = e / f32(nh - 1u);
    let dep = 1.0 / (a + t * (b - a));
    let gu = -g * dep * dep;
    let gidx = gu * (b - a) / f32(nh - 1u);
    for (var d = 0u; d < nh; d++) {
        let i = base + d * hw;
        let pr = prob[i];
        let ds = select(g * pr * (hyp[i] - e), gidx * pr * (f32(d) - e), inv);
        let dh = select(g * pr, 0.0, inv);
        if (live) {
            dscore[i] = ds;
            dhyp[i] = dh;
        }
    }
    if (live && inv) {
        dhyp[base] = -gu * (1.0 - t) * a * a;
        dhyp[last] = -gu * t * b * b;
    }
}
