//! The kernel registry: every WGSL file in `shaders/<folder>/` is a template whose
//! shape parameters are `const` declarations that Rust prepends. Baking the
//! values that set loop trip counts and array sizes (channel counts, kernel
//! sizes, unroll factors, flags) lets the driver unroll loops and keep arrays
//! in registers. Values that change with the image (sizes, plane offsets) are
//! read at run time instead: a template lists them ([`ShaderTemplate::runtime`]),
//! [`KernelSpec::source`] declares them as private variables set from a
//! uniform block at the top of `main`, and they stay out of the pipeline key,
//! so one pipeline serves every image size. A template names the snippets of
//! `shaders/shared/` it uses in its own text, one `//#import shared/NAME` line
//! each (resolved by [`super::preprocess::expand_imports`]).

use std::fmt::Write;
use std::sync::atomic::{AtomicBool, Ordering};

/// One template per kernel file in `shaders/<folder>/`.
pub struct ShaderTemplate {
    pub name: &'static str,
    /// The file's text; its `//#import` lines name the snippets it uses.
    pub source: &'static str,
    /// Constants that make a representative instance, used to validate the file.
    pub example: &'static [(&'static str, ConstValue)],
    /// Values read at run time from a uniform block (image sizes, plane
    /// offsets): plain names, set by the recording code, and derived ones,
    /// `"NAME = expression"` of the others and the constants, computed at the
    /// top of `main`. One pipeline then serves every image size.
    pub runtime: &'static [&'static str],
}

impl ShaderTemplate {
    /// The run-time values the recording code sets, in block order.
    pub fn runtime_names(&self) -> impl Iterator<Item = &'static str> {
        self.runtime.iter().filter(|r| !r.contains('=')).copied()
    }
    /// The derived run-time values: (name, WGSL expression).
    pub fn derived(&self) -> impl Iterator<Item = (&'static str, &'static str)> {
        self.runtime
            .iter()
            .filter_map(|r| r.split_once('='))
            .map(|(n, e)| (n.trim(), e.trim()))
    }
}

/// `template!(Kernel, [baked constants], runtime = [run-time values], derived = ["N = expr"])`:
/// every constant and run-time value with its example value, each name written once; the
/// run-time values in the order of their uniform block. `template!(Kernel, image_plane,
/// [baked constants])` is the common form of the kernels over one image plane.
macro_rules! template {
    ($shader:ident, [$($k:literal = $v:expr),* $(,)?]
        $(, runtime = [$($rk:literal = $rv:expr),* $(,)?])?
        $(, derived = [$($d:literal),* $(,)?])? $(,)?) => {
        ShaderTemplate {
            name: Shader::$shader.name(),
            source: Shader::$shader.source(),
            example: &[$($(($rk, $rv),)*)? $(($k, $v)),*],
            runtime: &[$($($rk,)*)? $($($d,)*)?],
        }
    };
    // The form of the PatchMatch and fusion kernels: run-time `H` and `W` (example 6 x 8)
    // and `HW = H * W`.
    ($shader:ident, image_plane, [$($k:literal = $v:expr),* $(,)?]) => {
        template!($shader, [$($k = $v),*], runtime = ["H" = U(6), "W" = U(8)], derived = ["HW = H * W"])
    };
}

/// Prepended to every kernel: index helpers, the two bilinear sampling
/// conventions, PatchMatch parameter layout.
pub static PRELUDE: &str = include_str!("../../shaders/shared/common.wgsl");

include!(concat!(env!("OUT_DIR"), "/shaders.rs"));

use ConstValue::{Bool as B, F32 as F, U32 as U};

