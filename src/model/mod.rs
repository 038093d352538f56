//! Model stages: FeatureNet, learned PatchMatch, refinement heads, and the
//! network that strings them together for one reference view.

pub mod ddl_head;
pub mod featurenet;
pub mod head_layers;
pub mod network;
pub mod patchmatch;
pub mod projection;
pub mod refinement;
pub mod tiling;
pub mod view_tiles;
pub mod weights;

pub use network::{HeadKind, NetworkConfig, PatchmatchNet};
pub use weights::Weights;
