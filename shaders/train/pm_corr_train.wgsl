// Group-wise correlation and view aggregation, training forward (SPEC 3.3
// d2, d4; src/train/stage_train.rs): one source view's warped features
// wf [C, NH, HW] (pm_warp_train) against the reference features fr [C, HW]:
//   Sim[g, d, px] = sum_{c in group g} wf[c, d, px] fr[c, px] / CG
// (channels in index order), then by mode:
//   0: out = Sim (the pixel-wise net's input);
//   1: out = VW_v Sim (the first view), 2: out += VW_v Sim;
//   3: out = (out + VW_v Sim) / (1e-5 + sum_v VW_v) (the last view; views in order).
// The twins are view_corr_t and aggregate_t. fr, vw and out start at
// element offsets (an item of a batch). One invocation per (g, d, px).

struct P {
    hw: u32, nh: u32,
    c: u32, g: u32,
    nv: u32, view: u32,
    mode: u32,
    fr_off: u32, vw_off: u32, out_off: u32,
    pad0: u32, pad1: u32,
}

// wf: [C, NH, HW]
// fr: [C, HW] at fr_off
// vw: [V, HW] at vw_off
// out: [G, NH, HW] at out_off
//#bindings uniform p: P; read wf, fr, vw; read_write out

//#entry id < g * nh * hw
    let cg = c / g;
    let gi = id / (nh * hw);
    let d = (id / hw) % nh;
    let px = id % hw;
    var sim = 0.0;
    for (var ch = gi * cg; ch < (gi + 1u) * cg; ch++) {
        sim += wf[(ch * nh + d) * hw + px] * fr[fr_off + ch * hw + px];
    }
    sim = sim / f32(cg);
    var v = sim;
    if (mode != 0u) {
        v = sim * vw[vw_off + view * hw + px];
        if (mode >= 2u) {
            v = out[out_off + id] + v;
        }
        if (mode == 3u) {
            var s = 1e-5;
            for (var u = 0u; u < nv; u++) {
                s += vw[vw_off + u * hw + px];
            }
            v = v / s;
        }
    }
    if (live) {
        out[out_off + id] = v;
    }
}
