//#import shared/tap_sort_params
// Sorting a bilinear sampling's taps by texel, step 4 of 4
// (src/nn/patchmatch_train.rs): every texel's run of entry indices sorted
// ascending (insertion sort), so the runs, and every sum over them, are the
// same on every run. One invocation per texel.

//#bindings uniform p: P; read start: array<u32>; read_write sorted: array<u32>

//#entry s < n
    let first = start[s];
    let end = select(first, start[s + 1u], live);
    for (var i = first + 1u; i < end; i++) {
        let v = sorted[i];
        var j = i;
        while (j > first && sorted[j - 1u] > v) {
            sorted[j] = sorted[j - 1u];
            j--;
        }
        sorted[j] = v;
    }
}
