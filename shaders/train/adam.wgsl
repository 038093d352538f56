// Adam update (src/train/adam.rs), torch.optim.Adam's single-tensor path
// without weight decay or amsgrad, one element per invocation:
//   m = beta1 * m + (1 - beta1) * g
//   v = beta2 * v + (1 - beta2) * g * g        (addcmul: ((1 - beta2) * g) * g)
//   p = p - step_size * m / (sqrt(v) / bc2_sqrt + eps)   ((step_size * m) / denom)
// The per-step scalars (step_size = lr / (1 - beta1^t), bc2_sqrt =
// sqrt(1 - beta2^t)) are in a separate uniform that the host rewrites before
// each replay of the recorded step.

struct P {
    n: u32,
    p_off: u32,
    g_off: u32,
    m_off: u32,
    v_off: u32,
    beta1: f32,
    omb1: f32,      // 1 - beta1
    beta2: f32,
    omb2: f32,      // 1 - beta2
    eps: f32,
}

struct Step {
    step_size: f32,
    bc2_sqrt: f32,
    unused0: f32,
    unused1: f32,
}

// only read; read_write so that it may share a buffer with the moments.
//#bindings uniform p: P, s: Step; read_write params, grads, m, v

//#entry
    let step_size = s.step_size;
    let bc2_sqrt = s.bc2_sqrt;
    let live = linear_id(gid, nwg) < n;
    let i = clamped_id(gid, nwg, n);
    let g = grads[g_off + i];
    let m1 = beta1 * m[m_off + i] + omb1 * g;
    let v1 = beta2 * v[v_off + i] + omb2 * g * g;
    let denom = sqrt(v1) / bc2_sqrt + eps;
    let p1 = params[p_off + i] - step_size * m1 / denom;
    if (live) {
        m[m_off + i] = m1;
        v[v_off + i] = v1;
        params[p_off + i] = p1;
    }
}
