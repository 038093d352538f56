//! The kernel registry: every WGSL file in `shaders/` is a template whose
//! shape parameters are `const` declarations that Rust prepends. Baking shapes
//! as constants lets the driver unroll loops and keep indices in registers.

use std::fmt::Write;

/// One template per file in `shaders/`.
pub struct ShaderTemplate {
    pub name: &'static str,
    pub source: &'static str,
    /// Snippets from `shaders/` placed between the prelude and the template.
    pub includes: &'static [&'static str],
    /// Constants that make a representative instance, used to validate the file.
    pub example: &'static [(&'static str, ConstValue)],
}

macro_rules! template {
    (@inc) => { &[] };
    (@inc $inc:expr) => { $inc };
    ($name:literal, [$($k:literal = $v:expr),* $(,)?] $(, includes = $inc:expr)?) => {
        ShaderTemplate {
            name: $name,
            source: include_str!(concat!("../../shaders/", $name, ".wgsl")),
            includes: template!(@inc $($inc)?),
            example: &[$(($k, $v)),*],
        }
    };
}

/// Prepended to every kernel: index helpers, the two bilinear sampling
/// conventions, PatchMatch parameter layout.
pub static PRELUDE: &str = include_str!("../../shaders/common.wgsl");

/// Snippets a template may include.
pub static SNIPPETS: &[(&str, &str)] = &[
    ("mlp", include_str!("../../shaders/mlp.wgsl")),
    ("warp_source", include_str!("../../shaders/warp_source.wgsl")),
    ("eval_taps", include_str!("../../shaders/eval_taps.wgsl")),
];

use ConstValue::{Bool as B, F32 as F, U32 as U};

