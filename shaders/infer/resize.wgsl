// Resizes C planes from IH x IW to OH x OW: bilinear with align_corners=False
// (half-pixel centres, negative source coordinates clamped to 0), or nearest
// (source = floor(dst * in / out)). ACCUMULATE adds into the destination instead
// of overwriting it (the FPN's "upsample + lateral"). The source planes start
// at element IN_OFF. The sizes and IN_OFF are run-time values (one pipeline
// for every image size), C and the flags constants.

//#bindings read src; read_write dst

//#entry
    let live = linear_id(gid, nwg) < C * OH * OW;
    let id = clamped_id(gid, nwg, C * OH * OW);
    // id = (c * OH + oy) * OW + ox, divided by run-time sizes (see div_rt)
    let row = div_rt(id, OW);
    let ox = id - row * OW;
    let c = div_rt(row, OH);
    let oy = row - c * OH;
    let base = IN_OFF + c * IH * IW;
    var val: f32;
    if (BILINEAR) {
        let sy = max((f32(oy) + 0.5) * (f32(IH) / f32(OH)) - 0.5, 0.0);
        let sx = max((f32(ox) + 0.5) * (f32(IW) / f32(OW)) - 0.5, 0.0);
        let y0 = u32(sy);
        let x0 = u32(sx);
        let y1 = min(y0 + 1u, IH - 1u);
        let x1 = min(x0 + 1u, IW - 1u);
        let ly = sy - f32(y0);
        let lx = sx - f32(x0);
        let top = (1.0 - lx) * src[base + y0 * IW + x0] + lx * src[base + y0 * IW + x1];
        let bot = (1.0 - lx) * src[base + y1 * IW + x0] + lx * src[base + y1 * IW + x1];
        val = (1.0 - ly) * top + ly * bot;
    } else {
        let sy = min(u32(floor(f32(oy) * (f32(IH) / f32(OH)))), IH - 1u);
        let sx = min(u32(floor(f32(ox) * (f32(IW) / f32(OW)))), IW - 1u);
        val = src[base + sy * IW + sx];
    }
    if (ACCUMULATE) {
        val += dst[id];
    }
    if (live) {
        dst[id] = val;
    }
}
