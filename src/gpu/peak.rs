//! The device's fp32 multiply-add throughput, for benchmarks that compare
//! their kernels with it in the same run: `shaders/probe/fma_peak.wgsl` runs many
//! independent `fma` chains per invocation, timed warm, best of a few runs.
//! Every `fma` counts 2 FLOP, whether or not the device fuses it (lavapipe
//! does not: a multiply and an add, see [`super::probe::fma_rounding`]).

use crate::gpu::Shader;
use std::fmt::Write;
use std::time::Instant;

use super::probe::{FmaRounding, fma_rounding};
use super::{CommandList, Gpu, GpuTensor, KernelSpec};
use crate::error::Result;

/// Trip count of every chain's loop (baked into the kernel).
pub const FMA_ITERS: u32 = 256;

/// Multiplier of every chain step: 1 - 2^-10, so chains contract.
const CHAIN_M: f32 = 1.0 - 1.0 / 1024.0;
/// Addend of every chain step: 2^-10 (the fixed point is 1).
const CHAIN_C: f32 = 1.0 / 1024.0;
/// Start-value spacing between invocations and chains.
const CHAIN_STEP: f32 = 1.0 / 1048576.0;

/// Invocations per timed dispatch (1 MiB of output).
const INVOCATIONS: usize = 1 << 18;
/// Timed runs per measurement after the warm-up; the fastest is kept.
const RUNS: usize = 7;
/// Each timed run repeats the dispatch until it lasts about this long.
const TARGET_SECONDS: f64 = 0.1;
const MAX_REPEATS: usize = 256;

/// One body shape of the kernel: independent accumulators per invocation,
/// each an `f32` or a `vec4<f32>`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FmaShape {
    pub accumulators: u32,
    pub vec4: bool,
}

/// The body shapes tried on lavapipe (see `benches/peak.rs`).
pub const FMA_SHAPES: &[FmaShape] = &[
    FmaShape {
        accumulators: 8,
        vec4: false,
    },
    FmaShape {
        accumulators: 12,
        vec4: false,
    },
    FmaShape {
        accumulators: 16,
        vec4: false,
    },
    FmaShape {
        accumulators: 4,
        vec4: true,
    },
    FmaShape {
        accumulators: 8,
        vec4: true,
    },
    FmaShape {
        accumulators: 16,
        vec4: true,
    },
];

/// The shape [`measure_fma_peak`] times: the fastest of [`FMA_SHAPES`] on
/// lavapipe (more independent chains ran faster there, up to 64 per invocation).
pub const PEAK_SHAPE: FmaShape = FmaShape {
    accumulators: 16,
    vec4: true,
};

impl FmaShape {
    /// Lanes per accumulator (1 or 4).
    pub fn lanes(&self) -> u32 {
        if self.vec4 { 4 } else { 1 }
    }
    /// `fma` operations per invocation, counting each vector lane.
    pub fn fmas_per_invocation(&self) -> u64 {
        u64::from(self.accumulators * self.lanes() * FMA_ITERS)
    }
    /// The kernel instance of this shape.
    pub fn spec(&self) -> KernelSpec {
        KernelSpec::new(Shader::FmaPeak)
            .u("NACC", self.accumulators as usize)
            .b("V4", self.vec4)
            .u("ITERS", FMA_ITERS as usize)
    }
    /// A short description, e.g. `8 x vec4`.
    pub fn label(&self) -> String {
        format!("{} x {}", self.accumulators, if self.vec4 { "vec4" } else { "f32" })
    }
}

/// A measured multiply-add throughput.
#[derive(Clone, Copy, Debug)]
pub struct PeakFma {
    /// FLOP per second / 1e9, 2 FLOP per `fma`.
    pub gflops: f64,
    /// Seconds of the fastest timed run.
    pub seconds: f64,
    /// FLOP of one timed run (2 per `fma`).
    pub flops: u64,
    /// The body shape timed.
    pub shape: FmaShape,
    /// How the device rounds `fma` (not fused: 2 FLOP are still counted).
    pub rounding: FmaRounding,
}

impl std::fmt::Display for PeakFma {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let fused = match self.rounding {
            FmaRounding::Fused => "fused",
            FmaRounding::Unfused => "not fused here (a multiply and an add)",
        };
        write!(
            f,
            "{:.1} GFLOP/s ({:.2} GFLOP in {:.4} s, {} accumulators, 2 FLOP per fma; fma is {fused})",
            self.gflops,
            self.flops as f64 / 1e9,
            self.seconds,
            self.shape.label()
        )
    }
}

/// Fills the generated parts of `shaders/probe/fma_peak.wgsl`: the accumulator
/// type, the start values, the straight-line loop body and the final sum.
pub(crate) fn fill_template(source: &str, get: &dyn Fn(&str) -> u32) -> String {
    let (nacc, v4) = (get("NACC"), get("V4") != 0);
    let mut init = String::new();
    let mut body = String::new();
    for k in 0..nacc {
        if v4 {
            let o: Vec<String> = (0..4).map(|j| format!("{:.1}", (4 * k + j) as f32)).collect();
            writeln!(init, "    var a{k} = VT(x) + vec4<f32>({}) * step;", o.join(", ")).unwrap();
        } else {
            writeln!(init, "    var a{k} = x + {:.1} * step;", k as f32).unwrap();
        }
        writeln!(body, "        a{k} = fma(a{k}, m, c);").unwrap();
    }
    let chains: Vec<String> = (0..nacc).map(|k| format!("a{k}")).collect();
    let (ty, sum) = if v4 {
        (
            "alias VT = vec4<f32>;\nfn sum4(t: vec4<f32>) -> f32 {\n    return t.x + t.y + t.z + t.w;\n}",
            format!("sum4({})", chains.join(" + ")),
        )
    } else {
        ("alias VT = f32;", chains.join(" + "))
    };
    source
        .replace("{{TYPE}}", ty)
        .replace("{{INIT}}", init.trim_end())
        .replace("{{BODY}}", body.trim_end())
        .replace("{{SUM}}", &sum)
}

