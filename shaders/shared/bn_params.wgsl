// ---- the uniform block of the BatchNorm kernels (BnBlock in src/nn/batchnorm.rs) ----
// One description of a layer's BatchNorm call, shared by its six kernels; each
// reads the fields it needs. Maps are [b, c, hw] at offset `*_off` with batch
// stride `*_bstride`; the parameters are ranges of the flat parameter buffer.

struct P {
    c: u32,
    b: u32,
    hw: u32,
    n: u32,         // elements per channel (b * hw)
    groups: u32,    // invocations per plane of the element-wise kernels: ceil(hw / V)
    chunk: u32,     // elements per partial sum
    cpp: u32,       // partial sums (chunks) per plane
    x_off: u32,
    x_bstride: u32,
    y_off: u32,
    y_bstride: u32,
    dy_off: u32,
    dy_bstride: u32,
    dx_off: u32,
    dx_bstride: u32,
    relu: u32,      // a ReLU follows the BatchNorm
    pass_: u32,     // batchnorm_stats: 0 sums x, 1 sums (x - mean)^2
    sum_off: u32,   // where the channel sums of pass 0 are in `stats`
    gamma_off: u32,
    beta_off: u32,
    rmean_off: u32,
    rvar_off: u32,
    update: u32,    // the running statistics are updated
    dgamma_off: u32,
    dbeta_off: u32,
    momentum: f32,
    keep: f32,      // 1 - momentum
    eps: f32,
}

//#bindings uniform p: P