/// Every shader of the engine, with an example instantiation.
pub static TEMPLATES: &[ShaderTemplate] = &[
    template!(
        Conv2d,
        [
            "K" = U(5),
            "S" = U(2),
            "D" = U(1),
            "COB" = U(16),
            "PX" = U(4),
            "SG" = B(true),
            "ACC" = B(false)
        ],
        runtime = [
            "CIN" = U(16),
            "NCI" = U(16),
            "CI0" = U(0),
            "COUT" = U(32),
            "H" = U(20),
            "W" = U(24),
            "OH" = U(10),
            "OW" = U(12),
            "P" = U(2),
            "DIL" = U(1),
            "IN_OFF" = U(0),
            "IN_CS" = U(480),
            "IN_XS" = U(1),
            "OUT_OFF" = U(0),
            "OUT_CS" = U(1),
            "OUT_XS" = U(32),
            "FLAGS" = U(1)
        ],
        derived = ["NXG = (OW + PX - 1u) / PX"]
    ),
    template!(
        Deconv2d,
        ["COB" = U(8), "PX" = U(2), "SG" = B(true)],
        runtime = [
            "CIN" = U(8),
            "COUT" = U(8),
            "H" = U(10),
            "W" = U(12),
            "IN_OFF" = U(0),
            "OUT_OFF" = U(0),
            "FLAGS" = U(1)
        ],
        derived = ["OH = 2u * H", "OW = 2u * W", "XG = (W + PX - 1u) / PX"]
    ),
    template!(
        Resize,
        ["C" = U(3), "BILINEAR" = B(true), "ACCUMULATE" = B(false)],
        runtime = ["IN_OFF" = U(0), "IH" = U(7), "IW" = U(9), "OH" = U(8), "OW" = U(16)]
    ),
    template!(Affine, [], runtime = ["N" = U(100)]),
    template!(RefineOutput, [], runtime = ["H" = U(8), "W" = U(8)]),
    template!(FmaProbe, []),
    template!(FmaPeak, ["NACC" = U(8), "V4" = B(true), "ITERS" = U(16)]),
    template!(
        PmHypotheses,
        image_plane,
        ["NS" = U(16), "INIT" = B(false), "P" = U(16), "PD" = U(2), "NH" = U(32)]
    ),
    template!(
        PmFeatureWeights,
        ["G" = U(8)],
        runtime = ["H" = U(6), "W" = U(8), "C" = U(32), "ED" = U(1)],
        derived = ["HW = H * W", "C4 = C / 4u", "CG4 = C / 4u / G"]
    ),
    template!(
        PmViewWeight,
        ["C" = U(32), "G" = U(8), "NH" = U(32), "DPI" = U(8)],
        runtime = ["H" = U(6), "W" = U(8), "SH" = U(5), "SW" = U(9)],
        derived = ["HW = H * W"]
    ),
    template!(PmViewWeightMax, image_plane, ["NDG" = U(4)]),
    template!(
        PmWarpAccumulate,
        ["C" = U(32), "G" = U(8), "NH" = U(32), "DPI" = U(8)],
        runtime = ["H" = U(6), "W" = U(8), "SH" = U(5), "SW" = U(9)],
        derived = ["HW = H * W"]
    ),
    template!(PmAccumulate, image_plane, ["G" = U(8), "NH" = U(32)]),
    template!(PmSimilarity, image_plane, ["G" = U(8), "NH" = U(32), "V" = U(4)]),
    template!(
        PmScore,
        image_plane,
        ["NH" = U(32), "ED" = U(1), "SIGMA" = F(0.025), "INVERSE" = B(false)]
    ),
    template!(PmConfidence, image_plane, ["NH" = U(8)]),
    template!(
        FuseReproject,
        ["FIRST" = B(true)],
        runtime = ["H" = U(6), "W" = U(8), "SH" = U(5), "SW" = U(7)],
        derived = ["HW = H * W"]
    ),
    template!(FuseFinal, image_plane, ["HAS_ACC" = B(true)]),
    template!(SynthRender, ["W" = U(32), "H" = U(24), "NPRIM" = U(20)]),
    template!(DdlOutput, [], runtime = ["H" = U(8), "W" = U(8)], derived = ["N = H * W"]),
    template!(
        CopyRect,
        [],
        runtime = [
            "C" = U(2),
            "RH" = U(3),
            "RW" = U(4),
            "SW" = U(9),
            "SHW" = U(63),
            "SY" = U(1),
            "SX" = U(2),
            "DW" = U(5),
            "DHW" = U(20),
            "DY" = U(0),
            "DX" = U(1),
            "SRC_OFF" = U(0),
            "DST_OFF" = U(0)
        ],
        derived = ["N = C * RH * RW"]
    ),
    // ---- training kernels: shapes are run-time parameters (uniform at binding 0) ----
    template!(Fill, []),
    template!(ReduceRows, []),
    template!(DepthNormalise, []),
    // -- convolution training kernels (src/nn/conv_train.rs) --
    template!(Conv2dPack, []),
    template!(
        Conv2dTrain,
        [
            "K" = U(3),
            "S" = U(1),
            "PAD" = U(1),
            "WIN" = U(10),
            "OFF" = U(3),
            "NV" = U(4),
            "NR" = U(6),
            "V4" = B(true),
            "TRANSPOSED" = B(false),
            "SG" = B(true)
        ]
    ),
    template!(
        Conv2dBwdWeight,
        [
            "K" = U(5),
            "S" = U(2),
            "PAD" = U(2),
            "WIN" = U(19),
            "OFF" = U(2),
            "NV" = U(6),
            "R" = U(4),
            "GB" = U(16),
            "V4" = B(true)
        ]
    ),
    template!(Conv2dBwdBias, []),
    // -- BatchNorm, activations, optimizer (src/nn/batchnorm.rs, src/train/adam.rs) --
    template!(BatchnormStats, []),
    template!(BatchnormFinalize, []),
    template!(BatchnormTrain, []),
    template!(BatchnormBwdReduce, []),
    template!(BatchnormBwdFinalize, []),
    template!(BatchnormBwd, []),
    template!(Adam, []),
    // -- DDL output activations and losses (src/train/loss.rs) --
    template!(DdlOutputTrain, []),
    template!(DdlOutputBwd, []),
    template!(DdlLossPartials, []),
    template!(DdlLossFinalize, []),
    template!(DdlLossGrad, []),
    template!(PmDepthLossPartials, []),
    template!(PmDepthLossGrad, []),
    // -- PatchMatch training backward (src/nn/patchmatch_train.rs) --
    template!(PmRegressBwd, []),
    template!(PmCorrelationBwd, []),
    template!(PmWarpTrain, []),
    template!(PmWarpKeys, []),
    template!(TapCount, []),
    template!(TapScan, []),
    template!(TapPlace, []),
    template!(TapBucketSort, []),
    template!(TapGather, []),
    template!(PmSampleKeys, []),
    template!(PmAggregateBwd, []),
    template!(PmPropagationBwd, []),
    template!(PmFeatureWeightsBwd, []),
    template!(PmViewWeightBwd, []),
    template!(PmViewCorrBwd, []),
    template!(PmCorrTrain, []),
    template!(PmFeatureCorr, []),
    template!(PmViewWeightTrain, []),
    // -- the PatchMatch MLPs' sigmoid in training (src/nn/mlp_train.rs) --
    template!(MlpSigmoid, []),
    template!(Upsample2Bwd, []),
    template!(ConvDilatedFwd, []),
    template!(ConvDilatedBwdData, []),
    template!(ConvDilatedBwdWeight, []),
];

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ConstValue {
    U32(u32),
    F32(f32),
    Bool(bool),
}

