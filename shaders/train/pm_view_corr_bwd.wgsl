// One source view's group-wise correlation Sim_v, the pixel-wise net's input at
// stage 3's first iteration, training backward (SPEC 3.3 d2-d3;
// src/nn/patchmatch_train.rs). Forward: Sim_v[g, d] = mean_{c in group g}
// Wf_v[c, d] Fr[c]. From dSim [G, NH, HW], both gradients added to what the
// view aggregation's backward wrote:
//   dWf_v[c, d] += dSim[g(c), d] Fr[c] / CG,
//   dFr[c]      += (sum_d dSim[g(c), d] Wf_v[c, d]) / CG.
// Planar layouts of one item; one invocation per pixel, sums in index order.

struct P {
    hw: u32,
    nh: u32,
    c: u32,
    g: u32,
}

// dsim: [G, NH, HW]
// wf: [C, NH, HW]
// fr: [C, HW]
// dwf: [C, NH, HW]
// dfr: [C, HW]
//#bindings uniform p: P; read dsim, wf, fr; read_write dwf, dfr

//#entry px < hw
    let cg = c / g;
    let k = f32(cg);
    for (var ch = 0u; ch < c; ch++) {
        let f = fr[ch * hw + px];
        var acc = 0.0;
        for (var d = 0u; d < nh; d++) {
            let gd = dsim[((ch / cg) * nh + d) * hw + px];
            let i = (ch * nh + d) * hw + px;
            acc += gd * wf[i];
            let v = dwf[i] + gd * f / k;
            if (live) {
                dwf[i] = v;
            }
        }
        let o = ch * hw + px;
        let total = dfr[o] + acc / k;
        if (live) {
            dfr[o] = total;
        }
    }
}
