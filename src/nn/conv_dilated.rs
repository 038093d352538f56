//! Dilated 3×3 convolutions for training: PatchMatch's offset convolutions
//! `propa_conv` and `eval_conv` (SPEC 3.2: dilation = padding = 2, 4, 6 at
//! stages 3, 2, 1, stride 1, with bias), which `conv_train`'s tuned kernels
//! do not cover. Plain kernels (shaders/train/conv_dilated_*.wgsl): the
//! forward and the backward data as gathers, the backward weight and bias as
//! chunked partial sums added up by `reduce_rows`, so every sum runs in a
//! fixed order. The CPU twins are conv_train's (`conv_*_cpu`, `conv_*_f64`),
//! which take any dilation.

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuTensor, KernelSpec, Shader};
use crate::nn::ConvKind;
use crate::nn::conv_train::ConvGeom;
use crate::nn::fmap::{ParamSlice, uniform, word};
use crate::nn::reduce::ReduceRows;

/// Output rows one weight-gradient invocation adds up.
const CHUNK_ROWS: usize = 8;

/// `struct P` of shaders/shared/conv_dilated_params.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct DilatedParams {
    pub b: u32,
    pub cin: u32,
    pub cout: u32,
    pub h: u32,
    pub w: u32,
    pub k: u32,
    pub dil: u32,
    pub pad: u32,
    pub w_off: u32,
    pub b_off: u32,
    pub has_bias: u32,
    pub accumulate: u32,
    pub chunk_rows: u32,
    pub nchunks: u32,
    pub pad0: u32,
    pub pad1: u32,
}

/// A dilated, size-preserving convolution on `b` items of `h` x `w`: the
/// geometry (`ConvKind::Conv` with stride 1 and `pad = dil (k - 1) / 2`).
#[derive(Clone, Copy, Debug)]
pub struct DilatedConv {
    pub geom: ConvGeom,
    pub b: usize,
    pub h: usize,
    pub w: usize,
}

/// The parameters of one call: weight `[cout, cin, k, k]` and the bias.
pub struct DilatedWeights<'a> {
    pub weight: &'a ParamSlice,
    pub bias: Option<&'a ParamSlice>,
}

impl DilatedConv {
    fn check(&self, what: &str) -> Result<(usize, usize, usize)> {
        let g = &self.geom;
        match g.kind {
            ConvKind::Conv { k, stride: 1, pad, dil } if dil >= 1 && 2 * pad == dil * (k - 1) => Ok((k, pad, dil)),
            kind => Err(Error::Invalid(format!(
                "{what}: {kind:?} is not a size-preserving stride-1 convolution (pad = dil (k - 1) / 2)"
            ))),
        }
    }

    fn params(&self, what: &str, wts: &DilatedWeights, accumulate: bool, nchunks: usize) -> Result<DilatedParams> {
        let (k, pad, dil) = self.check(what)?;
        let g = &self.geom;
        if wts.weight.len != g.cout * g.cin * k * k || wts.bias.map(|b| b.len) != g.bias.then_some(g.cout) {
            return Err(Error::Invalid(format!("{what}: weight or bias slice does not match {g:?}")));
        }
        Ok(DilatedParams {
            b: word(self.b),
            cin: word(g.cin),
            cout: word(g.cout),
            h: word(self.h),
            w: word(self.w),
            k: word(k),
            dil: word(dil),
            pad: word(pad),
            w_off: word(wts.weight.offset),
            b_off: word(wts.bias.map_or(0, |b| b.offset)),
            has_bias: g.bias as u32,
            accumulate: accumulate as u32,
            chunk_rows: word(CHUNK_ROWS),
            nchunks: word(nchunks),
            pad0: 0,
            pad1: 0,
        })
    }

    fn check_maps(&self, what: &str, maps: &[(&str, &GpuTensor, usize)]) -> Result<()> {
        for (name, t, c) in maps {
            let want = self.b * c * self.h * self.w;
            if t.len() != want {
                return Err(Error::Invalid(format!("{what}: `{name}` holds {} elements, needs {want}", t.len())));
            }
        }
        Ok(())
    }

