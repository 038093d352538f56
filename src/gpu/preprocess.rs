//! The two directives of shader templates, resolved before the text reaches
//! the driver.
//!
//! Imports: a line `//#import shared/NAME` is replaced by the text of
//! `shaders/shared/NAME.wgsl` ([`expand_imports`]). A kernel names the snippets
//! it uses in its own first lines, so the file says what the kernel is made of.
//!
//! Run-time values: a line `//#opaque_locals` inside a function becomes one
//! `let NAME = opaque(p.NAME, nwg);` (`opaque_f32` for an f32) for every field
//! scalar (u32 or f32) field of the kernel's `struct P`, in order, at the
//! directive's indentation ([`expand_opaque_locals`]): the prologue every
//! training kernel starts with, written once here instead of field by field in
//! each shader. Other fields (an `array<vec4<f32>, 3>` of matrix rows) are
//! read as `p.NAME`; they steer no loop or branch. A line may hold several
//! fields.
//!
//! Bindings: a line `//#bindings uniform p: P; read a, b; read_write c` becomes
//! one `@group(0) @binding(i) var<…> NAME: TYPE;` per name, numbered in order
//! after the bindings already declared above it (by an imported snippet, say)
//! ([`expand_bindings`]). A group is `uniform`, `read` or `read_write` and its
//! names; a storage name without `: TYPE` is an `array<f32>`. The numbers are
//! the order the Rust side passes its buffers in, so none is written by hand.
//!
//! Entry point: a line `//#entry` opens the kernel's `fn main` (workgroups of
//! 64, the invocation and workgroup-count builtins) and, when the text declares
//! a `struct P`, reads its run-time values (`//#opaque_locals`, below);
//! `//#entry i < n` adds the per-item prologue `let live = linear_id(..) < n;
//! let i = clamped_id(.., n);` ([`expand_entry`]). The kernel closes the
//! function with its own `}`.
//!
//! Compile-time selection: lines between `//#if COND` and `//#else` /
//! `//#endif` are kept or dropped by the kernel's constants ([`resolve`]).
//!
//! Why: an `if (V4)` on a WGSL `const` is folded by the driver only after it
//! has inlined both branches. lavapipe inlines every helper call first, so
//! dead branches full of calls made pipeline creation 10x slower (3.6 s
//! against 0.36 s for one training convolution). Dropping them from the text
//! gives the same code for the branch that runs, hence the same bits.
//!
//! `COND` is `NAME`, `!NAME` or `NAME OP N` with OP one of `> >= < <= == !=`
//! and N an unsigned integer; NAME is a constant of the kernel (a bool counts
//! as 0 or 1). Blocks nest. A malformed directive or an unknown name is a
//! programming error in a template and panics with the line.

/// Replaces every `//#import PATH` line of `text` by the text of the snippet
/// `snippet(PATH)` (PATH as `shared/mlp`), its own imports expanded in turn.
/// A snippet comes in once per kernel: a second import of it adds nothing. An
/// unknown snippet is a programming error in a template and panics with the line.
pub fn expand_imports(text: &str, snippet: &dyn Fn(&str) -> Option<&'static str>) -> String {
    let mut out = String::with_capacity(text.len());
    import_into(&mut out, text, snippet, &mut Vec::new());
    out
}

fn import_into(out: &mut String, text: &str, snippet: &dyn Fn(&str) -> Option<&'static str>, seen: &mut Vec<String>) {
    for (n, line) in text.lines().enumerate() {
        let Some(path) = line.trim_start().strip_prefix("//#import ").map(str::trim) else {
            out.push_str(line);
            out.push('\n');
            continue;
        };
        if seen.iter().any(|s| s == path) {
            continue;
        }
        seen.push(path.to_string());
        let body = snippet(path).unwrap_or_else(|| panic!("shader line {}: `{line}`: no snippet shaders/{path}.wgsl", n + 1));
        import_into(out, body, snippet, seen);
    }
}

