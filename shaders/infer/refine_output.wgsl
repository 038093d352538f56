// PatchmatchNet residual refinement output (SPEC 4.1):
// D0 = (up2_nearest(Dn) + r) * (dmax - dmin) + dmin, on an H x W output.

// coef: (dmin, dmax - dmin, -, -)
//#bindings uniform coef: vec4<f32>; read dn, residual; read_write dst

//#entry
    let live = linear_id(gid, nwg) < H * W;
    let id = clamped_id(gid, nwg, H * W);
    let y = id / W;
    let x = id % W;
    let up = dn[(y / 2u) * (W / 2u) + x / 2u];
    let v = (up + residual[id]) * coef.y + coef.x;
    if (live) {
        dst[id] = v;
    }
}
