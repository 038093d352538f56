//! Named weight tensors and builders that turn them into folded layers,
//! checking every shape against what the network expects.

use std::collections::BTreeMap;

use crate::error::{Error, Result};
use crate::nn::{Conv2d, ConvKind, Mlp};
use crate::tensor::HostTensor;

/// A state dict: tensor name (without `module.`) to host tensor.
#[derive(Clone, Debug, Default)]
pub struct Weights {
    pub tensors: BTreeMap<String, HostTensor>,
}

/// PatchmatchNet's published checkpoint (`params_000007.ckpt`, MIT licence) converted to
/// safetensors by `ddlmvs convert`: `assets/weights/patchmatchnet.safetensors`, compiled into
/// the library (see `assets/weights/README.md`).
pub const BUNDLED_PATCHMATCHNET: &[u8] = include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/weights/patchmatchnet.safetensors"));

/// The name the bundled weights go by in messages and run records.
pub const BUNDLED_PATCHMATCHNET_NAME: &str = "bundled PatchmatchNet weights (params_000007)";

/// Our trained DDL-MVS model: the PatchmatchNet backbone above with the DDL head trained
/// by `ddlmvs train` on synthetic scenes (`assets/weights/ddlmvs.safetensors`, compiled in;
/// how it was made: `assets/weights/README.md`).
pub const BUNDLED_DDL: &[u8] = include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/weights/ddlmvs.safetensors"));

/// The name the bundled DDL-MVS weights go by in messages and run records.
pub const BUNDLED_DDL_NAME: &str = "bundled DDL-MVS weights (ddlmvs.safetensors, trained by ddlmvs)";

impl Weights {
    /// The bundled PatchmatchNet weights ([`BUNDLED_PATCHMATCHNET`]), the default of every
    /// command that takes `--weights`.
    pub fn bundled_patchmatchnet() -> Result<Weights> {
        Self::bundled(BUNDLED_PATCHMATCHNET, "<bundled>/patchmatchnet.safetensors")
    }

    /// Weights from safetensors bytes compiled into the binary, named `name` in errors.
    fn bundled(bytes: &[u8], name: &str) -> Result<Weights> {
        let (sd, _) = crate::io::safetensors_io::parse_safetensors(bytes, std::path::Path::new(name))?;
        Ok(Self::from_pairs(sd.into_vec()))
    }

    /// The bundled DDL-MVS model ([`BUNDLED_DDL`]): backbone and trained DDL head, the
    /// default of `infer --head ddl` when no `--weights` is given.
    pub fn bundled_ddl() -> Result<Weights> {
        Self::bundled(BUNDLED_DDL, "<bundled>/ddlmvs.safetensors")
    }

    /// [`Weights::load`] of `path`, or the bundled PatchmatchNet weights when there is none.
    pub fn load_or_bundled(path: Option<&std::path::Path>) -> Result<Weights> {
        Self::load_for_head(path, None)
    }

    /// [`Weights::load`] of `path`; without one, the bundled weights of `head`: DDL-MVS's
    /// for [`HeadKind::Ddl`], PatchmatchNet's otherwise.
    pub fn load_for_head(path: Option<&std::path::Path>, head: Option<crate::model::HeadKind>) -> Result<Weights> {
        match (path, head) {
            (Some(p), _) => Self::load(p),
            (None, Some(crate::model::HeadKind::Ddl)) => Self::bundled_ddl(),
            (None, _) => Self::bundled_patchmatchnet(),
        }
    }

    /// How [`Weights::load_or_bundled`] names its source: the path, or the bundled weights.
    pub fn source_name(path: Option<&std::path::Path>) -> String {
        Self::source_name_for_head(path, None)
    }

    /// How [`Weights::load_for_head`] names its source.
    pub fn source_name_for_head(path: Option<&std::path::Path>, head: Option<crate::model::HeadKind>) -> String {
        match (path, head) {
            (Some(p), _) => p.display().to_string(),
            (None, Some(crate::model::HeadKind::Ddl)) => BUNDLED_DDL_NAME.to_string(),
            (None, _) => BUNDLED_PATCHMATCHNET_NAME.to_string(),
        }
    }

    /// Reads a PyTorch checkpoint (`.ckpt`, zip) or safetensors file, chosen by
    /// content, and normalises the names.
    pub fn load(path: &std::path::Path) -> Result<Weights> {
        Ok(Self::from_pairs(crate::io::safetensors_io::load_weights(path)?.into_vec()))
    }

