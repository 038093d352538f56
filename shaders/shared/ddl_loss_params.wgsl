// The one parameter block of the DDL-MVS training loss's three kernels
// (ddl_loss_partials, ddl_loss_finalize, ddl_loss_grad): the host's
// `LossBlock` in src/train/loss.rs, checked against this layout by
// tests/shaders_validate.rs.

struct P {
    n: u32, // B * H * W
    h: u32,
    w: u32,
    out_off: u32,
    out_bs: u32,
    gt_off: u32,
    gt_bs: u32,
    mask_off: u32,
    mask_bs: u32,
    dout_off: u32,
    dout_bs: u32,
    chunk: u32,
    nchunks: u32,
    radius: u32, // other-surface window half-size, 0 where that term is off
    npx: f32, // B * H * W
    tau: f32,
    beta: f32,
    smooth_beta: f32,
    w_depth: f32,
    w_smooth: f32,
    w_edge: f32,
    w_bimodal: f32,
    edge_pos: f32,
    w_surfaces: f32,
}

//#bindings uniform p: P

// Every field of p through opaque() (common.wgsl), so lavapipe compiles one
// variant for every shape and constant, as one value for ddl_loss_partials's
// per-pixel function (the other two kernels take locals from //#opaque_locals).
fn opaque_params(nwg: vec3<u32>) -> P {
    return P(
        opaque(p.n, nwg), opaque(p.h, nwg), opaque(p.w, nwg), opaque(p.out_off, nwg), opaque(p.out_bs, nwg),
        opaque(p.gt_off, nwg), opaque(p.gt_bs, nwg), opaque(p.mask_off, nwg), opaque(p.mask_bs, nwg),
        opaque(p.dout_off, nwg), opaque(p.dout_bs, nwg), opaque(p.chunk, nwg), opaque(p.nchunks, nwg),
        opaque(p.radius, nwg), opaque_f32(p.npx, nwg), opaque_f32(p.tau, nwg), opaque_f32(p.beta, nwg),
        opaque_f32(p.smooth_beta, nwg), opaque_f32(p.w_depth, nwg), opaque_f32(p.w_smooth, nwg),
        opaque_f32(p.w_edge, nwg), opaque_f32(p.w_bimodal, nwg), opaque_f32(p.edge_pos, nwg),
        opaque_f32(p.w_surfaces, nwg),
    );
}
