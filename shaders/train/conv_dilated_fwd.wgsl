//#import shared/conv_dilated_params
// Dilated convolution, training forward: y[b, o] = bias[o] + sum_{i, ky, kx}
// w[o, i, ky, kx] x[b, i, y - pad + ky dil, x - pad + kx dil] (taps outside
// the map are zero). One invocation per output element; channels, then rows,
// then columns of the kernel in order.

//#bindings uniform p: P; read xin, prm; read_write y

//#entry
    let hw = h * w;
    let n = b * cout * hw;
    let live = linear_id(gid, nwg) < n;
    let id = clamped_id(gid, nwg, n);
    let ox = id % w;
    let oy = (id / w) % h;
    let o = (id / hw) % cout;
    let bi = id / (hw * cout);
    var acc = select(0.0, prm[b_off + o], has_bias != 0u);
    for (var i = 0u; i < cin; i++) {
        for (var ky = 0u; ky < k; ky++) {
            let iy = conv_src(oy, ky, dil, pad, h);
            for (var kx = 0u; kx < k; kx++) {
                let ix = conv_src(ox, kx, dil, pad, w);
                let v = xin[(bi * cin + i) * hw + u32(max(iy, 0)) * w + u32(max(ix, 0))];
                let wt = prm[w_off + ((o * cin + i) * k + ky) * k + kx];
                acc += select(0.0, wt * v, iy >= 0 && ix >= 0);
            }
        }
    }
    if (live) {
        y[id] = acc;
    }
}
