//! Sets `cfg(ddlmvs_no_shared)` when `../shared` (the reference tensors, the
//! original checkpoint and the real scenes the tests compare against) is
//! missing outside CI: the tests that need it are then reported as skipped
//! (ignored) instead of passing without checking anything. In CI
//! (`CI=true`) they run and fail on the missing fixture.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(ddlmvs_no_shared)");
    println!("cargo::rerun-if-env-changed=CI");
    let shared = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared");
    println!("cargo::rerun-if-changed={}", shared.display());
    let ci = std::env::var("CI").is_ok_and(|v| v == "true");
    if !shared.is_dir() && !ci {
        println!("cargo::rustc-cfg=ddlmvs_no_shared");
    }
}
