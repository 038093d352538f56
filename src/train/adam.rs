//! The Adam optimizer as `torch.optim.Adam` (single-tensor path, no weight
//! decay, no amsgrad), one dispatch over the whole flat parameter buffer:
//!
//! ```text
//! m = β1 m + (1 - β1) g
//! v = β2 v + ((1 - β2) g) g                       (addcmul's order)
//! p = p - (step_size m) / (sqrt(v) / bc2_sqrt + eps)
//! step_size = lr / (1 - β1^t),  bc2_sqrt = sqrt(1 - β2^t)   (host, f64)
//! ```
//!
//! The step is recorded once and replayed every training step; the two
//! per-step scalars live in a small uniform that [`Adam::set_step`] rewrites
//! before each replay.
//!
//! The constants follow PyTorch's Python floats: `1 - β` and the bias
//! corrections are computed in f64 from the decimal value of each f32
//! setting (0.9f32 is taken as 0.9, so `1 - β1` is 0.1f32, as PyTorch passes it),
//! then rounded to f32.

use std::sync::Arc;

use crate::gpu::{CommandList, Gpu, GpuBuffer, KernelSpec, Shader};
use crate::nn::fmap::ParamSlice;

/// Adam's hyper-parameters. `Default` = PyTorch's (lr 1e-3, β 0.9 / 0.999, eps 1e-8).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// The f64 a setting was written as: the shortest decimal that rounds to the f32.
fn decimal(x: f32) -> f64 {
    x.to_string().parse().expect("an f32 prints as a decimal")
}

/// The per-element constants (β1, 1 - β1, β2, 1 - β2, eps).
fn constants(cfg: &AdamConfig) -> [f32; 5] {
    let omb1 = (1.0 - decimal(cfg.beta1)) as f32;
    let omb2 = (1.0 - decimal(cfg.beta2)) as f32;
    [cfg.beta1, omb1, cfg.beta2, omb2, cfg.eps]
}

/// The per-step scalars of step `t` (1-based): (step_size, bc2_sqrt), in f64, rounded to f32.
pub fn step_scalars(cfg: &AdamConfig, t: u64) -> (f32, f32) {
    assert!(t >= 1, "Adam: steps count from 1 (got t = 0)");
    let t = i32::try_from(t).expect("Adam: step count exceeds i32");
    let bc1 = 1.0 - decimal(cfg.beta1).powi(t);
    let bc2 = 1.0 - decimal(cfg.beta2).powi(t);
    ((decimal(cfg.lr) / bc1) as f32, bc2.sqrt() as f32)
}

/// `struct P` of `shaders/train/adam.wgsl`, field for field (its size is checked against
/// naga's layout of the WGSL struct in `tests/shaders_validate.rs`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AdamParams {
    /// Elements to update.
    pub n: u32,
    /// Element offsets of the parameters, gradients and the two moments in their buffers.
    pub p_off: u32,
    pub g_off: u32,
    pub m_off: u32,
    pub v_off: u32,
    pub beta1: f32,
    /// 1 - beta1.
    pub omb1: f32,
    pub beta2: f32,
    /// 1 - beta2.
    pub omb2: f32,
    pub eps: f32,
}

/// A count or offset as the kernels' u32.
fn word(v: usize) -> u32 {
    u32::try_from(v).expect("kernel parameter exceeds u32")
}

/// The optimizer: its settings and the per-step uniform the recorded step reads.
pub struct Adam {
    pub cfg: AdamConfig,
    step: Arc<GpuBuffer>,
}

impl Adam {
    /// An optimizer whose per-step uniform holds step 1's scalars until [`Adam::set_step`].
    pub fn new(gpu: &Gpu, cfg: AdamConfig) -> Adam {
        let adam = Adam {
            cfg,
            step: gpu.uniform(&[0u8; 16]),
        };
        adam.set_step(gpu, 1);
        adam
    }

    /// Records one update of `params` (all learnable parameters in one flat buffer) from `grads`,
    /// with moments `m`, `v` (same length; the caller zeroes them at step 0).
    pub fn record_step(&self, gpu: &Gpu, list: &mut CommandList, params: &ParamSlice, grads: &ParamSlice, m: &ParamSlice, v: &ParamSlice) {
        let n = params.len;
        for (s, name) in [(params, "params"), (grads, "grads"), (m, "m"), (v, "v")] {
            assert_eq!(s.len, n, "Adam: {name} has {} elements, params {n}", s.len);
            assert!(
                ((s.offset + s.len) * 4) as u64 <= s.buf.size,
                "Adam: {name} range ends past its buffer"
            );
        }
        if n == 0 {
            return;
        }
        let [b1, omb1, b2, omb2, eps] = constants(&self.cfg);
        let prm = AdamParams {
            n: word(n),
            p_off: word(params.offset),
            g_off: word(grads.offset),
            m_off: word(m.offset),
            v_off: word(v.offset),
            beta1: b1,
            omb1,
            beta2: b2,
            omb2,
            eps,
        };
        let bindings = vec![
            (&gpu.uniform(bytemuck::bytes_of(&prm))).into(),
            (&self.step).into(),
            params.binding(),
            grads.binding(),
            m.binding(),
            v.binding(),
        ];
        list.push_kernel(gpu, KernelSpec::new(Shader::Adam), bindings, n, n as u64);
    }

    /// Writes the scalars of step t (1-based) before the list runs.
    pub fn set_step(&self, gpu: &Gpu, t: u64) {
        self.set_step_lr(gpu, t, self.cfg.lr);
    }

    /// As [`Adam::set_step`] with learning rate `lr` for this step (a schedule).
    pub fn set_step_lr(&self, gpu: &Gpu, t: u64, lr: f32) {
        let cfg = AdamConfig { lr, ..self.cfg };
        let (step_size, bc2_sqrt) = step_scalars(&cfg, t);
        let words = [step_size, bc2_sqrt, 0.0, 0.0];
        gpu.queue.write_buffer(self.step.raw(), 0, bytemuck::cast_slice(&words));
    }
}

/// CPU twin of one recorded step at step `t` (1-based), same f32 arithmetic in the same order.
pub fn adam_step_cpu(cfg: &AdamConfig, t: u64, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    assert!(
        g.len() == p.len() && m.len() == p.len() && v.len() == p.len(),
        "Adam cpu: p, g, m, v differ in length"
    );
    let [b1, omb1, b2, omb2, eps] = constants(cfg);
    let (step_size, bc2_sqrt) = step_scalars(cfg, t);
    for i in 0..p.len() {
        m[i] = b1 * m[i] + omb1 * g[i];
        v[i] = b2 * v[i] + omb2 * g[i] * g[i];
        let denom = v[i].sqrt() / bc2_sqrt + eps;
        p[i] -= step_size * m[i] / denom;
    }
}
