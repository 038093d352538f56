//! The whole DDL-MVS network's tensors for end-to-end training (issue 19):
//! which tensors of a state dict the optimiser updates and which are
//! BatchNorm running statistics, read from the names. [`HeadParams`] holds
//! them on the device in the same flat layout as the head's, so one Adam
//! dispatch updates every learnable tensor of the network.
//!
//! [`HeadParams`]: crate::train::head::HeadParams

use crate::error::{Error, Result};
use crate::io::checkpoint::StateDict;
use crate::train::init::{TensorRole, role_of};

/// Every tensor of the network's state dict `sd` as (name, shape, role), in
/// the file's order; `num_batches_tracked` counters (integers, kept by the
/// caller) are left out. A name that is neither a convolution nor a
/// BatchNorm tensor is an error naming it.
pub fn network_tensors(sd: &StateDict) -> Result<Vec<(String, Vec<usize>, TensorRole)>> {
    sd.iter()
        .filter(|(name, _)| !name.ends_with(".num_batches_tracked"))
        .map(|(name, t)| {
            let role = role_of(name).ok_or_else(|| {
                Error::tensor(
                    name,
                    "is neither a convolution nor a BatchNorm tensor: the whole network's layout does not know it",
                )
            })?;
            Ok((name.to_string(), t.shape.clone(), role))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::HostTensor;

    #[test]
    fn roles_come_from_the_names_and_unknown_names_are_refused() {
        let mut sd = StateDict::new();
        let t = |n: usize| HostTensor::new(vec![n], vec![0.0; n]);
        sd.insert("feature.conv0.conv.weight", t(4));
        sd.insert("feature.conv0.bn.running_var", t(2));
        sd.insert("feature.conv0.bn.num_batches_tracked", t(1));
        let got = network_tensors(&sd).unwrap();
        let roles: Vec<_> = got.iter().map(|(n, _, r)| (n.as_str(), *r)).collect();
        println!("{roles:?}");
        assert_eq!(
            roles,
            [
                ("feature.conv0.conv.weight", TensorRole::Weight),
                ("feature.conv0.bn.running_var", TensorRole::RunningVar)
            ]
        );
        sd.insert("feature.scale", t(1));
        let e = network_tensors(&sd).unwrap_err().to_string();
        println!("{e}");
        assert!(e.contains("feature.scale"));
    }
}
