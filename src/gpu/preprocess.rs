//! The two directives of shader templates, resolved before the text reaches
//! the driver.
//!
//! Imports: a line `//#import shared/NAME` is replaced by the text of
//! `shaders/shared/NAME.wgsl` ([`expand_imports`]). A kernel names the snippets
//! it uses in its own first lines, so the file says what the kernel is made of.
//!
//! Run-time values: a line `//#opaque_locals` inside a function becomes one
//! `let NAME = opaque(p.NAME, nwg);` (`opaque_f32` for an f32) for every field
//! of the kernel's `struct P`, in order, at the directive's indentation
//! ([`expand_opaque_locals`]): the prologue every training kernel starts with,
//! written once here instead of field by field in each shader.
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

/// Expands every `//#opaque_locals` line of `text` from the fields of the
/// `struct P` the text declares (see the module comment). A directive without
/// such a struct, or a field of another type than u32 or f32, is a programming
/// error in a template and panics.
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
                _ => panic!("//#opaque_locals: field {name} of struct P is {ty}, not u32 or f32"),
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
        .map(|l| l.split("//").next().unwrap_or("").trim().trim_end_matches(','))
        .filter(|l| !l.is_empty())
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
    fn opaque_locals_follow_struct_p() {
        let text = "struct P {\n    n: u32, // count\n    scale: f32,\n}\nfn main() {\n    //#opaque_locals\n    let x = n;\n}\n";
        let got = expand_opaque_locals(text);
        println!("expanded:\n{got}");
        assert!(
            got.contains("    let n = opaque(p.n, nwg);\n    let scale = opaque_f32(p.scale, nwg);\n    let x = n;"),
            "{got}"
        );
        assert_eq!(expand_opaque_locals("fn main() {}\n"), "fn main() {}\n");
    }
}
