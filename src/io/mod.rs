//! Scene, camera, image, checkpoint, depth-map and COLMAP file formats.

pub mod atomic;
pub mod camera;
pub mod checkpoint;
pub mod colmap;
pub mod exr_io;
pub mod image;
pub mod open;
pub mod pair;
pub mod pfm;
pub mod posed;
pub mod safetensors_io;
pub mod scene;
pub mod transforms;
