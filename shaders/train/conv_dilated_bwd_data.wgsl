//#import shared/conv_dilated_params
// Dilated convolution, backward data as a gather: dx[b, i, yi, xi] (+)=
// sum_{o, ky, kx} w[o, i, ky, kx] dy[b, o, yi + pad - ky dil, xi + pad - kx dil]
// over the outputs inside the map. One invocation per input element; output
// channels, then kernel rows, then columns in order.

//#bindings uniform p: P; read dy, prm; read_write dx

// Output coordinate that reads input coordinate i through tap t, or -1.
fn conv_dst(i: u32, t: u32, dil: u32, pad: u32, n: u32) -> i32 {
    let v = i32(i) + i32(pad) - i32(t * dil);
    return select(-1, v, v >= 0 && v < i32(n));
}

//#entry
    let hw = h * w;
    let n = b * cin * hw;
    let live = linear_id(gid, nwg) < n;
    let id = clamped_id(gid, nwg, n);
    let xi = id % w;
    let yi = (id / w) % h;
    let i = (id / hw) % cin;
    let bi = id / (hw * cin);
    var acc = 0.0;
    for (var o = 0u; o < cout; o++) {
        for (var ky = 0u; ky < k; ky++) {
            let oy = conv_dst(yi, ky, dil, pad, h);
            for (var kx = 0u; kx < k; kx++) {
                let ox = conv_dst(xi, kx, dil, pad, w);
                let g = dy[(bi * cout + o) * hw + u32(max(oy, 0)) * w + u32(max(ox, 0))];
                let wt = prm[w_off + ((o * cin + i) * k + ky) * k + kx];
                acc += select(0.0, wt * g, oy >= 0 && ox >= 0);
            }
        }
    }
    let total = select(acc, dx[id] + acc, accumulate != 0u);
    if (live) {
        dx[id] = total;
    }
}
