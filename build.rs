//! Writes the typed list of kernels, `$OUT_DIR/shaders.rs`: one [`Shader`] variant per
//! kernel file `shaders/<folder>/<name>.wgsl` (folders by use: infer, train, fusion, synth,
//! probe), with its text, and the table of the snippets in `shaders/shared/` that a kernel
//! imports with `//#import shared/<name>` (the prelude `shared/common.wgsl` is prepended to
//! every kernel instead). Recording code names a kernel that exists or does not compile.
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

/// One `.wgsl` file under `shaders/`: its folder and its stem.
struct WgslFile {
    folder: String,
    stem: String,
}

impl WgslFile {
    /// `train/conv2d_train`: the path under `shaders/` without the extension.
    fn path(&self) -> String {
        format!("{}/{}", self.folder, self.stem)
    }
    /// The expression that embeds the file's text.
    fn include(&self) -> String {
        format!(
            "include_str!(concat!(env!(\"CARGO_MANIFEST_DIR\"), \"/shaders/{}.wgsl\"))",
            self.path()
        )
    }
}

/// The `.wgsl` files of every folder of `shaders/`, sorted by stem; a file directly in
/// `shaders/` is an error.
fn wgsl_files(dir: &std::path::Path) -> Vec<WgslFile> {
    let mut files = Vec::new();
    let mut folders: Vec<std::path::PathBuf> = std::fs::read_dir(dir)
        .expect("shaders/ must exist")
        .map(|e| e.expect("reading shaders/").path())
        .inspect(|p| {
            assert!(
                p.is_dir() || p.extension().is_none_or(|x| x != "wgsl"),
                "{}: kernels live in a folder of shaders/",
                p.display()
            )
        })
        .filter(|p| p.is_dir())
        .collect();
    folders.sort();
    for folder in folders {
        println!("cargo::rerun-if-changed={}", folder.display());
        let name = folder.file_name().and_then(|n| n.to_str()).expect("folder name").to_string();
        for e in std::fs::read_dir(&folder).expect("reading a shader folder") {
            let p = e.expect("reading a shader folder").path();
            if p.is_file() && p.extension().is_some_and(|x| x == "wgsl") {
                let stem = p.file_stem().and_then(|s| s.to_str()).expect("file name").to_string();
                files.push(WgslFile {
                    folder: name.clone(),
                    stem,
                });
            }
        }
    }
    files.sort_by(|a, b| a.stem.cmp(&b.stem).then(a.folder.cmp(&b.folder)));
    files
}

/// The enum, its list and its `const fn`s (name, path, text).
fn shader_enum(kernels: &[&WgslFile]) -> String {
    let mut out = String::from(
        "/// Every kernel in `shaders/<folder>/` (written by build.rs from the file names).\n\
         #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]\n\
         pub enum Shader {\n",
    );
    for k in kernels {
        out += &format!("    /// `shaders/{}.wgsl`\n    {},\n", k.path(), camel(&k.stem));
    }
    out += "}\n\nimpl Shader {\n    /// All kernels, in file-name order.\n    pub const ALL: &[Shader] = &[\n";
    for k in kernels {
        out += &format!("        Shader::{},\n", camel(&k.stem));
    }
    out += "    ];\n";
    out += &const_fn("The file stem, which is also the template's name.", "name", kernels, |k| {
        format!("\"{}\"", k.stem)
    });
    out += &const_fn(
        "The file under `shaders/`, without `.wgsl` (`train/conv2d_train`).",
        "path",
        kernels,
        |k| format!("\"{}\"", k.path()),
    );
    out += &const_fn("The template's text, as the file holds it.", "source", kernels, WgslFile::include);
    out + "}\n"
}

/// `pub const fn NAME(self) -> &'static str`, one `value` per kernel.
fn const_fn(doc: &str, name: &str, kernels: &[&WgslFile], value: impl Fn(&WgslFile) -> String) -> String {
    let mut out = format!("\n    /// {doc}\n    pub const fn {name}(self) -> &'static str {{\n        match self {{\n");
    for k in kernels {
        out += &format!("            Shader::{} => {},\n", camel(&k.stem), value(k));
    }
    out + "        }\n    }\n"
}

/// The importable snippets: `("shared/mlp", text)`.
fn snippet_table(snippets: &[&WgslFile]) -> String {
    let mut out = String::from(
        "\n/// The snippets of `shaders/shared/` a kernel imports (`//#import shared/NAME`), by path.\n\
         pub static SNIPPETS: &[(&str, &str)] = &[\n",
    );
    for s in snippets {
        out += &format!("    (\"{}\", {}),\n", s.path(), s.include());
    }
    out + "];\n"
}

fn write_shader_list() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    println!("cargo::rerun-if-changed={}", dir.display());
    let files = wgsl_files(&dir);
    let (shared, kernels): (Vec<&WgslFile>, Vec<&WgslFile>) = files.iter().partition(|f| f.folder == "shared");
    let snippets: Vec<&WgslFile> = shared.into_iter().filter(|f| f.stem != "common").collect();
    for w in kernels.windows(2) {
        // the stem is the kernel's identity (its template name and its variant)
        assert!(
            w[0].stem != w[1].stem,
            "two kernels named {}: {} and {}",
            w[0].stem,
            w[0].path(),
            w[1].path()
        );
    }
    let out = shader_enum(&kernels) + &snippet_table(&snippets);
    let path = std::path::Path::new(&std::env::var("OUT_DIR").expect("OUT_DIR")).join("shaders.rs");
    std::fs::write(path, out).expect("writing shaders.rs");
}
