// Bias gradient of a convolution, deterministic first stage
// (src/nn/conv_train.rs): part[o * nchunks + chunk] = the sum of dy[b, o, y, x]
// over the rows [chunk * chunk_rows, +chunk_rows) of the flattened (b, y),
// row by row, columns in order; reduce_rows.wgsl adds the chunks up.

struct P {
    batch: u32, c: u32, h: u32, w: u32, // dy's shape [batch, c, h, w]
    off: u32, bs: u32,                  // dy's view: item k starts at off + k * bs
    chunk_rows: u32, nchunks: u32,
}

//#bindings uniform p: P; read dy; read_write part

//#entry id < c * nchunks
    let o = id / nchunks;
    let chunk = id % nchunks;
    let row0 = chunk * chunk_rows;
    let row1 = min(row0 + chunk_rows, batch * h);
    var acc = 0.0;
    for (var r = row0; r < row1; r++) {
        let base = off + (r / h) * bs + (o * h + r % h) * w;
        for (var x = 0u; x < w; x++) {
            acc += dy[base + x];
        }
    }
    if (live) {
        part[id] = acc;
    }
}