/// Records `repeats` dispatches of `shape` over `n` invocations into one list;
/// returns the list and the output tensor (one value per invocation).
fn record(gpu: &Gpu, shape: FmaShape, n: usize, repeats: usize) -> (CommandList, GpuTensor) {
    let out = gpu.tensor(&[n]);
    let mut words = [0u32; 4];
    words[0] = CHAIN_M.to_bits();
    words[1] = CHAIN_C.to_bits();
    words[2] = CHAIN_STEP.to_bits();
    words[3] = n as u32;
    let params = gpu.uniform(bytemuck::cast_slice(&words));
    let flops = 2 * shape.fmas_per_invocation() * n as u64;
    let mut list = CommandList::new();
    for _ in 0..repeats {
        list.push_kernel(gpu, shape.spec(), vec![(&params).into(), (&out.buffer).into()], n, flops / 2);
    }
    (list, out)
}

/// Runs the chains of `shape` over `n` invocations once and reads back each
/// invocation's sum (for the GPU-vs-CPU test).
pub fn run_fma_chains(gpu: &Gpu, shape: FmaShape, n: usize) -> Result<Vec<f32>> {
    let (list, out) = record(gpu, shape, n, 1);
    gpu.run(&list)?;
    gpu.read(&out)
}

/// CPU twin of [`run_fma_chains`]: the same chains, each step a rounded
/// multiply and a rounded add (lavapipe's `fma`), summed in the kernel's order.
pub fn fma_chains_cpu(shape: FmaShape, n: usize) -> Vec<f32> {
    (0..n)
        .map(|id| {
            let x = id as f32 * CHAIN_STEP;
            let lanes = shape.lanes() as usize;
            let mut acc: Vec<Vec<f32>> = (0..shape.accumulators as usize)
                .map(|k| (0..lanes).map(|j| x + (lanes * k + j) as f32 * CHAIN_STEP).collect())
                .collect();
            for _ in 0..FMA_ITERS {
                for a in acc.iter_mut().flatten() {
                    *a = *a * CHAIN_M + CHAIN_C;
                }
            }
            let mut t = acc[0].clone();
            for a in &acc[1..] {
                for (s, v) in t.iter_mut().zip(a) {
                    *s += v;
                }
            }
            t.iter().skip(1).fold(t[0], |s, v| s + v)
        })
        .collect()
}

/// Seconds of one submission of `list`, waited for.
fn time_run(gpu: &Gpu, list: &CommandList) -> Result<f64> {
    let t = Instant::now();
    gpu.run(list)?;
    Ok(t.elapsed().as_secs_f64())
}

/// Times `shape`: compiled and run once (warm-up, which also sizes the run to
/// about 0.1 s by repeating the dispatch), then the fastest of 7 runs.
pub fn measure_fma(gpu: &Gpu, shape: FmaShape) -> Result<PeakFma> {
    let rounding = fma_rounding(gpu)?;
    let (one, _out) = record(gpu, shape, INVOCATIONS, 1);
    gpu.prepare(&one)?;
    let single = time_run(gpu, &one)?.max(1e-6);
    let repeats = ((TARGET_SECONDS / single).ceil() as usize).clamp(1, MAX_REPEATS);
    let (list, _out) = record(gpu, shape, INVOCATIONS, repeats);
    time_run(gpu, &list)?;
    let mut best = f64::INFINITY;
    for _ in 0..RUNS {
        best = best.min(time_run(gpu, &list)?);
    }
    let flops = 2 * list.total_macs();
    Ok(PeakFma {
        gflops: flops as f64 / best / 1e9,
        seconds: best,
        flops,
        shape,
        rounding,
    })
}

/// The device's fp32 multiply-add peak: [`measure_fma`] of [`PEAK_SHAPE`]
/// (about a second on lavapipe).
pub fn measure_fma_peak(gpu: &Gpu) -> Result<PeakFma> {
    measure_fma(gpu, PEAK_SHAPE)
}

/// Spread between two peak readings above which the device is taken to have
/// been shared (another process took cores) while kernels were timed.
pub const PEAK_SPREAD: f64 = 0.15;

/// The peak to compare kernels timed between two readings, `before` and
/// `after`: the larger, so that ratios to it are not overstated when another
/// process took part of the device during one reading; with a warning when the
/// two differ by more than [`PEAK_SPREAD`].
pub fn bracketing_peak(before: &PeakFma, after: &PeakFma) -> (PeakFma, Option<String>) {
    let (hi, lo) = if before.gflops >= after.gflops {
        (before, after)
    } else {
        (after, before)
    };
    let warning = (lo.gflops < hi.gflops * (1.0 - PEAK_SPREAD)).then(|| {
        format!(
            "FMA peak {:.1} GFLOP/s before the kernels, {:.1} after: the device was shared, timings and ratios are unreliable",
            before.gflops, after.gflops
        )
    });
    (*hi, warning)
}
