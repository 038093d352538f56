//#import shared/tap_sort_params
// Sorting a bilinear sampling's taps by texel, step 1 of 4
// (src/nn/patchmatch_train.rs): count[s] = the number of entries whose key is
// texel s. Integer atomics: the counts do not depend on the order of the adds.
// One invocation per entry; keys 0xffffffff (unused taps) are skipped.

//#bindings uniform p: P; read key: array<u32>; read_write count: array<atomic<u32>>

//#entry e < n
    let k = key[e];
    if (live && k < texels) {
        atomicAdd(&count[k], 1u);
    }
}
