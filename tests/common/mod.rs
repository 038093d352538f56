#![allow(dead_code)]
//! Shared helpers for the integration tests.

pub mod clouds;
pub mod fdiff;
pub mod full_step;
pub mod pinhole;
pub mod pm_train;
pub mod torch;
pub mod train_layers;

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use ddlmvs::gpu::Gpu;

/// One device per test binary (tests in a binary run on threads).
pub fn gpu() -> Arc<Gpu> {
    static GPU: OnceLock<Arc<Gpu>> = OnceLock::new();
    GPU.get_or_init(|| {
        let gpu = Gpu::new().expect("no GPU adapter: install mesa-vulkan-drivers (lavapipe)");
        check_backend(&gpu.adapter_name);
        gpu
    })
    .clone()
}

/// The figures and time limits of the tests are set on Vulkan (lavapipe in CI).
/// Without a Vulkan driver wgpu falls back to llvmpipe's OpenGL backend, which
/// runs the suite several times slower with other rounding: in CI that is an
/// error, elsewhere a warning.
fn check_backend(adapter: &str) {
    if !adapter.contains("(Gl,") {
        return;
    }
    let msg = format!(
        "the tests run on the OpenGL backend ({adapter}): install a Vulkan driver \
         (`apt-get install mesa-vulkan-drivers`, or `source scripts/env.sh && ensure_lavapipe`)"
    );
    if ci() {
        panic!("{msg}");
    }
    eprintln!("warning: {msg}");
}

/// Whether the tests run in CI (`CI=true`).
pub fn ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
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
    if ci() {
        panic!("fixture missing in CI: {}", p.display());
    }
    println!("skipped: fixture {} not found", p.display());
    None
}

/// Issue 3's tolerance rule for DDL maps, printing every figure: depth-like
/// maps (`depth`, `mu0`, `mu1`, PatchMatch depths) on >= 99.5 % of pixels within
/// 0.1 % of the depth range `range`; `sigma*` (metric) compared as sigma / R,
/// `pi0`, `edge`, `confidence` within 1e-3 -- on every pixel when `strict`, else
/// on >= 99.5 % of them (whole model: a pixel whose PatchMatch depth moved moves
/// its head outputs too); `mode_mask` agreeing on >= 99.5 %. Returns the names
/// out of tolerance.
/// `relaxed` lowers the required share for the named maps (documented at the call).
pub fn ddl_check(
    what: &str,
    got: &[(&str, &[f32])],
    want: &dyn Fn(&str) -> Vec<f32>,
    range: f32,
    strict: bool,
    relaxed: &[(&str, f64)],
) -> Vec<String> {
    let mut fails = Vec::new();
    for (k, g) in got {
        let w = want(k);
        let (abs, _) = max_diff(g, &w);
        let depth_like = *k == "depth" || k.starts_with("mu") || k.ends_with(".depth");
        let need = relaxed.iter().find(|(n, _)| n == k).map(|(_, v)| *v).unwrap_or(0.995);
        let ok = if depth_like {
            let tol = 1e-3 * range;
            let s = share_within(g, &w, tol);
            println!(
                "{what} {k}: {:.3} % of pixels within 0.1 % of the depth range ({tol:.4}); tolerance >= 99.5 %; max |diff| {abs:.4}",
                100.0 * s
            );
            s >= 0.995
        } else if *k == "mode_mask" {
            let s = share_within(g, &w, 0.0);
            let m0 = g.iter().filter(|v| **v > 0.5).count() as f64 / g.len() as f64;
            println!(
                "{what} {k}: agreement {:.3} % (tolerance >= 99.5 %); mode 0 chosen on {:.2} % of pixels",
                100.0 * s,
                100.0 * m0
            );
            s >= 0.995
        } else {
            let scale = if k.starts_with("sigma") { range } else { 1.0 };
            let gs: Vec<f32> = g.iter().map(|v| v / scale).collect();
            let ws: Vec<f32> = w.iter().map(|v| v / scale).collect();
            let s = share_within(&gs, &ws, 1e-3);
            let s2 = share_within(&gs, &ws, 1e-2);
            let unit = if scale != 1.0 {
                format!(" (metric sigma / R, R = {range})")
            } else {
                String::new()
            };
            let rule = if strict {
                "everywhere".to_string()
            } else {
                format!("on >= {:.1} %", 100.0 * need)
            };
            println!(
                "{what} {k}{unit}: max |diff| {:.3e}, {:.3} % of pixels within 1e-3 ({:.3} % within 1e-2); tolerance 1e-3 {rule}",
                abs / scale,
                100.0 * s,
                100.0 * s2
            );
            if strict { abs / scale <= 1e-3 } else { s >= need }
        };
        if !ok {
            fails.push(k.to_string());
        }
    }
    fails
}