/// When set, run-time shape values are baked in as constants again (one
/// pipeline per shape, as before issue 12). For benchmarks that compare the
/// two forms in one process; read when a [`KernelSpec`] is made.
static BAKE_SHAPES: AtomicBool = AtomicBool::new(false);

/// Makes kernel specs created from now on bake their run-time shape values
/// (`true`) or read them from their uniform block (`false`, the default).
/// For benchmarks only.
pub fn set_bake_shapes(bake: bool) {
    BAKE_SHAPES.store(bake, Ordering::SeqCst);
}

/// A template plus the constants of one instance: the key of a compiled pipeline.
/// Values the template lists as run-time ([`ShaderTemplate::runtime`]) are kept
/// apart in `dims`: they are not part of the key, and the kernel reads them
/// from a uniform block bound after the template's own bindings
/// ([`super::Gpu::dims_uniform`]).
#[derive(Clone, Debug, PartialEq)]
pub struct KernelSpec {
    pub name: &'static str,
    pub consts: Vec<(&'static str, ConstValue)>,
    /// Run-time shape values (image sizes, plane offsets), by name.
    pub dims: Vec<(&'static str, u32)>,
    /// Bake `dims` in as constants (see [`set_bake_shapes`]).
    pub bake: bool,
}

impl KernelSpec {
    pub fn new(shader: Shader) -> Self {
        KernelSpec {
            name: shader.name(),
            consts: Vec::new(),
            dims: Vec::new(),
            bake: BAKE_SHAPES.load(Ordering::SeqCst),
        }
    }
    /// The plane's height and width, `H` and `W`.
    pub fn plane(self, h: usize, w: usize) -> Self {
        self.u("H", h).u("W", w)
    }
    /// An integer value: a run-time shape value when the template lists `k`
    /// as one, else a constant.
    pub fn u(mut self, k: &'static str, v: usize) -> Self {
        let v = u32::try_from(v).expect("shape constant exceeds u32");
        if template(self.name).runtime_names().any(|n| n == k) {
            self.dims.push((k, v));
        } else {
            self.consts.push((k, ConstValue::U32(v)));
        }
        self
    }
    pub fn f(mut self, k: &'static str, v: f32) -> Self {
        self.consts.push((k, ConstValue::F32(v)));
        self
    }
    pub fn b(mut self, k: &'static str, v: bool) -> Self {
        self.consts.push((k, ConstValue::Bool(v)));
        self
    }

    /// The run-time values in the template's order; panics when one is
    /// missing (a programming error in the recording code).
    pub fn dims_words(&self) -> Vec<u32> {
        template(self.name)
            .runtime_names()
            .map(|n| {
                self.dims
                    .iter()
                    .find(|(k, _)| *k == n)
                    .map(|(_, v)| *v)
                    .unwrap_or_else(|| panic!("kernel {}: run-time value {n} missing", self.name))
            })
            .collect()
    }

    /// Whether the template reads run-time values (a uniform block, made by
    /// [`super::Gpu::dims_uniform`], bound after its own bindings).
    pub fn has_runtime_values(&self) -> bool {
        !template(self.name).runtime.is_empty()
    }

    /// The full WGSL text of this instance.
    pub fn source(&self) -> String {
        let t = template(self.name);
        let mut s = String::new();
        for (k, v) in &self.consts {
            match v {
                ConstValue::U32(x) => writeln!(s, "const {k}: u32 = {x}u;"),
                // `{:?}` prints enough digits to round-trip an f32 exactly.
                ConstValue::F32(x) => writeln!(s, "const {k}: f32 = {x:?};"),
                ConstValue::Bool(x) => writeln!(s, "const {k}: bool = {x};"),
            }
            .unwrap();
        }
        let text = super::preprocess::expand_imports(t.source, &snippet);
        let text = super::preprocess::expand_opaque_locals(&super::preprocess::expand_entry(&super::preprocess::expand_bindings(&text)));
        let body = super::preprocess::resolve(&self.template_body(&text), &|n| self.const_u32(n));
        let main_prologue = self.write_runtime_decls(t, &mut s, &body);
        s.push_str(PRELUDE);
        s.push_str(&inject_prologue(&body, &main_prologue));
        s
    }

    /// The lane-index argument of `main` for kernels that share loads across
    /// a subgroup (constant SG), else nothing.
    fn sg_arg(&self) -> &'static str {
        if self.get_u32("SG") != 0 {
            ", @builtin(subgroup_invocation_id) sgl: u32"
        } else {
            ""
        }
    }

    /// The template text (its imports expanded) with its generated parts filled in.
    fn template_body(&self, text: &str) -> String {
        let get = |k: &str| self.get_u32(k);
        match self.name {
            "conv2d_train" => text
                .replace("{{SG_ARG}}", self.sg_arg())
                .replace("{{LANE}}", if self.get_u32("SG") != 0 { "sgl" } else { "0u" })
                .replace("{{LOAD_WK_SG}}", &super::unroll::conv_train_weights_sg(&get)),
            "conv2d" => text
                .replace("{{SG_ARG}}", self.sg_arg())
                .replace("{{BODY}}", &super::unroll::conv2d_body(&get)),
            "deconv2d" => text
                .replace("{{SG_ARG}}", self.sg_arg())
                .replace("{{BODY}}", &super::unroll::deconv2d_body(&get)),
            "fma_peak" => super::peak::fill_template(text, &get),
            _ => text.to_string(),
        }
    }

    /// Declares the run-time values: the uniform block (binding after the
    /// template's last) and, unless baked, one private variable per value,
    /// which the returned prologue sets at the top of `main`.
    fn write_runtime_decls(&self, t: &ShaderTemplate, s: &mut String, body: &str) -> String {
        let mut prologue = String::new();
        if t.runtime.is_empty() {
            return prologue;
        }
        let binding = super::preprocess::next_binding(body);
        writeln!(s, "struct Dims {{").unwrap();
        for n in t.runtime_names() {
            writeln!(s, "    {n}: u32,").unwrap();
        }
        writeln!(s, "}}").unwrap();
        writeln!(s, "@group(0) @binding({binding}) var<uniform> dims: Dims;").unwrap();
        let words = if self.bake { self.dims_words() } else { Vec::new() };
        for (i, n) in t.runtime_names().enumerate() {
            if self.bake {
                writeln!(s, "const {n}: u32 = {}u;", words[i]).unwrap();
            } else {
                writeln!(s, "var<private> {n}: u32;").unwrap();
                // through `opaque`, so that lavapipe does not inline the value
                // into a variant compiled at each dispatch (see common.wgsl)
                writeln!(prologue, "    {n} = opaque(dims.{n}, nwg);").unwrap();
            }
        }
        for (n, expr) in t.derived() {
            if self.bake {
                writeln!(s, "const {n}: u32 = {expr};").unwrap();
            } else {
                writeln!(s, "var<private> {n}: u32;").unwrap();
                writeln!(prologue, "    {n} = {expr};").unwrap();
            }
        }
        prologue
    }

    /// An integer or bool constant (a bool as 0 or 1), if the kernel has it.
    pub fn const_u32(&self, k: &str) -> Option<u32> {
        match self.consts.iter().find(|(n, _)| *n == k).map(|(_, v)| *v) {
            Some(ConstValue::U32(v)) => Some(v),
            Some(ConstValue::Bool(b)) => Some(b as u32),
            _ => None,
        }
    }

    /// An integer (or boolean) constant of this instance; panics when absent,
    /// which is a programming error in the recording code.
    pub fn get_u32(&self, k: &str) -> u32 {
        match self.consts.iter().find(|(n, _)| *n == k).map(|(_, v)| *v) {
            Some(ConstValue::U32(v)) => v,
            Some(ConstValue::Bool(b)) => b as u32,
            _ => panic!("kernel {}: integer constant {k} missing", self.name),
        }
    }

    /// Cache key: the template name plus the constants, as text (plus the
    /// run-time values when they are baked).
    pub fn key(&self) -> String {
        let mut s = self.name.to_string();
        for (k, v) in &self.consts {
            write!(s, ";{k}={v:?}").unwrap();
        }
        if self.bake {
            for (k, v) in &self.dims {
                write!(s, ";{k}={v}").unwrap();
            }
        }
        s
    }
}

/// The text of the snippet at `path` (`shared/mlp`), for `//#import` lines.
pub fn snippet(path: &str) -> Option<&'static str> {
    SNIPPETS.iter().find(|(p, _)| *p == path).map(|(_, text)| *text)
}

