// Deterministic second stage of every training reduction: row r of a
// [rows, chunks] matrix of partial sums is added up in chunk order, one
// invocation per row, so the result never depends on scheduling.
// out[out_off + r] = scale * sum_c part[in_off + r * chunks + c] (+ out[..] when accumulate = 1).

struct P {
    rows: u32,
    chunks: u32,
    in_off: u32,
    out_off: u32,
    scale: f32,
    accumulate: u32,
}

//#bindings uniform p: P; read part; read_write dst

//#entry r < rows
    var acc = 0.0;
    for (var c = 0u; c < chunks; c++) {
        acc += part[in_off + r * chunks + c];
    }
    var v = acc * scale;
    if (accumulate != 0u) {
        v += dst[out_off + r];
    }
    if (live) {
        dst[out_off + r] = v;
    }
}
