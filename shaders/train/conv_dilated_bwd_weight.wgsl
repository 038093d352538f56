//#import shared/conv_dilated_params
// Dilated convolution, backward weight and bias, first stage: partial sums
// over chunks of chunk_rows output rows (of the b * h rows), in order:
//   row r < COUT CIN K K (weight element (o, i, ky, kx)):
//     sum x[b, i, y - pad + ky dil, x - pad + kx dil] dy[b, o, y, x];
//   row r = COUT CIN K K + o (bias, when has_bias): sum dy[b, o, y, x].
// part[r * nchunks + c]; reduce_rows adds each row in chunk order. One
// invocation per (row, chunk).

//#bindings uniform p: P; read xin, dy; read_write part

//#entry
    let hw = h * w;
    let nw = cout * cin * k * k;
    let rows = nw + select(0u, cout, has_bias != 0u);
    let n = rows * nchunks;
    let live = linear_id(gid, nwg) < n;
    let id = clamped_id(gid, nwg, n);
    let r = id / nchunks;
    let c = id % nchunks;
    let is_bias = r >= nw;
    let kx = r % k;
    let ky = (r / k) % k;
    let i = (r / (k * k)) % cin;
    let o = select(r / (k * k * cin), r - nw, is_bias);
    let first = c * chunk_rows;
    let end = min(first + chunk_rows, b * h);
    var acc = 0.0;
    for (var row = first; row < end; row++) {
        let bi = row / h;
        let oy = row % h;
        let iy = conv_src(oy, ky, dil, pad, h);
        for (var ox = 0u; ox < w; ox++) {
            let ix = conv_src(ox, kx, dil, pad, w);
            let g = dy[(bi * cout + o) * hw + oy * w + ox];
            let v = xin[(bi * cin + i) * hw + u32(max(iy, 0)) * w + u32(max(ix, 0))];
            let term = select(select(0.0, v * g, iy >= 0 && ix >= 0), g, is_bias);
            acc += term;
        }
    }
    if (live) {
        part[id] = acc;
    }
}
