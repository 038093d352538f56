//#import shared/bn_params
// BatchNorm training statistics, last stage (src/nn/batchnorm.rs): one
// invocation per channel turns the channel sums into PyTorch's saved
// statistics and its per-channel affine form, and updates the running
// statistics when asked.
// stats layout (each C long): mean, invstd, alpha, shift, sum, var_sum.
//   mean = sum / n, invstd = 1 / sqrt(var_sum / n + eps),
//   alpha = invstd * gamma, shift = beta - mean * alpha (fma, as PyTorch's CPU build),
//   running_mean = m * mean + (1 - m) * running_mean,
//   running_var  = m * var_sum / (n - 1) + (1 - m) * running_var.

// gamma and beta are only read; they are declared read_write because they
// usually share the parameter buffer with the running statistics written
// here, and wgpu refuses one buffer bound read-only and read-write at once.
//#bindings read_write stats, gamma, beta, rmean, rvar

//#entry ch < c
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
    if (live && update != 0u) {
        rmean[rmean_off + ch] = rm;
        rvar[rvar_off + ch] = rv;
    }
}
