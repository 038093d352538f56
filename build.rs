//! Writes the typed list of kernels, `$OUT_DIR/shaders.rs` (one [`Shader`] variant per
//! `shaders/*.wgsl`; the prelude and snippets live in `shaders/shared/`), so recording code
//! names a kernel that exists or does not compile.
//!
//! Sets `cfg(ddlmvs_no_shared)` when `../shared` (the reference tensors, the
//! original checkpoint and the real scenes the tests compare against) is
//! missing outside CI: the tests that need it are then reported as skipped
//! (ignored) instead of passing without checking anything. In CI
//! (`CI=true`) they run and fail on the missing fixture.

fn main() {
    write_shader_list();
    println!("cargo::rustc-check-cfg=cfg(ddlmvs_no_shared)");
    println!("cargo::rerun-if-env-changed=CI");
    let shared = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared");
    println!("cargo::rerun-if-changed={}", shared.display());
    let ci = std::env::var("CI").is_ok_and(|v| v == "true");
    if !shared.is_dir() && !ci {
        println!("cargo::rustc-cfg=ddlmvs_no_shared");
    }
}

/// `conv2d_bwd_weight` → `Conv2dBwdWeight`.
fn camel(name: &str) -> String {
    name.split('_')
        .map(|p| {
            let mut c = p.chars();
            c.next()
                .map(|f| f.to_ascii_uppercase().to_string() + c.as_str())
                .unwrap_or_default()
        })
        .collect()
}

fn write_shader_list() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    println!("cargo::rerun-if-changed={}", dir.display());
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .expect("shaders/ must exist")
        .filter_map(|e| {
            let p = e.ok()?.path();
            let stem = p.file_stem()?.to_str()?.to_string();
            (p.is_file() && p.extension()? == "wgsl").then_some(stem)
        })
        .collect();
    names.sort();
    let mut out = String::from(
        "/// Every kernel in `shaders/` (written by build.rs from the file names).\n\
         #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]\n\
         pub enum Shader {\n",
    );
    for n in &names {
        out += &format!("    /// `shaders/{n}.wgsl`\n    {},\n", camel(n));
    }
    out += "}\n\nimpl Shader {\n    /// All kernels, in file-name order.\n    pub const ALL: &[Shader] = &[\n";
    for n in &names {
        out += &format!("        Shader::{},\n", camel(n));
    }
    out += "    ];\n\n    /// The file stem, which is also the template's name.\n    pub const fn name(self) -> &'static str {\n        match self {\n";
    for n in &names {
        out += &format!("            Shader::{} => \"{n}\",\n", camel(n));
    }
    out += "        }\n    }\n}\n";
    let path = std::path::Path::new(&std::env::var("OUT_DIR").expect("OUT_DIR")).join("shaders.rs");
    std::fs::write(path, out).expect("writing shaders.rs");
}
