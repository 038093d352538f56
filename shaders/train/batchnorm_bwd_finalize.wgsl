// BatchNorm backward, per-channel stage (src/nn/batchnorm.rs), PyTorch's CPU
// arithmetic: with sum = sum(g), dotp = sum((x - mean) * g) (from reduce_rows,
// at coef[5C ..] and coef[6C ..]):
//   dgamma = dotp * invstd, dbeta = sum,
//   k = dotp * invstd * invstd / n, grad_mean = sum / n.
// coef layout for batchnorm_bwd.wgsl (each C long): mean, k, grad_mean, invstd, gamma.

struct P {
    c: u32,
    n: u32,
    gamma_off: u32,
    dgamma_off: u32,
    dbeta_off: u32,
}

@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> stats: array<f32>;
// only read; read_write so that it may share a buffer with dgamma / dbeta.
@group(0) @binding(2) var<storage, read_write> gamma: array<f32>;
@group(0) @binding(3) var<storage, read_write> coef: array<f32>;
@group(0) @binding(4) var<storage, read_write> dgamma: array<f32>;
@group(0) @binding(5) var<storage, read_write> dbeta: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    //#opaque_locals
    let live = linear_id(gid, nwg) < c;
    let ch = clamped_id(gid, nwg, c);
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
