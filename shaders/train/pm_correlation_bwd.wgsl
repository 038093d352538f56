// Group-wise correlation and view aggregation, training backward for one
// source view v (SPEC 3.3 d2, d4; src/nn/patchmatch_train.rs). Forward:
//   Sim_v[g, d] = mean_{c in group g} Wf_v[c, d] Fr[c],
//   Agg[g, d] = sum_v VW_v Sim_v[g, d] / S,  S = 1e-5 + VW_0 + VW_1 + ... (in order).
// From dAgg [G, NH, HW]:
//   dWf_v[c, d] = dAgg[g(c), d] (VW_v / S) Fr[c] / CG,
//   dFr[c]     (+)= (VW_v / S) / CG * sum_d dAgg[g(c), d] Wf_v[c, d]   (views in order),
//   dVW_v       = sum_{g, d} dAgg[g, d] (Sim_v[g, d] - Agg[g, d]) / S  (when want_vw).
// Planar layouts of one item; one invocation per pixel, sums in index order.

struct P {
    hw: u32,
    nh: u32,
    c: u32,
    g: u32,
    nv: u32,
    view: u32,
    first: u32,
    want_vw: u32,
}

// dagg: [G, NH, HW]
// agg: [G, NH, HW]
// vw: [V, HW]
// wf: [C, NH, HW]
// fr: [C, HW]
// dwf: [C, NH, HW]
// dfr: [C, HW]
// dvw: [V, HW]
//#bindings uniform p: P; read dagg, agg, vw, wf, fr; read_write dwf, dfr, dvw

//#entry px < hw
    var s = 1e-5;
    for (var v = 0u; v < nv; v++) {
        s += vw[v * hw + px];
    }
    let cg = c / g;
    let a = vw[view * hw + px] / s;
    let k = a / f32(cg);
    for (var ch = 0u; ch < c; ch++) {
        let gi = ch / cg;
        let f = fr[ch * hw + px];
        var acc = 0.0;
        for (var d = 0u; d < nh; d++) {
            let gd = dagg[(gi * nh + d) * hw + px];
            let i = (ch * nh + d) * hw + px;
            acc += gd * wf[i];
            if (live) {
                dwf[i] = gd * a * f / f32(cg);
            }
        }
        let o = ch * hw + px;
        let total = select(dfr[o] + acc * k, acc * k, first != 0u);
        if (live) {
            dfr[o] = total;
        }
    }
    // the view weight's gradient only where it is wanted (stage 3's first
    // iteration): want_vw is the same for every invocation, so no lane diverges
    if (want_vw != 0u) {
        var gv = 0.0;
        for (var gi = 0u; gi < g; gi++) {
            for (var d = 0u; d < nh; d++) {
                var sim = 0.0;
                for (var j = 0u; j < cg; j++) {
                    let ch = gi * cg + j;
                    sim += wf[(ch * nh + d) * hw + px] * fr[ch * hw + px];
                }
                let o = (gi * nh + d) * hw + px;
                gv += dagg[o] * (sim / f32(cg) - agg[o]);
            }
        }
        if (live) {
            dvw[view * hw + px] = gv / s;
        }
    }
}
