// Copies a rectangle of C planes between two tensors of different plane sizes:
// dst[DST_OFF + c * DHW + (DY + y) * DW + DX + x] = src[SRC_OFF + c * SHW + (SY + y) * SW + SX + x]
// for c < C, y < RH, x < RW (src/nn/rect.rs). Crops a tile with its halo out of a
// full-size map and pastes a tile's interior back. Every value is a run-time one,
// so one pipeline serves every tile and image size.

//#bindings read src; read_write dst

//#entry id < N
    // id = (c * RH + y) * RW + x, divided by run-time sizes (see div_rt)
    let row = div_rt(id, RW);
    let x = id - row * RW;
    let c = div_rt(row, RH);
    let y = row - c * RH;
    let v = src[SRC_OFF + c * SHW + (SY + y) * SW + SX + x];
    if (live) {
        dst[DST_OFF + c * DHW + (DY + y) * DW + DX + x] = v;
    }
}
