//! PyTorch's default initialisation of the DDL head's parameters, and the list of
//! the tensors the head trains (names and shapes of the DDL-MVS state dict, SPEC 4
//! and 4.2).
//!
//! The random bits come from [`Rng`] and cannot equal torch's generator; the
//! distributions are torch's:
//! * `Conv2d.weight` [cout, cin, k, k]: `kaiming_uniform_(a = √5)`, which is
//!   U(−b, b) with b = gain·√3/√fan_in, gain = √(2/(1+a²)) = √(1/3), so b = 1/√fan_in,
//!   fan_in = cin·k·k;
//! * `Conv2d.bias`: U(−1/√fan_in, 1/√fan_in) with the weight's fan_in;
//! * `ConvTranspose2d.weight` [cin, cout, k, k]: the same, but torch takes fan_in from
//!   dimension 1 of the weight, i.e. fan_in = cout·k·k;
//! * `BatchNorm2d`: weight 1, bias 0, running_mean 0, running_var 1.

use crate::io::checkpoint::StateDict;
use crate::model::ddl_head::HEAD_LAYERS;
use crate::tensor::HostTensor;
use crate::train::rng::Rng;

/// The prefix every head tensor carries in the DDL-MVS state dict (`HEAD_MODULE` and a dot).
pub const HEAD_PREFIX: &str = "upsample_net.";

/// What a head tensor is, which decides its initialisation and whether it is trained.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TensorRole {
    /// A convolution or transposed-convolution weight.
    Weight,
    /// A convolution bias.
    Bias,
    /// BatchNorm scale (γ).
    BnWeight,
    /// BatchNorm shift (β).
    BnBias,
    /// BatchNorm running mean (updated by the forward pass, not by the optimizer).
    RunningMean,
    /// BatchNorm running variance (updated by the forward pass, not by the optimizer).
    RunningVar,
}

impl TensorRole {
    /// True for the tensors the optimizer updates (everything but running statistics).
    pub fn is_learnable(self) -> bool {
        !matches!(self, TensorRole::RunningMean | TensorRole::RunningVar)
    }
}

/// True for a BatchNorm module name: `bn`, or `bn` followed by digits (`bn16`, `bn32`, `bn64`).
fn is_bn_module(module: &str) -> bool {
    module
        .strip_prefix("bn")
        .is_some_and(|rest| rest.chars().all(|c| c.is_ascii_digit()))
}

/// True for a transposed-convolution module name: `deconv` or `mlpdeconv*`.
fn is_transposed_module(module: &str) -> bool {
    module == "deconv" || module.starts_with("mlpdeconv")
}

/// Split `a.b.c.leaf` into (`c`, `leaf`): the module owning the tensor and the tensor's own name.
fn module_and_leaf(name: &str) -> (&str, &str) {
    let mut parts = name.rsplit('.');
    let leaf = parts.next().unwrap_or("");
    let module = parts.next().unwrap_or("");
    (module, leaf)
}

/// The role of a tensor, decided from its PyTorch name, or `None` for a name that
/// is not a convolution or BatchNorm tensor.
pub fn role_of(name: &str) -> Option<TensorRole> {
    let (module, leaf) = module_and_leaf(name);
    if is_bn_module(module) {
        return match leaf {
            "weight" => Some(TensorRole::BnWeight),
            "bias" => Some(TensorRole::BnBias),
            "running_mean" => Some(TensorRole::RunningMean),
            "running_var" => Some(TensorRole::RunningVar),
            _ => None,
        };
    }
    match leaf {
        "weight" => Some(TensorRole::Weight),
        "bias" => Some(TensorRole::Bias),
        _ => None,
    }
}

/// True when `name` is the weight of a ConvTranspose2d (`deconv.weight`, `mlpdeconv*.weight`),
/// whose layout is [cin, cout, k, k].
pub fn is_transposed_weight(name: &str) -> bool {
    let (module, leaf) = module_and_leaf(name);
    leaf == "weight" && is_transposed_module(module)
}

/// PyTorch's fan_in of a convolution weight: `shape[1]·k·k` for both layouts
/// ([cout, cin, k, k] and the transposed [cin, cout, k, k], where torch also reads dim 1).
pub fn conv_fan_in(shape: &[usize]) -> usize {
    assert!(
        shape.len() >= 2,
        "a convolution weight has at least 2 dimensions, got shape {shape:?}"
    );
    shape[1..].iter().product()
}

