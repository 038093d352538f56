// ---- shared by the warping training kernels (pm_warp_train, pm_warp_keys) ----
// The warp's parameter block and the variant-A taps of hypothesis d at pixel
// px, computed exactly as the inference kernels do (SPEC 3.3 d1): an invalid
// projection (q_z <= 1e-3) gets four zero weights.

struct P {
    w: u32,
    h: u32,
    nh: u32,
    c: u32,
    // the first invocation-indexed item (entries past nh * hw are padding)
    n: u32,
    accumulate: u32,
    pad0: u32,
    pad1: u32,
    rows: array<vec4<f32>, 3>, // [R | t] of the source from the reference
}

fn warp_taps(rows: array<vec4<f32>, 3>, px: u32, depth: f32, w: u32, h: u32) -> Taps {
    let pix = vec3<f32>(f32(px % w), f32(px / w), 1.0);
    let rx = vec3<f32>(dot(rows[0].xyz, pix), dot(rows[1].xyz, pix), dot(rows[2].xyz, pix));
    let tr = vec3<f32>(rows[0].w, rows[1].w, rows[2].w);
    let q = rx * depth + tr;
    let t = taps_variant_a(q.x / q.z, q.y / q.z, w, h);
    return Taps(t.idx, select(vec4<f32>(0.0), t.wt, q.z > 1e-3));
}
