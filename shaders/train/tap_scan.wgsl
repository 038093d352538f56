//#import shared/tap_sort_params
// Sorting a bilinear sampling's taps by texel, step 2 of 4
// (src/nn/patchmatch_train.rs): start[s] = the exclusive prefix sum of the
// counts, start[texels] = the number of used entries. A single invocation
// adds them up in texel order (a few ten thousand texels per stage).

//#bindings uniform p: P; read count: array<u32>; read_write start: array<u32>

//#entry
    let live = linear_id(gid, nwg) < n;
    // every lane reads the same counts; only the first writes
    let first = clamped_id(gid, nwg, n) == linear_id(gid, nwg);
    var total = 0u;
    for (var s = 0u; s < texels; s++) {
        if (live && first) {
            start[s] = total;
        }
        total += count[s];
    }
    if (live && first) {
        start[texels] = total;
    }
}
