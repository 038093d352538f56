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

@group(0) @binding(0) var<uniform> p: P;
