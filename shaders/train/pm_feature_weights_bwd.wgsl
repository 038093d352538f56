//#import shared/sample_b
// Feature weights, training backward of the sampling (SPEC 3.2.5;
// src/nn/patchmatch_train.rs). Forward: S_k = sample_B(Fr, X_k) at the 9
// evaluation positions, corr[g, k] = mean_{c in group g} S_k[c] Fr[c]; the
// original feeds the *detached* reference features here, so only the
// positions (the evaluation offsets) receive a gradient:
//   dO[2k], dO[2k+1] (+)= sum_c dcorr[g(c), k] Fr[c] / CG * d S_k[c] / d(X, Y).
// dcorr [G, 9, HW] is the gradient at the MLP's input. One invocation per
// pixel; channels in index order. accumulate adds to doff (the spatial
// aggregation's share of the same offsets).

struct P {
    w: u32, h: u32,
    c: u32, g: u32, // channels, groups
    ed: u32,        // evaluation dilation
    accumulate: u32,
    pad0: u32, pad1: u32,
}

// fr: [C, HW]
// offsets: [18, HW]
// dcorr: [G, 9, HW]
// doff: [18, HW]
//#bindings uniform p: P; read fr, offsets, dcorr; read_write doff

//#entry px < w * h
    let hw = w * h;
    let cg = c / g;
    for (var k = 0u; k < 9u; k++) {
        let pos = eval_position(offsets[2u * k * hw + px], offsets[(2u * k + 1u) * hw + px], px, k, w, ed);
        let b = sample_b(pos.x, pos.y, w, h);
        let t = b.t;
        var acc = vec2<f32>(0.0);
        for (var ch = 0u; ch < c; ch++) {
            let plane = ch * hw;
            let ds = dcorr[((ch / cg) * 9u + k) * hw + px] * fr[plane + px] / f32(cg);
            let vals = vec4<f32>(fr[plane + t.idx[0]], fr[plane + t.idx[1]], fr[plane + t.idx[2]], fr[plane + t.idx[3]]);
            acc += ds * position_grad(b, vals);
        }
        let ox = 2u * k * hw + px;
        let oy = (2u * k + 1u) * hw + px;
        let gx = select(acc.x, doff[ox] + acc.x, accumulate != 0u);
        let gy = select(acc.y, doff[oy] + acc.y, accumulate != 0u);
        if (live) {
            doff[ox] = gx;
            doff[oy] = gy;
        }
    }
}
