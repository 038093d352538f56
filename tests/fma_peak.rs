//! The FMA-peak kernel (shaders/probe/fma_peak.wgsl) computes what its CPU twin
//! computes, for every body shape tried: its chains are really run, and the
//! invocation index and the uniform reach them.

mod common;
use common::gpu;
use ddlmvs::gpu::peak::{FMA_ITERS, FMA_SHAPES, fma_chains_cpu, run_fma_chains};

/// Relative tolerance: each chain step rounds twice on lavapipe (as the twin)
/// and once with a fused fma; the chains contract (|m| < 1), so rounding
/// differences stay a few ulps of the sum of up to 32 values near 1.
const TOLERANCE: f64 = 1e-5;

#[test]
fn fma_peak_kernel_matches_its_cpu_twin() {
    let g = gpu();
    let n = 1000; // not a multiple of 64: the guarded store is exercised
    for &shape in FMA_SHAPES {
        let got = run_fma_chains(&g, shape, n).expect("fma_peak run");
        let want = fma_chains_cpu(shape, n);
        let worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| ((a - b).abs() / b.abs().max(1e-30)) as f64)
            .fold(0.0, f64::max);
        println!(
            "{} accumulators, {} iterations, {n} invocations: max relative difference {worst:.2e} (tolerance {TOLERANCE:e}); sums {} .. {}",
            shape.label(),
            FMA_ITERS,
            got[0],
            got[n - 1]
        );
        assert!(worst <= TOLERANCE, "{}: GPU and CPU differ by {worst:e}", shape.label());
        // the start values depend on the invocation index: sums must differ
        assert!(got[n - 1] > got[0], "{}: sums do not depend on the invocation", shape.label());
    }
}
