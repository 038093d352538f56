// BatchNorm training statistics, last stage (src/nn/batchnorm.rs): one
// invocation per channel turns the channel sums into PyTorch's saved
// statistics and its per-channel affine form, and updates the running
// statistics when asked.
// stats layout (each C long): mean, invstd, alpha, shift, sum, var_sum.
//   mean = sum / n, invstd = 1 / sqrt(var_sum / n + eps),
//   alpha = invstd * gamma, shift = beta - mean * alpha (fma, as PyTorch's CPU build),
//   running_mean = m * mean + (1 - m) * running_mean,
//   running_var  = m * var_sum / (n - 1) + (1 - m) * running_var.

struct P {
    c: u32,
    n: u32,
    gamma_off: u32,
    beta_off: u32,
    rmean_off: u32,
    rvar_off: u32,
    update: u32,
    momentum: f32,
    keep: f32,      // 1 - momentum
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read_write> stats: array<f32>;
// gamma and beta are only read; they are declared read_write because they
// usually share the parameter buffer with the running statistics written
// here, and wgpu refuses one buffer bound read-only and read-write at once.
@group(0) @binding(2) var<storage, read_write> gamma: array<f32>;
@group(0) @binding(3) var<storage, read_write> beta: array<f32>;
@group(0) @binding(4) var<storage, read_write> rmean: array<f32>;
@group(0) @binding(5) var<storage, read_write> rvar: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let c = opaque(p.c, nwg);
    let n = opaque(p.n, nwg);
    let gamma_off = opaque(p.gamma_off, nwg);
    let beta_off = opaque(p.beta_off, nwg);
    let rmean_off = opaque(p.rmean_off, nwg);
    let rvar_off = opaque(p.rvar_off, nwg);
    let update = opaque(p.update, nwg) != 0u;
    let momentum = opaque_f32(p.momentum, nwg);
    let keep = opaque_f32(p.keep, nwg);
    let eps = opaque_f32(p.eps, nwg);
    let live = linear_id(gid, nwg) < c;
    let ch = clamped_id(gid, nwg, c);
    let sum = stats[4u * c + ch];
    let var_sum = stats[5u * c + ch];
    let mean = sum / f32(n);
    let invstd = 1.0 / sqrt(var_sum / f32(n) + eps);
    let alpha = invstd * gamma[gamma_off + ch];
    let shift = fma(-mean, alpha, beta[beta_off + ch]);
    let rm = momentum * mean + keep * rmean[rmean_off + ch];
    let rv = momentum * (var_sum / f32(n - 1u)) + keep * rvar[rvar_off + ch];
    if (live) {
        stats[ch] = mean;
        stats[c + ch] = invstd;
        stats[2u * c + ch] = alpha;
        stats[3u * c + ch] = shift;
    }
    if (live && update) {
        rmean[rmean_off + ch] = rm;
        rvar[rvar_off + ch] = rv;
    }
}