/// Every shader of the engine, with an example instantiation.
pub static TEMPLATES: &[ShaderTemplate] = &[
    template!(
        "conv2d",
        [
            "CIN" = U(16),
            "COUT" = U(32),
            "H" = U(20),
            "W" = U(24),
            "OH" = U(10),
            "OW" = U(12),
            "K" = U(5),
            "S" = U(2),
            "P" = U(2),
            "D" = U(1),
            "COB" = U(16),
            "PX" = U(4),
            "RELU" = B(true),
            "IN_HWC" = B(false),
            "OUT_HWC" = B(false),
            "IN_OFF" = U(0),
            "OUT_OFF" = U(0),
            "CIN_A" = U(8)
        ]
    ),
    template!(
        "deconv2d",
        [
            "CIN" = U(8),
            "COUT" = U(8),
            "H" = U(10),
            "W" = U(12),
            "COB" = U(8),
            "RELU" = B(true),
            "IN_OFF" = U(0),
            "OUT_OFF" = U(0)
        ]
    ),
    template!(
        "resize",
        [
            "C" = U(3),
            "IH" = U(7),
            "IW" = U(9),
            "OH" = U(8),
            "OW" = U(16),
            "BILINEAR" = B(true),
            "ACCUMULATE" = B(false),
            "IN_OFF" = U(0)
        ]
    ),
    template!("affine", ["N" = U(100)]),
    template!("refine_output", ["H" = U(8), "W" = U(8)]),
    template!("fma_probe", []),
    template!(
        "pm_hypotheses",
        [
            "H" = U(6),
            "W" = U(8),
            "NS" = U(16),
            "INIT" = B(false),
            "P" = U(16),
            "PD" = U(2),
            "NH" = U(32)
        ]
    ),
    template!(
        "pm_feature_weights",
        ["H" = U(6), "W" = U(8), "C" = U(32), "G" = U(8), "ED" = U(1)],
        includes = &["mlp", "eval_taps"]
    ),
    template!(
        "pm_view_weight",
        ["H" = U(6), "W" = U(8), "C" = U(32), "G" = U(8), "NH" = U(32), "DPI" = U(8)],
        includes = &["mlp", "warp_source"]
    ),
    template!("pm_view_weight_max", ["H" = U(6), "W" = U(8), "NDG" = U(4)]),
    template!(
        "pm_warp_accumulate",
        ["H" = U(6), "W" = U(8), "C" = U(32), "G" = U(8), "NH" = U(32), "DPI" = U(8)],
        includes = &["warp_source"]
    ),
    template!("pm_accumulate", ["H" = U(6), "W" = U(8), "G" = U(8), "NH" = U(32)]),
    template!(
        "pm_similarity",
        ["H" = U(6), "W" = U(8), "G" = U(8), "NH" = U(32), "V" = U(4)],
        includes = &["mlp"]
    ),
    template!(
        "pm_score",
        [
            "H" = U(6),
            "W" = U(8),
            "NH" = U(32),
            "ED" = U(1),
            "SIGMA" = F(0.025),
            "INVERSE" = B(false)
        ],
        includes = &["eval_taps"]
    ),
    template!("pm_confidence", ["H" = U(6), "W" = U(8), "NH" = U(8)]),
    template!(
        "fuse_reproject",
        ["H" = U(6), "W" = U(8), "SH" = U(5), "SW" = U(7), "FIRST" = B(true)]
    ),
    template!("fuse_final", ["H" = U(6), "W" = U(8), "HAS_ACC" = B(true)]),
    template!("synth_render", ["W" = U(32), "H" = U(24), "NPRIM" = U(20)]),
    template!("ddl_output", ["H" = U(8), "W" = U(8)]),
    // ---- training kernels: shapes are run-time parameters (uniform at binding 0) ----
    template!("fill", []),
    template!("reduce_rows", []),
    template!("depth_normalise", []),
    // -- convolution training kernels (src/nn/conv_train.rs) --
    template!("conv2d_pack", []),
    template!(
        "conv2d_train",
        [
            "K" = U(3),
            "S" = U(1),
            "PAD" = U(1),
            "WIN" = U(10),
            "OFF" = U(3),
            "NV" = U(4),
            "NR" = U(6),
            "V4" = B(true),
            "TRANSPOSED" = B(false)
        ]
    ),
    template!(
        "conv2d_bwd_weight",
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
    template!("conv2d_bwd_bias", []),
    // -- BatchNorm, activations, optimizer (src/nn/batchnorm.rs, src/train/adam.rs) --
    template!("batchnorm_stats", []),
    template!("batchnorm_finalize", []),
    template!("batchnorm_train", []),
    template!("batchnorm_bwd_reduce", []),
    template!("batchnorm_bwd_finalize", []),
    template!("batchnorm_bwd", []),
    template!("adam", []),
    // -- DDL output activations and losses (src/train/loss.rs) --
    template!("ddl_output_train", []),
    template!("ddl_output_bwd", []),
    template!("ddl_loss_partials", []),
    template!("ddl_loss_finalize", []),
    template!("ddl_loss_grad", []),
];

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ConstValue {
    U32(u32),
    F32(f32),
    Bool(bool),
}

/// A template plus the constants of one instance: the key of a compiled pipeline.
#[derive(Clone, Debug, PartialEq)]
pub struct KernelSpec {
    pub name: &'static str,
    pub consts: Vec<(&'static str, ConstValue)>,
}

impl KernelSpec {
    pub fn new(name: &'static str) -> Self {
        KernelSpec { name, consts: Vec::new() }
    }
    pub fn u(mut self, k: &'static str, v: usize) -> Self {
        self.consts
            .push((k, ConstValue::U32(u32::try_from(v).expect("shape constant exceeds u32"))));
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
        s.push_str(PRELUDE);
        for inc in t.includes {
            let (_, text) = SNIPPETS.iter().find(|(n, _)| n == inc).expect("unknown shader snippet");
            s.push_str(text);
        }
        let get = |k: &str| self.get_u32(k);
        match self.name {
            "conv2d" => s.push_str(&t.source.replace("{{BODY}}", &super::unroll::conv2d_body(&get))),
            "deconv2d" => s.push_str(
                &t.source
                    .replace("{{PX}}", &super::unroll::DECONV_PX.to_string())
                    .replace("{{BODY}}", &super::unroll::deconv2d_body(&get)),
            ),
            _ => s.push_str(t.source),
        }
        s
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

    /// Cache key: the template name plus the constants, as text.
    pub fn key(&self) -> String {
        let mut s = self.name.to_string();
        for (k, v) in &self.consts {
            write!(s, ";{k}={v:?}").unwrap();
        }
        s
    }
}

pub fn template(name: &str) -> &'static ShaderTemplate {
    TEMPLATES
        .iter()
        .find(|t| t.name == name)
        .unwrap_or_else(|| panic!("no shader template named {name}"))
}

/// Parses and validates WGSL with naga, as wgpu would before compiling it.
pub fn parse_and_validate(source: &str) -> Result<naga::Module, String> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| e.emit_to_string(source))?;
    naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty())
        .validate(&module)
        .map_err(|e| e.emit_to_string(source))?;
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

/// The example instance of every template.
pub fn example_specs() -> Vec<KernelSpec> {
    TEMPLATES
        .iter()
        .map(|t| KernelSpec {
            name: t.name,
            consts: t.example.to_vec(),
        })
        .collect()
}
