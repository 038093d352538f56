// ---- parameter block of the tap-sort kernels (tap_count, tap_scan,
// tap_place, tap_bucket_sort; src/nn/patchmatch_train.rs) ----
// n: the invocations (entries, 1, entries, texels); texels: the texel count.

struct P {
    n: u32,
    texels: u32,
    pad0: u32,
    pad1: u32,
}
