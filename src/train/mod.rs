//! Training of the DDL-MVS refinement head on the GPU (SPEC 7): the losses,
//! the optimizer, the head's training graph and the training loop. The
//! layers' backward passes live beside their forwards in `crate::nn`.

pub mod adam;
pub mod backbone_step;
pub mod cache;
pub mod data;
pub mod full_data;
pub mod full_step;
pub mod full_trainer;
pub mod full_validate;
pub mod head;
pub mod head_cpu;
pub mod init;
pub mod loss;
pub mod pm_loss;
pub mod pseudo;
pub mod state;
/// Charts and JSON lines moved to [`crate::plot`]; re-exported under the old path.
pub use crate::plot;
pub mod rng;
pub mod stage_train;
pub mod stage_train_bwd;
pub mod stage_train_gpu;
pub mod stage_train_gpu_bwd;
pub mod step;
pub mod trainer;
pub mod validate;
pub mod whole;