/// Expands every `//#bindings` line of `text` (see the module comment). A
/// malformed directive is a programming error in a template and panics with it.
pub fn expand_bindings(text: &str) -> String {
    if !text.contains("//#bindings") {
        return text.to_string();
    }
    let mut out = String::with_capacity(text.len() + 256);
    let mut next = 0u32;
    for line in text.lines() {
        let Some(spec) = line.trim_start().strip_prefix("//#bindings ") else {
            next = next.max(next_binding(line));
            out.push_str(line);
            out.push('\n');
            continue;
        };
        for group in spec.split(';').map(str::trim).filter(|g| !g.is_empty()) {
            let (kind, names) = group
                .split_once(' ')
                .unwrap_or_else(|| panic!("`{line}`: `{group}` names no binding"));
            let space = match kind {
                "uniform" => "uniform",
                "read" => "storage, read",
                "read_write" => "storage, read_write",
                _ => panic!("`{line}`: `{kind}` is not uniform, read or read_write"),
            };
            for item in split_top_level(names) {
                let (name, ty) = match item.split_once(':') {
                    Some((n, t)) => (n.trim(), t.trim()),
                    None if kind != "uniform" => (item, "array<f32>"),
                    None => panic!("`{line}`: the uniform `{item}` needs a type"),
                };
                out.push_str(&format!("@group(0) @binding({next}) var<{space}> {name}: {ty};\n"));
                next += 1;
            }
        }
    }
    out
}

/// The binding after the highest `@binding(n)` in `text` (0 for none).
pub fn next_binding(text: &str) -> u32 {
    text.match_indices("@binding(")
        .filter_map(|(i, m)| {
            let rest = &text[i + m.len()..];
            rest[..rest.find(')')?].trim().parse::<u32>().ok()
        })
        .max()
        .map_or(0, |b| b + 1)
}

/// `text` split at the commas outside `<…>`, each part trimmed.
fn split_top_level(text: &str) -> Vec<&str> {
    let (mut parts, mut depth, mut start) = (Vec::new(), 0i32, 0);
    for (i, ch) in text.char_indices() {
        match ch {
            '<' => depth += 1,
            '>' => depth -= 1,
            ',' if depth == 0 => {
                parts.push(text[start..i].trim());
                start = i + 1;
            }
            _ => {}
        }
    }
    parts.push(text[start..].trim());
    parts.into_iter().filter(|p| !p.is_empty()).collect()
}

/// Expands every `//#entry [ID < N]` line of `text` into the kernel's entry
/// point header (see the module comment). A malformed directive is a
/// programming error in a template and panics.
pub fn expand_entry(text: &str) -> String {
    if !text.contains("//#entry") {
        return text.to_string();
    }
    let has_params = text.lines().any(|l| l.trim_start().starts_with("struct P {"));
    let mut out = String::with_capacity(text.len() + 256);
    for line in text.lines() {
        let Some(spec) = line.trim().strip_prefix("//#entry") else {
            out.push_str(line);
            out.push('\n');
            continue;
        };
        out.push_str("@compute @workgroup_size(64)\n");
        out.push_str("fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {\n");
        if has_params {
            out.push_str("    //#opaque_locals\n");
        }
        let spec = spec.trim();
        if !spec.is_empty() {
            let (id, n) = spec
                .split_once('<')
                .map(|(i, n)| (i.trim(), n.trim()))
                .filter(|(i, n)| !i.is_empty() && !n.is_empty())
                .unwrap_or_else(|| panic!("`{line}`: write `//#entry` or `//#entry ID < COUNT`"));
            out.push_str(&format!(
                "    let live = linear_id(gid, nwg) < {n};\n    let {id} = clamped_id(gid, nwg, {n});\n"
            ));
        }
    }
    out
}

/// Expands every `//#opaque_locals` line of `text` from the fields of the
/// `struct P` the text declares (see the module comment); fields of other
/// types than u32 and f32 get no local. A directive without such a struct is a
/// programming error in a template and panics.
pub fn expand_opaque_locals(text: &str) -> String {
    if !text.contains("//#opaque_locals") {
        return text.to_string();
    }
    let fields = struct_fields(text, "P").unwrap_or_else(|| panic!("//#opaque_locals: the kernel declares no `struct P`"));
    let mut out = String::with_capacity(text.len() + 40 * fields.len());
    for line in text.lines() {
        if line.trim() != "//#opaque_locals" {
            out.push_str(line);
            out.push('\n');
            continue;
        }
        let indent = &line[..line.len() - line.trim_start().len()];
        for (name, ty) in &fields {
            let f = match ty.as_str() {
                "u32" => "opaque",
                "f32" => "opaque_f32",
                _ => continue,
            };
            out.push_str(&format!("{indent}let {name} = {f}(p.{name}, nwg);\n"));
        }
    }
    out
}

