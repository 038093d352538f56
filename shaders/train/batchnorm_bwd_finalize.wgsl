//#import shared/bn_params
// BatchNorm backward, per-channel stage (src/nn/batchnorm.rs), PyTorch's CPU
// arithmetic: with sum = sum(g), dotp = sum((x - mean) * g) (from reduce_rows,
// at coef[5C ..] and coef[6C ..]):
//   dgamma = dotp * invstd, dbeta = sum,
//   k = dotp * invstd * invstd / n, grad_mean = sum / n.
// coef layout for batchnorm_bwd.wgsl (each C long): mean, k, grad_mean, invstd, gamma.

// only read; read_write so that it may share a buffer with dgamma / dbeta.
//#bindings read stats; read_write gamma, coef, dgamma, dbeta

//#entry ch < c
    let sum = coef[5u * c + ch];
    let dotp = coef[6u * c + ch];
    let mean = stats[ch];
    let invstd = stats[c + ch];
    let w = gamma[gamma_off + ch];
    let k = dotp * invstd * invstd / f32(n);
    let grad_mean = sum / f32(n);
    if (live) {
        coef[ch] = mean;
        coef[c + ch] = k;
        coef[2u * c + ch] = grad_mean;
        coef[3u * c + ch] = invstd;
        coef[4u * c + ch] = w;
        dgamma[dgamma_off + ch] = dotp * invstd;
        dbeta[dbeta_off + ch] = sum;
    }
}