/// Places `prologue` at the top of the body of `fn main`.
fn inject_prologue(body: &str, prologue: &str) -> String {
    if prologue.is_empty() {
        return body.to_string();
    }
    let at = body
        .find("fn main(")
        .and_then(|m| body[m..].find('{').map(|b| m + b + 1))
        .expect("template without fn main");
    format!("{}\n{prologue}{}", &body[..at], &body[at..])
}

/// The typed name of a template (every template has one; `tests/shaders_validate.rs`).
pub fn shader_named(name: &str) -> Shader {
    *Shader::ALL
        .iter()
        .find(|s| s.name() == name)
        .unwrap_or_else(|| panic!("no shaders/<folder>/{name}.wgsl"))
}

pub fn template(name: &str) -> &'static ShaderTemplate {
    TEMPLATES
        .iter()
        .find(|t| t.name == name)
        .unwrap_or_else(|| panic!("no shader template named {name}"))
}

/// naga's validator with the capabilities the kernels may use: subgroup
/// operations, in the variants chosen only where the device has them
/// ([`super::Gpu::subgroups`]).
pub fn validator() -> naga::valid::Validator {
    let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::SUBGROUP);
    v.subgroup_stages(naga::valid::ShaderStages::COMPUTE)
        .subgroup_operations(naga::valid::SubgroupOperationSet::all());
    v
}