/// The `(name, type)` fields of `struct NAME { .. }` in `text`, comments dropped.
fn struct_fields(text: &str, name: &str) -> Option<Vec<(String, String)>> {
    let start = text.find(&format!("struct {name} {{"))?;
    let body = &text[start..];
    let body = &body[body.find('{')? + 1..body.find('}')?];
    let fields = body
        .lines()
        .flat_map(|l| split_top_level(l.split("//").next().unwrap_or("")))
        .filter_map(|l| l.split_once(':').map(|(n, t)| (n.trim().to_string(), t.trim().to_string())))
        .collect();
    Some(fields)
}

/// Resolves the `//#if` blocks of `text` with `value(name)` (None: unknown).
pub fn resolve(text: &str, value: &dyn Fn(&str) -> Option<u32>) -> String {
    let mut out = String::with_capacity(text.len());
    // per open block: (this branch kept, some enclosing branch dropped)
    let mut stack: Vec<(bool, bool)> = Vec::new();
    let dropped = |stack: &[(bool, bool)]| stack.last().is_some_and(|(keep, outer)| !keep || *outer);
    for (n, line) in text.lines().enumerate() {
        let t = line.trim_start();
        if let Some(cond) = t.strip_prefix("//#if ") {
            let outer = dropped(&stack);
            let keep = eval(cond.trim(), value).unwrap_or_else(|e| panic!("shader line {}: `{t}`: {e}", n + 1));
            stack.push((keep, outer));
        } else if t.starts_with("//#else") {
            let top = stack
                .last_mut()
                .unwrap_or_else(|| panic!("shader line {}: //#else without //#if", n + 1));
            top.0 = !top.0;
        } else if t.starts_with("//#endif") {
            stack
                .pop()
                .unwrap_or_else(|| panic!("shader line {}: //#endif without //#if", n + 1));
        } else if !dropped(&stack) {
            out.push_str(line);
            out.push('\n');
        }
    }
    assert!(stack.is_empty(), "shader: {} //#if without //#endif", stack.len());
    out
}

