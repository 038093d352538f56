//! Every WGSL template, instantiated with its example constants, parses and
//! validates with naga.

use ddlmvs::gpu::registry::{example_specs, parse_and_validate, TEMPLATES};

#[test]
fn every_shader_validates_with_naga() {
    let mut failures = Vec::new();
    for spec in example_specs() {
        if let Err(e) = parse_and_validate(&spec.source()) {
            failures.push(format!("{}: {e}", spec.name));
        }
    }
    let on_disk = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders")).unwrap().count();
    println!("validated {} templates ({} files in shaders/, including prelude and snippets)", TEMPLATES.len(), on_disk);
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}
