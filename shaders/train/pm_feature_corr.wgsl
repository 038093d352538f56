//#import shared/sample_b
// Feature weights' input, training forward (SPEC 3.2.5; src/train/stage_train.rs):
// the (detached) reference features fr [C, HW] sampled (variant B) at the 9
// evaluation positions against the centre feature,
//   corr[g, k, px] = sum_{c in group g} S_k[c] fr[c, px] / CG
// (channels in index order, each term divided by CG, as feature_corr_t).
// fr, offsets and corr start at element offsets (an item of a batch). One
// invocation per pixel.

struct P {
    w: u32, h: u32,
    c: u32, g: u32,
    ed: u32,
    fr_off: u32, off_off: u32, out_off: u32,
}

// fr: [C, HW] at fr_off
// offsets: [18, HW] at off_off
// corr: [G, 9, HW] at out_off
//#bindings uniform p: P; read fr, offsets; read_write corr

//#entry px < w * h
    let hw = w * h;
    let cg = c / g;
    for (var k = 0u; k < 9u; k++) {
        let o = off_off + 2u * k * hw + px;
        let pos = eval_position(offsets[o], offsets[o + hw], px, k, w, ed);
        let t = sample_b(pos.x, pos.y, w, h).t;
        for (var gi = 0u; gi < g; gi++) {
            var acc = 0.0;
            for (var ch = gi * cg; ch < (gi + 1u) * cg; ch++) {
                let plane = fr_off + ch * hw;
                var s = 0.0;
                for (var q = 0u; q < 4u; q++) {
                    s += t.wt[q] * fr[plane + t.idx[q]];
                }
                acc += s * fr[plane + px] / f32(cg);
            }
            if (live) {
                corr[out_off + (gi * 9u + k) * hw + px] = acc;
            }
        }
    }
}
