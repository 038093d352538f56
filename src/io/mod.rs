//! Scene, camera, image, checkpoint and depth-map file formats.

pub mod atomic;
pub mod camera;
pub mod checkpoint;
pub mod exr_io;
pub mod image;
pub mod pair;
pub mod pfm;
pub mod safetensors_io;
pub mod scene;
