//#import shared/warp_train
// Homography warping of one source view, training forward (SPEC 3.3 d1;
// src/nn/patchmatch_train.rs): Wf[c, d, px] = bilinear_A(src[c], q(d, px)),
// planar src [C, HW] and Wf [C, NH, HW], stored for the backward. One
// invocation per (hypothesis, pixel); n = NH * HW.

// src: [C, HW]
// hyp: [NH, HW]
// wf: [C, NH, HW]
//#bindings uniform p: P; read src, hyp; read_write wf

//#entry id < n
    let hw = w * h;
    let px = id % hw;
    let t = warp_taps(p.rows, px, hyp[id], w, h);
    for (var ch = 0u; ch < c; ch++) {
        let plane = ch * hw;
        let v = t.wt[0] * src[plane + t.idx[0]] + t.wt[1] * src[plane + t.idx[1]]
              + t.wt[2] * src[plane + t.idx[2]] + t.wt[3] * src[plane + t.idx[3]];
        if (live) {
            wf[ch * nh * hw + id] = v;
        }
    }
}
