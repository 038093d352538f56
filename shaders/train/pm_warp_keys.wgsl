//#import shared/warp_train
//#import shared/tap_keys
// Warping backward, step 1 of 3 (src/nn/patchmatch_train.rs): the scatter of
// dWf onto the source texels, laid out for a deterministic gather. Entry
// e = 4 (d HW + px) + q is tap q of hypothesis d at pixel px: key[e] = its
// source texel (0xffffffff when its weight is 0: outside the image or an
// invalid projection), wt[e] = its bilinear weight. One invocation per
// (hypothesis, pixel), n = NH HW of them.

// hyp: [NH, HW]
//#bindings uniform p: P; read hyp; read_write key: array<u32>, wt

//#entry id < n
    let hw = w * h;
    let t = warp_taps(p.rows, id % hw, hyp[id], w, h);
    write_tap_entries(id, t, live);
}
