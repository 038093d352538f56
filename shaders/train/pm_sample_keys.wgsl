//#import shared/sample_b
//#import shared/tap_keys
// Spatial aggregation backward, the cost gradient's sort keys
// (src/nn/patchmatch_train.rs): entry e = 4 (k HW + px) + q is tap q of
// evaluation neighbour k at pixel px; key[e] = its texel (0xffffffff when its
// weight is 0), wt[e] = its weight. Every hypothesis plane shares these taps,
// so one sort serves all of them (and every iteration of a stage). One
// invocation per (neighbour, pixel), n = NK HW of them.

struct P {
    w: u32, h: u32,
    nk: u32, ed: u32, // neighbours, evaluation dilation
    n: u32,           // NK HW
    pad0: u32, pad1: u32, pad2: u32,
}

// offsets: [2 NK, HW]
//#bindings uniform p: P; read offsets; read_write key: array<u32>, wt

//#entry id < n
    let hw = w * h;
    let k = id / hw;
    let px = id % hw;
    let pos = eval_position(offsets[2u * k * hw + px], offsets[(2u * k + 1u) * hw + px], px, k, w, ed);
    let t = sample_b(pos.x, pos.y, w, h).t;
    write_tap_entries(id, t, live);
}