fn eval(cond: &str, value: &dyn Fn(&str) -> Option<u32>) -> Result<bool, String> {
    let get = |name: &str| value(name).ok_or_else(|| format!("unknown constant {name}"));
    let parts: Vec<&str> = cond.split_whitespace().collect();
    match parts.as_slice() {
        [name] => match name.strip_prefix('!') {
            Some(n) => Ok(get(n)? == 0),
            None => Ok(get(name)? != 0),
        },
        [name, op, num] => {
            let (a, b) = (get(name)?, num.parse::<u32>().map_err(|e| format!("{num}: {e}"))?);
            match *op {
                ">" => Ok(a > b),
                ">=" => Ok(a >= b),
                "<" => Ok(a < b),
                "<=" => Ok(a <= b),
                "==" => Ok(a == b),
                "!=" => Ok(a != b),
                _ => Err(format!("unknown operator {op}")),
            }
        }
        _ => Err("expected NAME, !NAME or NAME OP N".into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn consts(name: &str) -> Option<u32> {
        match name {
            "V4" => Some(1),
            "K" => Some(3),
            _ => None,
        }
    }

    #[test]
    fn keeps_the_branch_the_constants_select() {
        let text = "a\n//#if V4\nb\n//#if K > 3\nc\n//#else\nd\n//#endif\n//#else\ne\n//#endif\n//#if !V4\nf\n//#endif\ng\n";
        let got = resolve(text, &consts);
        println!("{got:?}");
        assert_eq!(got, "a\nb\nd\ng\n");
    }

    fn snippets(path: &str) -> Option<&'static str> {
        match path {
            "shared/a" => Some("a1\n//#import shared/b\na2\n"),
            "shared/b" => Some("b\n"),
            _ => None,
        }
    }

    #[test]
    fn imports_come_in_place_and_once() {
        let text = "//#import shared/a\n//#import shared/b\nmain\n  //#import shared/a\nend\n";
        assert_eq!(expand_imports(text, &snippets), "a1\nb\na2\nmain\nend\n");
    }

    #[test]
    #[should_panic(expected = "no snippet shaders/shared/nope.wgsl")]
    fn unknown_snippets_are_programming_errors() {
        expand_imports("//#import shared/nope\n", &snippets);
    }

    #[test]
    #[should_panic(expected = "unknown constant NOPE")]
    fn unknown_names_are_programming_errors() {
        resolve("//#if NOPE\nx\n//#endif\n", &consts);
    }

    #[test]
    fn bindings_are_numbered_in_order_after_those_above() {
        let text = "@group(0) @binding(1) var<uniform> w: vec4<f32>; // from a snippet\n\
                    //#bindings uniform p: P; read a, m: array<vec4<f32>, 4u * G>; read_write out\nfn main() {}\n";
        let got = expand_bindings(text);
        println!("{got}");
        assert_eq!(
            got,
            "@group(0) @binding(1) var<uniform> w: vec4<f32>; // from a snippet\n\
             @group(0) @binding(2) var<uniform> p: P;\n\
             @group(0) @binding(3) var<storage, read> a: array<f32>;\n\
             @group(0) @binding(4) var<storage, read> m: array<vec4<f32>, 4u * G>;\n\
             @group(0) @binding(5) var<storage, read_write> out: array<f32>;\nfn main() {}\n"
        );
    }

    #[test]
    #[should_panic(expected = "is not uniform, read or read_write")]
    fn unknown_binding_kinds_are_programming_errors() {
        expand_bindings("//#bindings storage x\n");
    }

    #[test]
    fn next_binding_follows_the_highest() {
        assert_eq!(next_binding("@binding(0) x @binding( 3 ) y @binding(1)"), 4);
        assert_eq!(next_binding("no bindings"), 0);
    }

    #[test]
    fn entry_opens_main_with_the_item_prologue() {
        let text = "struct P {\n    n: u32,\n}\n//#entry i < n\n    x[i] = 1.0;\n}\n";
        let got = expand_opaque_locals(&expand_entry(text));
        println!("expanded:\n{got}");
        assert!(got.contains("@compute @workgroup_size(64)\nfn main("), "{got}");
        assert!(
            got.contains("    let n = opaque(p.n, nwg);\n    let live = linear_id(gid, nwg) < n;\n    let i = clamped_id(gid, nwg, n);\n    x[i] = 1.0;"),
            "{got}"
        );
        let plain = expand_entry("//#entry\n    x[0] = 1.0;\n}\n");
        assert!(!plain.contains("opaque") && !plain.contains("live"), "{plain}");
    }

    #[test]
    #[should_panic(expected = "//#entry ID < COUNT")]
    fn malformed_entries_are_programming_errors() {
        expand_entry("//#entry i <\n");
    }

    #[test]
    fn opaque_locals_follow_struct_p() {
        let text = "struct P {\n    n: u32, // count, of items\n    scale: f32,\n    w: u32, h: u32,\n}\nfn main() {\n    //#opaque_locals\n    let x = n;\n}\n";
        let got = expand_opaque_locals(text);
        println!("expanded:\n{got}");
        assert!(
            got.contains("    let n = opaque(p.n, nwg);\n    let scale = opaque_f32(p.scale, nwg);\n    let w = opaque(p.w, nwg);\n    let h = opaque(p.h, nwg);\n    let x = n;"),
            "{got}"
        );
        assert_eq!(
            split_top_level(" a: u32, rows: array<vec4<f32>, 3>,"),
            ["a: u32", "rows: array<vec4<f32>, 3>"]
        );
        assert_eq!(expand_opaque_locals("fn main() {}\n"), "fn main() {}\n");
    }
}
