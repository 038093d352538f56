#![allow(dead_code)]
//! Shared helpers for the integration tests.

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use ddlmvs::gpu::Gpu;

/// One device per test binary (tests in a binary run on threads).
pub fn gpu() -> Arc<Gpu> {
    static GPU: OnceLock<Arc<Gpu>> = OnceLock::new();
    GPU.get_or_init(|| Gpu::new().expect("no GPU adapter: install mesa-vulkan-drivers (lavapipe)")).clone()
}

/// Deterministic pseudo-random numbers in [lo, hi).
pub struct Rng(u64);
impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E3779B97F4A7C15) | 1)
    }
    pub fn next_f32(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.next_f32()
    }
    pub fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.range(lo, hi)).collect()
    }
}

/// Largest absolute difference, and the same relative to the reference's largest magnitude.
pub fn max_diff(a: &[f32], b: &[f32]) -> (f32, f32) {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let d = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    let m = b.iter().map(|x| x.abs()).fold(0f32, f32::max).max(1e-30);
    (d, d / m)
}

/// Share of elements with |a - b| <= tol.
pub fn share_within(a: &[f32], b: &[f32], tol: f32) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let ok = a.iter().zip(b).filter(|(x, y)| (*x - *y).abs() <= tol).count();
    ok as f64 / a.len() as f64
}

/// Path of a fixture under ../shared, or None (test skipped) when it is missing
/// outside CI. In CI a missing fixture fails the test.
pub fn fixture(rel: &str) -> Option<PathBuf> {
    let p = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared")).join(rel);
    if p.exists() {
        return Some(p);
    }
    if std::env::var("CI").map(|v| v == "true").unwrap_or(false) {
        panic!("fixture missing in CI: {}", p.display());
    }
    println!("skipped: fixture {} not found", p.display());
    None
}
