// ---- parameter block of the dilated 3x3 convolution training kernels ----
// (conv_dilated_*.wgsl; src/nn/conv_dilated.rs). Dense [B, C, H, W] maps,
// stride 1, output the input's size (pad = dil (K - 1) / 2); the weight
// [COUT, CIN, K, K] and the bias [COUT] read from a parameter buffer at
// w_off and b_off.

struct P {
    b: u32,
    cin: u32,
    cout: u32,
    h: u32,
    w: u32,
    k: u32,
    dil: u32,
    pad: u32,
    w_off: u32,
    b_off: u32,
    has_bias: u32,
    accumulate: u32,
    chunk_rows: u32,
    nchunks: u32,
    pad0: u32,
    pad1: u32,
}

// Input coordinate of output coordinate o under tap t, or -1 outside [0, n).
fn conv_src(o: u32, t: u32, dil: u32, pad: u32, n: u32) -> i32 {
    let v = i32(o) - i32(pad) + i32(t * dil);
    return select(-1, v, v >= 0 && v < i32(n));
}