/// `n` values drawn from U(−bound, bound).
pub fn uniform_symmetric(n: usize, bound: f32, rng: &mut Rng) -> Vec<f32> {
    (0..n).map(|_| rng.range_f32(-bound, bound)).collect()
}

/// The fan_in of the weight beside a convolution bias, looked up in [`head_tensors`].
fn bias_fan_in(bias_name: &str) -> usize {
    let stem = bias_name.strip_suffix("bias").unwrap_or(bias_name);
    let weight_name = format!("{stem}weight");
    let shape = head_tensors()
        .into_iter()
        .find(|(n, _, _)| *n == weight_name)
        .map(|(_, s, _)| s)
        .unwrap_or_else(|| {
            panic!(
                "init_tensor: conv bias `{bias_name}` has no weight `{weight_name}` among the \
                 head's tensors, so its fan_in is unknown (use uniform_symmetric with 1/sqrt(fan_in))"
            )
        });
    conv_fan_in(&shape)
}

/// PyTorch's default initial values of the tensor `name` with `shape` (the role is
/// decided from the name, see [`role_of`]). Panics, naming the tensor, for a name
/// that is neither a convolution nor a BatchNorm tensor, for a weight that is not
/// 4-D, and for a conv bias whose weight is not one of [`head_tensors`].
pub fn init_tensor(name: &str, shape: &[usize], rng: &mut Rng) -> Vec<f32> {
    let n: usize = shape.iter().product();
    let role = role_of(name).unwrap_or_else(|| panic!("init_tensor: cannot tell what `{name}` is from its name"));
    match role {
        TensorRole::Weight => {
            assert!(shape.len() == 4, "init_tensor: weight `{name}` should be 4-D, got shape {shape:?}");
            let bound = 1.0 / (conv_fan_in(shape) as f32).sqrt();
            uniform_symmetric(n, bound, rng)
        }
        TensorRole::Bias => {
            let bound = 1.0 / (bias_fan_in(name) as f32).sqrt();
            uniform_symmetric(n, bound, rng)
        }
        TensorRole::BnWeight | TensorRole::RunningVar => vec![1.0; n],
        TensorRole::BnBias | TensorRole::RunningMean => vec![0.0; n],
    }
}

/// Push the four tensors of a BatchNorm2d(`c`) named `bn` (with the prefix).
fn push_bn(out: &mut Vec<(String, Vec<usize>, TensorRole)>, bn: &str, c: usize) {
    for (leaf, role) in [
        ("weight", TensorRole::BnWeight),
        ("bias", TensorRole::BnBias),
        ("running_mean", TensorRole::RunningMean),
        ("running_var", TensorRole::RunningVar),
    ] {
        out.push((format!("{bn}.{leaf}"), vec![c], role));
    }
}

/// Every tensor the DDL head uses, with its shape and role, in the order of
/// [`HEAD_LAYERS`]: per layer its weight, then its BatchNorm's four tensors or its
/// bias. That is the front end (`conv0`, `conv1`, `conv2`, `deconv` + `bn`), then
/// the U-Net (`mlpconv0..6`, `mlpdeconv6` + `bn64`, `mlpdeconv4` + `bn32`,
/// `mlpdeconv3` + `bn16`, `mlpconvOut`). Names carry the `upsample_net.` prefix.
/// The unused `conv3`/`res` of the state dict are not listed.
pub fn head_tensors() -> Vec<(String, Vec<usize>, TensorRole)> {
    let mut t = Vec::new();
    for l in &HEAD_LAYERS {
        t.push((l.weight_name(), l.weight_shape().to_vec(), TensorRole::Weight));
        if let Some(bn) = l.bn_module() {
            push_bn(&mut t, &bn, l.cout);
        }
        if let Some(bias) = l.bias_name() {
            t.push((bias, vec![l.cout], TensorRole::Bias));
        }
    }
    t
}

/// The head's tensors freshly initialised (PyTorch defaults), in [`head_tensors`] order.
pub fn init_head(rng: &mut Rng) -> StateDict {
    head_tensors()
        .into_iter()
        .map(|(name, shape, _)| {
            let data = init_tensor(&name, &shape, rng);
            (name, HostTensor::new(shape, data))
        })
        .collect()
}
