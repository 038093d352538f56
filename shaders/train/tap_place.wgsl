//#import shared/tap_sort_params
// Sorting a bilinear sampling's taps by texel, step 3 of 4
// (src/nn/patchmatch_train.rs): entry e goes to a free slot of its texel's
// run, start[key] + (an atomic cursor). The order within a run depends on
// scheduling here; step 4 sorts every run by entry index, which makes the
// result unique. One invocation per entry.

//#bindings uniform p: P; read key: array<u32>, start: array<u32>; read_write cursor: array<atomic<u32>>, sorted: array<u32>

//#entry e < n
    let k = key[e];
    if (live && k < texels) {
        let slot = start[k] + atomicAdd(&cursor[k], 1u);
        sorted[slot] = e;
    }
}
