//! Scene, camera, image, checkpoint and depth-map file formats.
pub mod camera;
