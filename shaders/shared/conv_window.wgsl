// ---- window loads of the training convolutions (conv2d_train, conv2d_bwd_weight) ----
// The importing kernel declares the map `src` (and the same buffer as `src4`,
// for the aligned loads) and the constants WIN (window columns), NV, OFF and
// V4: with V4 the map's rows start at multiples of 4 elements, so a window is
// read as NV aligned vec4 loads (window value j at element OFF + j) instead
// of WIN scalar ones (OFF = 0).

// The window of one row: value j at element OFF + j (at most 24 elements).
alias Win = array<vec4<f32>, 6>;

// Window value j (element j of the array) of the row at rb, whose column x0
// is element 0 (ok: the row exists); zero outside the map and past WIN.
fn ldj(j: u32, rb: u32, ok: bool, x0: i32, w: u32) -> f32 {
    var v = 0.0;
    if (j < WIN) {
        let x = x0 + i32(j);
        let e = src[rb + u32(clamp(x, 0, i32(w) - 1))];
        v = select(0.0, e, ok && x >= 0 && x < i32(w));
    }
    return v;
}

fn ld4(j: u32, rb: u32, ok: bool, x0: i32, w: u32) -> vec4<f32> {
    return vec4<f32>(ldj(j, rb, ok, x0, w), ldj(j + 1u, rb, ok, x0, w), ldj(j + 2u, rb, ok, x0, w), ldj(j + 3u, rb, ok, x0, w));
}

// Aligned vec4 v of the row at rb (a multiple of 4), from column xa = x0 - OFF
// (a multiple of 4) on; zero outside the map (a row is a whole number of vec4s).
fn ldv(v: u32, rb: u32, ok: bool, xa: i32, w: u32) -> vec4<f32> {
    var r = vec4<f32>(0.0);
    if (v < NV) {
        let x = xa + 4 * i32(v);
        let e = src4[(rb + u32(clamp(x, 0, i32(w) - 4))) / 4u];
        r = select(vec4<f32>(0.0), e, ok && x >= 0 && x < i32(w));
    }
    return r;
}

// The window of row iy of the channel plane at `plane` (h x w), from column x0.
fn load_win(plane: u32, iy: i32, x0: i32, h: u32, w: u32) -> Win {
    let ok = iy >= 0 && iy < i32(h);
    let rb = plane + u32(clamp(iy, 0, i32(h) - 1)) * w;
//#if V4
    let xa = x0 - i32(OFF);
    return Win(ldv(0u, rb, ok, xa, w), ldv(1u, rb, ok, xa, w), ldv(2u, rb, ok, xa, w), ldv(3u, rb, ok, xa, w),
        ldv(4u, rb, ok, xa, w), ldv(5u, rb, ok, xa, w));
//#else
    return Win(ld4(0u, rb, ok, x0, w), ld4(4u, rb, ok, x0, w), ld4(8u, rb, ok, x0, w), ld4(12u, rb, ok, x0, w),
        ld4(16u, rb, ok, x0, w), ld4(20u, rb, ok, x0, w));
//#endif
}