/// Cosine similarity of two tensors (1 when both are zero), in f64.
pub fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0f64, 0f64, 0f64);
    for (x, y) in a.iter().zip(b) {
        ab += *x as f64 * *y as f64;
        aa += *x as f64 * *x as f64;
        bb += *y as f64 * *y as f64;
    }
    if aa == 0.0 && bb == 0.0 {
        1.0
    } else {
        ab / (aa.sqrt() * bb.sqrt()).max(1e-300)
    }
}

/// Issue 9's gradient rule: >= 99.5 % of elements within 1e-3 of the
/// reference tensor's largest magnitude, and cosine similarity >= 0.9999.
/// Prints the figures (`what` names the reference in the message).
pub fn gradient_rule(name: &str, got: &[f32], want: &[f32], what: &str) -> bool {
    assert_eq!(got.len(), want.len(), "{name}: lengths differ");
    let m = want.iter().fold(0f32, |a, v| a.max(v.abs()));
    let s = share_within(got, want, 1e-3 * m.max(1e-30));
    let c = cosine(got, want);
    let (abs, rel) = max_diff(got, want);
    let ok = s >= 0.995 && c >= 0.9999;
    println!(
        "{}{name}: {:.3} % within 1e-3 x max |{what}| ({m:.3e}), cosine {c:.7}, max |diff| {abs:.3e} ({rel:.2e} of max); tolerance 99.5 %, 0.9999",
        if ok { "" } else { "FAIL " },
        100.0 * s
    );
    ok
}

/// An empty folder under the system's temp dir, unique to this process and `tag`.
#[allow(dead_code)]
pub fn fresh_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddlmvs-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// View `v`'s camera in a reference tensor file of the original PyTorch code
/// (`intrinsics` [V, 3, 3], `extrinsics` [V, 4, 4], `depth_min`, `depth_max`).
pub fn reference_camera(r: &std::collections::BTreeMap<String, ddlmvs::HostTensor>, v: usize) -> ddlmvs::io::camera::Camera {
    let k = &r["intrinsics"].data[v * 9..v * 9 + 9];
    let e = &r["extrinsics"].data[v * 16..v * 16 + 16];
    ddlmvs::io::camera::Camera {
        intrinsic: [[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]],
        extrinsic: [
            [e[0], e[1], e[2], e[3]],
            [e[4], e[5], e[6], e[7]],
            [e[8], e[9], e[10], e[11]],
            [e[12], e[13], e[14], e[15]],
        ],
        depth_min: r["depth_min"].data[0],
        depth_max: r["depth_max"].data[0],
    }
}

/// The head's chosen mode per pixel, as the original picks it: 1 where
/// `pi0 / sigma0 > (1 - pi0) / sigma1` (mode 0), else 0.
pub fn chosen_mode(pi0: &[f32], sigma0: &[f32], sigma1: &[f32]) -> Vec<f32> {
    (0..pi0.len())
        .map(|i| {
            if pi0[i] / sigma0[i] > (1.0 - pi0[i]) / sigma1[i] {
                1.0
            } else {
                0.0
            }
        })
        .collect()
}

/// A reference tensor file under ../shared (see [`fixture`] for a missing one).
pub fn reference_file(rel: &str) -> Option<ddlmvs::io::checkpoint::StateDict> {
    let path = fixture(rel)?;
    Some(ddlmvs::io::safetensors_io::load_safetensors(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
}

/// Several reference tensor files, or None when one is missing (skipped).
pub fn reference_files<const N: usize>(rel: [&str; N]) -> Option<[ddlmvs::io::checkpoint::StateDict; N]> {
    let files: Option<Vec<_>> = rel.iter().map(|r| reference_file(r)).collect();
    files.map(|f| f.try_into().unwrap_or_else(|_| unreachable!("N files")))
}

/// A tensor of a reference file, flat.
pub fn ref_tensor(sd: &ddlmvs::io::checkpoint::StateDict, name: &str) -> Vec<f32> {
    sd.get(name)
        .unwrap_or_else(|| panic!("reference tensor {name} missing"))
        .data
        .clone()
}
