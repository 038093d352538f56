//! Recording the PatchMatch training kernels on device tensors, shared by
//! the tests (through `common`) and the benches (through `#[path]`: a bench
//! cannot use `tests/common`).

use ddlmvs::gpu::{CommandList, Gpu, GpuTensor};
use ddlmvs::nn::patchmatch_train::{AggShape, AggregateBwd, record_aggregate_bwd};

/// Records the aggregation backward of `[hyp, cost, fw, offsets, dscore]`
/// (the order of [`AggregateBwd`]) into fresh gradients of the cost, the
/// feature weights and the offsets, returned in that order.
pub fn record_aggregate(gpu: &Gpu, list: &mut CommandList, inputs: [&GpuTensor; 5], shape: AggShape) -> [GpuTensor; 3] {
    let hw = shape.w * shape.h;
    let grads = [shape.nh * hw, 9 * hw, 18 * hw].map(|n| gpu.tensor(&[n]));
    let [hyp, cost, fw, offsets, dscore] = inputs;
    let [dcost, dfw, doffsets] = &grads;
    let a = AggregateBwd {
        hyp,
        cost,
        fw,
        offsets,
        dscore,
        dcost,
        dfw,
        doffsets,
        shape,
    };
    record_aggregate_bwd(gpu, list, &a).expect("record the aggregation backward");
    grads
}
