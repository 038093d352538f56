//! `pair.txt` view-selection files (SPEC §1.1).
//!
//! Line 1: number of views `M`; then per view a line with the reference id and a line
//! `n id_1 score_1 ... id_n score_n` (best first). Scores are validated as numbers but
//! not returned. Blank lines are skipped. Reference views with `n = 0` are kept (with
//! no sources): the caller decides whether to drop them.

use std::collections::HashSet;
use std::path::Path;

use crate::error::{Error, Result};

/// `(reference id, source ids best first)` per view, in file order.
pub type Pairs = Vec<(u32, Vec<u32>)>;

/// The text of a `pair.txt`: per reference its id, then its sources with their scores, best
/// first. `decimals` fixes the scores' digits; `None` writes the shortest text that reads back
/// as the same f64.
pub fn pair_text(pairs: &[(u32, Vec<(u32, f64)>)], decimals: Option<usize>) -> String {
    let mut s = format!("{}\n", pairs.len());
    for (r, srcs) in pairs {
        s.push_str(&format!("{r}\n{}", srcs.len()));
        for (j, score) in srcs {
            match decimals {
                Some(d) => s.push_str(&format!(" {j} {score:.d$}")),
                None => s.push_str(&format!(" {j} {score:?}")),
            }
        }
        s.push('\n');
    }
    s
}

/// `pairs` with every score 1 (for pair files rewritten from [`Pairs`], which keep no scores).
pub fn unit_scores(pairs: &Pairs) -> Vec<(u32, Vec<(u32, f64)>)> {
    pairs.iter().map(|(r, s)| (*r, s.iter().map(|&j| (j, 1.0)).collect())).collect()
}

/// Upper bound on the declared view count, so a hostile header cannot make us reserve memory.
const MAX_VIEWS: usize = 10_000_000;

pub fn read_pair_file(path: &Path) -> Result<Pairs> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let text = String::from_utf8(bytes).map_err(|e| Error::format(path, None, format!("not UTF-8 text: {e}")))?;
    parse_pair_str(&text, path)
}

fn parse_id(path: &Path, line: usize, tok: &str, what: &str) -> Result<u32> {
    tok.parse::<u32>()
        .map_err(|_| Error::format(path, Some(line), format!("{what}: `{tok}` is not a non-negative integer")))
}

/// The source list line `t` (line `ln`) of reference view `ref_id`: `n id score ...`;
/// the ids, in order (scores are checked to be numbers, then dropped).
fn parse_source_line(path: &Path, ln: usize, t: &str, ref_id: u32) -> Result<Vec<u32>> {
    let toks: Vec<&str> = t.split_whitespace().collect();
    let n = parse_id(path, ln, toks.first().copied().unwrap_or(""), "number of source views")? as usize;
    let want = n.checked_mul(2).and_then(|x| x.checked_add(1));
    if want != Some(toks.len()) {
        return Err(Error::format(
            path,
            Some(ln),
            format!(
                "source list of view {ref_id} declares {n} sources, so it needs {} tokens \
                 (`n id score ...`), found {}",
                want.map(|w| w.to_string()).unwrap_or_else(|| "too many".into()),
                toks.len()
            ),
        ));
    }
    let mut srcs = Vec::with_capacity(n);
    for k in 0..n {
        let id = parse_id(path, ln, toks[1 + 2 * k], &format!("source id {}", k + 1))?;
        let score_tok = toks[2 + 2 * k];
        match score_tok.parse::<f64>() {
            Ok(s) if !s.is_nan() => {}
            _ => {
                return Err(Error::format(
                    path,
                    Some(ln),
                    format!("score of source {} (`{score_tok}`) is not a number", k + 1),
                ));
            }
        }
        srcs.push(id);
    }
    Ok(srcs)
}

/// Parse the text of a `pair.txt`; `path` is only used in error messages.
pub fn parse_pair_str(text: &str, path: &Path) -> Result<Pairs> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    let total_lines = text.lines().count();
    let eof = |what: &str| Error::format(path, Some(total_lines + 1), format!("unexpected end of file: expected {what}"));

    let (ln, t) = lines.next().ok_or_else(|| eof("the number of views"))?;
    let m = parse_id(path, ln, t, "number of views")? as usize;
    if m > MAX_VIEWS {
        return Err(Error::format(path, Some(ln), format!("number of views {m} is implausibly large")));
    }
    let mut out: Pairs = Vec::with_capacity(m.min(4096));
    let mut seen = HashSet::new();
    for v in 0..m {
        let what = format!("the reference id of view entry {} of {m}", v + 1);
        let (ln, t) = lines.next().ok_or_else(|| eof(&what))?;
        let mut toks = t.split_whitespace();
        let ref_id = parse_id(path, ln, toks.next().unwrap_or(""), "reference id")?;
        if toks.next().is_some() {
            return Err(Error::format(path, Some(ln), "reference id line must hold a single integer"));
        }
        if !seen.insert(ref_id) {
            return Err(Error::format(path, Some(ln), format!("reference view {ref_id} listed twice")));
        }

        let what = format!("the source list of reference view {ref_id}");
        let (ln, t) = lines.next().ok_or_else(|| eof(&what))?;
        let srcs = parse_source_line(path, ln, t, ref_id)?;
        out.push((ref_id, srcs));
    }
    if let Some((ln, _)) = lines.next() {
        return Err(Error::format(
            path,
            Some(ln),
            format!("unexpected content after the {m} view entries the first line declares"),
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("pair_test.txt")
    }
    fn err_of(t: &str) -> String {
        let s = parse_pair_str(t, p()).expect_err("must be refused").to_string();
        println!("{s}");
        assert!(s.contains("pair_test.txt"));
        s
    }

    #[test]
    fn parses_and_keeps_empty_views() {
        let t = "3\n0\n2 1 0.5 2 0.25\n1\n0\n\n2\n1 0 9.0\n";
        let pairs = parse_pair_str(t, p()).unwrap();
        assert_eq!(pairs, vec![(0, vec![1, 2]), (1, vec![]), (2, vec![0])]);
    }

    #[test]
    fn malformed() {
        for (text, wants) in [
            ("", &[":1:"][..]),
            ("x\n", &[":1:"]),
            ("2\n0\n1 1 0.5\n", &["end of file"]),
            ("1\n0\n2 1 0.5 3\n", &[":3:", "declares 2"]),
            ("1\n0\n1 1 abc\n", &[":3:", "score"]),
            ("1\n0\n1 -1 0.5\n", &[":3:"]),
            ("2\n0\n0\n0\n0\n", &[":4:", "twice"]),
            ("1\n0\n0\n5\n", &[":4:", "after"]),
            ("99999999999\n", &[":1:"]),
            ("1\n0\n99999999999999999999 1 0.5\n", &[":3:"]),
        ] {
            let s = err_of(text);
            println!("{text:?}: {s}");
            assert!(wants.iter().all(|w| s.contains(w)), "{text:?}: {s}");
        }
    }
}
