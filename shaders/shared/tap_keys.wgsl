// ---- the tap entries a sampling's keys kernel writes (pm_warp_keys,
// pm_sample_keys; src/nn/patchmatch_train.rs) ----
// Entry 4 id + q: key = the texel of tap q (0xffffffff when its weight is 0,
// so the sort leaves it out), wt = its weight. The importing kernel declares
// both after its own inputs: `read_write key: array<u32>, wt`.

fn write_tap_entries(id: u32, t: Taps, live: bool) {
    for (var q = 0u; q < 4u; q++) {
        let e = 4u * id + q;
        if (live) {
            key[e] = select(0xffffffffu, t.idx[q], t.wt[q] != 0.0);
            wt[e] = t.wt[q];
        }
    }
}