    /// Records a kernel that maps `input` to one value per element of `out`
    /// with the weights: bindings `p`, `input`, the parameter buffer, `out`.
    fn push_map_kernel(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        shader: Shader,
        p: &DilatedParams,
        (input, weights, out): (&GpuTensor, &ParamSlice, &GpuTensor),
    ) {
        let b = vec![uniform(gpu, p), (&input.buffer).into(), weights.binding(), (&out.buffer).into()];
        let macs = self.geom.macs(self.b, self.h, self.w);
        list.push_kernel(gpu, KernelSpec::new(shader), b, out.len(), macs);
    }

    /// Records `y = conv(x) (+ bias)`: `x [b, cin, h, w]`, `y [b, cout, h, w]`.
    /// Weight and bias must lie in one buffer (the flat parameter buffer).
    pub fn record_forward(&self, gpu: &Gpu, list: &mut CommandList, wts: &DilatedWeights, x: &GpuTensor, y: &GpuTensor) -> Result<()> {
        let what = "DilatedConv::record_forward";
        self.check_maps(what, &[("x", x, self.geom.cin), ("y", y, self.geom.cout)])?;
        let p = self.params(what, wts, false, 1)?;
        self.push_map_kernel(gpu, list, Shader::ConvDilatedFwd, &p, (x, wts.weight, y));
        Ok(())
    }

    /// Records `dx (+)= dL/dx` from `dy [b, cout, h, w]`.
    pub fn record_backward_data(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        weight: &ParamSlice,
        dy: &GpuTensor,
        dx: &GpuTensor,
        accumulate: bool,
    ) -> Result<()> {
        let what = "DilatedConv::record_backward_data";
        self.check_maps(what, &[("dy", dy, self.geom.cout), ("dx", dx, self.geom.cin)])?;
        let geom = ConvGeom { bias: false, ..self.geom };
        let no_bias = DilatedWeights { weight, bias: None };
        let p = DilatedConv { geom, ..*self }.params(what, &no_bias, accumulate, 1)?;
        self.push_map_kernel(gpu, list, Shader::ConvDilatedBwdData, &p, (dy, weight, dx));
        Ok(())
    }

    /// Records the weight (and bias) gradients, overwritten in `grads`, from
    /// the forward's input `x` and `dy`.
    pub fn record_backward_weight(
        &self,
        gpu: &Gpu,
        list: &mut CommandList,
        grads: &DilatedWeights,
        x: &GpuTensor,
        dy: &GpuTensor,
    ) -> Result<()> {
        let what = "DilatedConv::record_backward_weight";
        self.check_maps(what, &[("x", x, self.geom.cin), ("dy", dy, self.geom.cout)])?;
        let nchunks = (self.b * self.h).div_ceil(CHUNK_ROWS);
        let p = self.params(what, grads, false, nchunks)?;
        let nw = grads.weight.len;
        let rows = nw + grads.bias.map_or(0, |b| b.len);
        let part = gpu.buffer((rows * nchunks) as u64 * 4);
        let b = vec![uniform(gpu, &p), (&x.buffer).into(), (&dy.buffer).into(), (&part).into()];
        let macs = self.geom.macs(self.b, self.h, self.w);
        list.push_kernel(gpu, KernelSpec::new(Shader::ConvDilatedBwdWeight), b, rows * nchunks, macs);
        let label = "conv_dilated_bwd_weight";
        ReduceRows::sums(&part, nw, nchunks, &grads.weight.buf, grads.weight.offset).record(gpu, list, label);
        if let Some(db) = grads.bias {
            let r = ReduceRows {
                in_off: nw * nchunks,
                ..ReduceRows::sums(&part, db.len, nchunks, &db.buf, db.offset)
            };
            r.record(gpu, list, label);
        }
        Ok(())
    }
}