    /// Weights from (name, tensor) pairs: `module.` prefixes stripped,
    /// `num_batches_tracked` counters dropped.
    pub fn from_pairs(pairs: impl IntoIterator<Item = (String, HostTensor)>) -> Self {
        let tensors = pairs
            .into_iter()
            .map(|(k, v)| (k.strip_prefix("module.").map(str::to_string).unwrap_or(k), v))
            .filter(|(k, _)| !k.ends_with("num_batches_tracked"))
            .collect();
        Weights { tensors }
    }

    /// Whether a tensor `name` is present.
    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// The tensor `name`, which must have exactly `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&[f32]> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| Error::tensor(name, "missing from the weights file"))?;
        if t.shape != shape {
            return Err(Error::tensor(name, format!("has shape {:?}, expected {:?}", t.shape, shape)));
        }
        if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
            return Err(Error::tensor(name, format!("element {i} is not finite ({})", t.data[i])));
        }
        Ok(&t.data)
    }

    fn bn(&self, prefix: &str, c: usize) -> Result<[&[f32]; 4]> {
        Ok([
            self.get(&format!("{prefix}.weight"), &[c])?,
            self.get(&format!("{prefix}.bias"), &[c])?,
            self.get(&format!("{prefix}.running_mean"), &[c])?,
            self.get(&format!("{prefix}.running_var"), &[c])?,
        ])
    }

    /// `Conv2d` (no bias) + BatchNorm + ReLU under `prefix.conv` / `prefix.bn`.
    pub fn conv_bn_relu(&self, prefix: &str, cin: usize, cout: usize, k: usize, stride: usize) -> Result<Conv2d> {
        let w = self.get(&format!("{prefix}.conv.weight"), &[cout, cin, k, k])?;
        let mut c = Conv2d::new(
            prefix,
            cin,
            cout,
            ConvKind::Conv {
                k,
                stride,
                pad: k / 2,
                dil: 1,
            },
            true,
            w.to_vec(),
            vec![0.0; cout],
        );
        let [g, b, m, v] = self.bn(&format!("{prefix}.bn"), cout)?;
        c.fold_batchnorm(g, b, m, v);
        Ok(c)
    }

    /// A plain `Conv2d` under `prefix.weight` (and `prefix.bias` when `bias`).
    pub fn conv(&self, prefix: &str, cin: usize, cout: usize, kind: ConvKind, bias: bool) -> Result<Conv2d> {
        let k = match kind {
            ConvKind::Conv { k, .. } => k,
            ConvKind::Transposed => 3,
        };
        let w = self.get(&format!("{prefix}.weight"), &[cout, cin, k, k])?;
        let b = if bias {
            self.get(&format!("{prefix}.bias"), &[cout])?.to_vec()
        } else {
            vec![0.0; cout]
        };
        Ok(Conv2d::new(prefix, cin, cout, kind, false, w.to_vec(), b))
    }

    /// `ConvTranspose2d(k3, s2, p1, op1, no bias)` at `prefix.weight` ([in, out, 3, 3]),
    /// followed by the BatchNorm `bn` and ReLU.
    pub fn deconv_bn_relu(&self, prefix: &str, bn: &str, cin: usize, cout: usize) -> Result<Conv2d> {
        let w = self.get(&format!("{prefix}.weight"), &[cin, cout, 3, 3])?;
        let mut weight = vec![0f32; cout * cin * 9];
        for i in 0..cin {
            for o in 0..cout {
                for k in 0..9 {
                    weight[(o * cin + i) * 9 + k] = w[(i * cout + o) * 9 + k];
                }
            }
        }
        let mut c = Conv2d::new(prefix, cin, cout, ConvKind::Transposed, true, weight, vec![0.0; cout]);
        let [g, b, m, v] = self.bn(bn, cout)?;
        c.fold_batchnorm(g, b, m, v);
        Ok(c)
    }

    /// A 1x1x1 Conv3d MLP: `conv0` (G->16) and `conv1` (16->8) with BN, and the
    /// biased 8->1 output layer named `last`.
    pub fn mlp(&self, prefix: &str, groups: usize, last: &str) -> Result<Mlp> {
        let w0 = self.get(&format!("{prefix}.conv0.conv.weight"), &[16, groups, 1, 1, 1])?;
        let bn0 = self.bn(&format!("{prefix}.conv0.bn"), 16)?;
        let w1 = self.get(&format!("{prefix}.conv1.conv.weight"), &[8, 16, 1, 1, 1])?;
        let bn1 = self.bn(&format!("{prefix}.conv1.bn"), 8)?;
        let w2 = self.get(&format!("{prefix}.{last}.weight"), &[1, 8, 1, 1, 1])?;
        let b2 = self.get(&format!("{prefix}.{last}.bias"), &[1])?;
        Ok(Mlp::fold(groups, w0, bn0, w1, bn1, w2, b2[0]))
    }
}
