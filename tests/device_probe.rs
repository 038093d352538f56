//! The device's fma rounding, which the README's parity discussion relies on.

mod common;
use common::gpu;
use ddlmvs::gpu::probe::{FmaRounding, fma_rounding};

#[test]
fn fma_probe_gives_one_of_the_two_roundings() {
    let g = gpu();
    let r = fma_rounding(&g).expect("fma probe");
    println!("{}: fma is {r:?}", g.adapter_name);
    if g.adapter_name.contains("llvmpipe") {
        // lavapipe lowers fma to a multiply and an add (Mesa 22.3 measured)
        assert_eq!(r, FmaRounding::Unfused, "lavapipe's fma was expected to be unfused");
    }
}