/// Parses and validates WGSL with naga, as wgpu would before compiling it.
pub fn parse_and_validate(source: &str) -> Result<naga::Module, String> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| e.emit_to_string(source))?;
    validator().validate(&module).map_err(|e| e.emit_to_string(source))?;
    Ok(module)
}

/// Bind-group-0 layout entries read off the module's resource declarations
/// (storage read / read-write, uniform), in binding order.
pub fn binding_layout(module: &naga::Module) -> Vec<wgpu::BindGroupLayoutEntry> {
    let mut entries: Vec<wgpu::BindGroupLayoutEntry> = module
        .global_variables
        .iter()
        .filter_map(|(_, var)| {
            let rb = var.binding.as_ref()?;
            let ty = match var.space {
                naga::AddressSpace::Uniform => wgpu::BufferBindingType::Uniform,
                naga::AddressSpace::Storage { access } => wgpu::BufferBindingType::Storage {
                    read_only: !access.contains(naga::StorageAccess::STORE),
                },
                _ => return None,
            };
            Some(wgpu::BindGroupLayoutEntry {
                binding: rb.binding,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
        })
        .collect();
    entries.sort_by_key(|e| e.binding);
    entries
}

/// Size in bytes of the WGSL struct `name` in the example instance of `shader`, by naga's
/// layout rules; `None` when the kernel declares no such struct. Host-side uniform structs
/// are checked against it.
pub fn wgsl_struct_size(shader: Shader, name: &str) -> Option<u32> {
    let spec = example_specs().into_iter().find(|s| s.name == shader.name())?;
    let module = naga::front::wgsl::parse_str(&spec.source()).ok()?;
    let ty = module.types.iter().find(|(_, t)| t.name.as_deref() == Some(name))?.1;
    Some(ty.inner.size(module.to_ctx()))
}

/// The example instance of every template.
pub fn example_specs() -> Vec<KernelSpec> {
    TEMPLATES
        .iter()
        .map(|t| {
            t.example.iter().fold(KernelSpec::new(shader_named(t.name)), |k, &(n, v)| match v {
                ConstValue::U32(x) => k.u(n, x as usize),
                ConstValue::F32(x) => k.f(n, x),
                ConstValue::Bool(x) => k.b(n, x),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resize(ih: usize, iw: usize, bake: bool) -> KernelSpec {
        let s = KernelSpec {
            bake,
            ..KernelSpec::new(Shader::Resize)
        };
        s.u("IN_OFF", 0)
            .u("C", 3)
            .u("IH", ih)
            .u("IW", iw)
            .u("OH", 2 * ih)
            .u("OW", 2 * iw)
            .b("BILINEAR", true)
            .b("ACCUMULATE", false)
    }

    #[test]
    fn run_time_values_stay_out_of_the_key_and_the_source() {
        let (a, b) = (resize(6, 8, false), resize(60, 80, false));
        assert_eq!(a.key(), b.key());
        assert_eq!(a.source(), b.source());
        assert_eq!(a.dims_words(), vec![0, 6, 8, 12, 16], "block order: the template's");
        let src = a.source();
        assert!(
            src.contains("@group(0) @binding(2) var<uniform> dims: Dims;"),
            "after bindings 0, 1"
        );
        let main = src.find("fn main(").unwrap();
        assert!(
            src[main..].contains("{\n    IN_OFF = opaque(dims.IN_OFF, nwg);"),
            "set at the top of main, opaque to the driver"
        );
        // baked: one key per size, the values as constants
        let (c, d) = (resize(6, 8, true), resize(60, 80, true));
        assert_ne!(c.key(), d.key());
        assert!(c.source().contains("const IH: u32 = 6u;"));
        parse_and_validate(&a.source()).unwrap();
        parse_and_validate(&c.source()).unwrap();
    }
}
