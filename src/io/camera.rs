//! Placeholder, replaced by the I/O branch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub extrinsic: [[f32; 4]; 4],
    pub intrinsic: [[f32; 3]; 3],
    pub depth_min: f32,
    pub depth_max: f32,
}
