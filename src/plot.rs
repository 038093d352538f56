//! Outputs for people: line charts as PNG (a log-scale loss curve, linear x-y charts
//! such as precision-recall curves), drawn with a tiny built-in bitmap font (no font
//! crate), and JSON lines such as `metrics.jsonl` (hand-written JSON).

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

use crate::error::{Error, Result};
use crate::io::image::write_png_atomic;

// ---------------------------------------------------------------------------------------
// JSON

/// A JSON value for [`append_jsonl`] / [`json_object`].
#[derive(Clone, Debug, PartialEq)]
pub enum JsonValue {
    /// A float; NaN and ±infinity are written as `null`.
    F64(f64),
    /// A float written with the shortest text that reads back as the same f32.
    F32(f32),
    /// A signed integer.
    Int(i64),
    /// An unsigned integer.
    UInt(u64),
    /// A string (escaped as JSON requires).
    Str(String),
    /// `true` / `false`.
    Bool(bool),
    /// `null`.
    Null,
}

/// `impl From<$t> for JsonValue`, each value made by `$make`.
macro_rules! json_from {
    ($($t:ty => $make:expr),* $(,)?) => {
        $(impl From<$t> for JsonValue {
            fn from(v: $t) -> Self {
                $make(v)
            }
        })*
    };
}

json_from! {
    f64 => JsonValue::F64,
    f32 => JsonValue::F32,
    i64 => JsonValue::Int,
    u64 => JsonValue::UInt,
    usize => |v: usize| JsonValue::UInt(v as u64),
    bool => JsonValue::Bool,
    &str => |v: &str| JsonValue::Str(v.to_string()),
    String => JsonValue::Str,
}

/// A finite float as JSON: plain decimals for ordinary magnitudes, exponent form
/// (`1.5e-7`) for very small or large ones; both the shortest round-trip text.
fn json_float<T: std::fmt::Display + std::fmt::LowerExp>(v: T, magnitude: f64) -> String {
    if magnitude == 0.0 || (1e-5..1e15).contains(&magnitude) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// Append `s` as a JSON string literal (quotes, backslashes and control characters escaped).
fn push_json_string(out: &mut String, s: &str) {
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            c if (c as u32) < 0x20 => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
}

impl JsonValue {
    /// Append this value's JSON text to `out`.
    pub fn write_json(&self, out: &mut String) {
        match self {
            JsonValue::F64(v) if v.is_finite() => out.push_str(&json_float(*v, v.abs())),
            JsonValue::F32(v) if v.is_finite() => out.push_str(&json_float(*v, v.abs() as f64)),
            JsonValue::F64(_) | JsonValue::F32(_) | JsonValue::Null => out.push_str("null"),
            JsonValue::Int(v) => out.push_str(&v.to_string()),
            JsonValue::UInt(v) => out.push_str(&v.to_string()),
            JsonValue::Bool(v) => out.push_str(if *v { "true" } else { "false" }),
            JsonValue::Str(s) => push_json_string(out, s),
        }
    }
}

/// A one-line JSON object of `fields`, in the order given.
pub fn json_object(fields: &[(&str, JsonValue)]) -> String {
    let mut out = String::from("{");
    for (i, (key, value)) in fields.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        push_json_string(&mut out, key);
        out.push(':');
        value.write_json(&mut out);
    }
    out.push('}');
    out
}

/// Append one JSON object line to `path` (created if missing), e.g. `metrics.jsonl`.
/// The line is written with a single write, so a crash leaves at most a torn last line.
pub fn append_jsonl(path: &Path, fields: &[(&str, JsonValue)]) -> Result<()> {
    let mut line = json_object(fields);
    line.push('\n');
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| Error::io(path, e))?;
    f.write_all(line.as_bytes()).map_err(|e| Error::io(path, e))
}

// ---------------------------------------------------------------------------------------
// Bitmap font: 5 columns x 9 rows (7 above the baseline, 2 for descenders); rows are
// separated by spaces, `#` is ink, missing rows are blank.

const GLYPHS: &[(char, &str)] = &[
    ('0', ".###. #...# #..## #.#.# ##..# #...# .###."),
    ('1', "..#.. .##.. ..#.. ..#.. ..#.. ..#.. .###."),
    ('2', ".###. #...# ....# ...#. ..#.. .#... #####"),
    ('3', "##### ...#. ..#.. ...#. ....# #...# .###."),
    ('4', "...#. ..##. .#.#. #..#. ##### ...#. ...#."),
    ('5', "##### #.... ####. ....# ....# #...# .###."),
    ('6', "..##. .#... #.... ####. #...# #...# .###."),
    ('7', "##### ....# ...#. ..#.. .#... .#... .#..."),
    ('8', ".###. #...# #...# .###. #...# #...# .###."),
    ('9', ".###. #...# #...# .#### ....# ...#. .##.."),
    ('A', ".###. #...# #...# ##### #...# #...# #...#"),
    ('B', "####. #...# #...# ####. #...# #...# ####."),
    ('C', ".###. #...# #.... #.... #.... #...# .###."),
    ('D', "###.. #..#. #...# #...# #...# #..#. ###.."),
    ('E', "##### #.... #.... ####. #.... #.... #####"),
    ('F', "##### #.... #.... ####. #.... #.... #...."),
    ('G', ".###. #...# #.... #.### #...# #...# .####"),
    ('H', "#...# #...# #...# ##### #...# #...# #...#"),
    ('I', ".###. ..#.. ..#.. ..#.. ..#.. ..#.. .###."),
    ('J', "..### ...#. ...#. ...#. ...#. #..#. .##.."),
    ('K', "#...# #..#. #.#.. ##... #.#.. #..#. #...#"),
    ('L', "#.... #.... #.... #.... #.... #.... #####"),
    ('M', "#...# ##.## #.#.# #.#.# #...# #...# #...#"),
    ('N', "#...# #...# ##..# #.#.# #..## #...# #...#"),
    ('O', ".###. #...# #...# #...# #...# #...# .###."),
    ('P', "####. #...# #...# ####. #.... #.... #...."),
    ('Q', ".###. #...# #...# #...# #.#.# #..#. .##.#"),
    ('R', "####. #...# #...# ####. #.#.. #..#. #...#"),
    ('S', ".#### #.... #.... .###. ....# ....# ####."),
    ('T', "##### ..#.. ..#.. ..#.. ..#.. ..#.. ..#.."),
    ('U', "#...# #...# #...# #...# #...# #...# .###."),
    ('V', "#...# #...# #...# #...# #...# .#.#. ..#.."),
    ('W', "#...# #...# #...# #.#.# #.#.# #.#.# .#.#."),
    ('X', "#...# #...# .#.#. ..#.. .#.#. #...# #...#"),
    ('Y', "#...# #...# #...# .#.#. ..#.. ..#.. ..#.."),
    ('Z', "##### ....# ...#. ..#.. .#... #.... #####"),
    ('a', "..... ..... .###. ....# .#### #...# .####"),
    ('b', "#.... #.... #.##. ##..# #...# #...# ####."),
    ('c', "..... ..... .###. #.... #.... #...# .###."),
    ('d', "....# ....# .##.# #..## #...# #...# .####"),
    ('e', "..... ..... .###. #...# ##### #.... .###."),
    ('f', "..##. .#..# .#... ###.. .#... .#... .#..."),
    ('g', "..... ..... .#### #...# #...# .#### ....# ....# .###."),
    ('h', "#.... #.... #.##. ##..# #...# #...# #...#"),
    ('i', "..#.. ..... .##.. ..#.. ..#.. ..#.. .###."),
    ('j', "...#. ..... ..##. ...#. ...#. ...#. ...#. #..#. .##.."),
    ('k', "#.... #.... #..#. #.#.. ##... #.#.. #..#."),
    ('l', ".##.. ..#.. ..#.. ..#.. ..#.. ..#.. .###."),
    ('m', "..... ..... ##.#. #.#.# #.#.# #.#.# #.#.#"),
    ('n', "..... ..... #.##. ##..# #...# #...# #...#"),
    ('o', "..... ..... .###. #...# #...# #...# .###."),
    ('p', "..... ..... ####. #...# #...# ####. #.... #.... #...."),
    ('q', "..... ..... .#### #...# #...# .#### ....# ....# ....#"),
    ('r', "..... ..... #.##. ##..# #.... #.... #...."),
    ('s', "..... ..... .#### #.... .###. ....# ####."),
    ('t', ".#... .#... ###.. .#... .#... .#..# ..##."),
    ('u', "..... ..... #...# #...# #...# #..## .##.#"),
    ('v', "..... ..... #...# #...# #...# .#.#. ..#.."),
    ('w', "..... ..... #...# #...# #.#.# #.#.# .#.#."),
    ('x', "..... ..... #...# .#.#. ..#.. .#.#. #...#"),
    ('y', "..... ..... #...# #...# #...# .#### ....# ....# .###."),
    ('z', "..... ..... ##### ...#. ..#.. .#... #####"),
    ('.', "..... ..... ..... ..... ..... .##.. .##.."),
    (',', "..... ..... ..... ..... ..... .##.. ..#.. .#..."),
    ('-', "..... ..... ..... ##### ..... ..... ....."),
    ('+', "..... ..#.. ..#.. ##### ..#.. ..#.. ....."),
    ('_', "..... ..... ..... ..... ..... ..... #####"),
    (':', "..... .##.. .##.. ..... .##.. .##.. ....."),
    ('=', "..... ..... ##### ..... ##### ..... ....."),
    ('/', "..... ....# ...#. ..#.. .#... #.... ....."),
    ('(', "...#. ..#.. .#... .#... .#... ..#.. ...#."),
    (')', ".#... ..#.. ...#. ...#. ...#. ..#.. .#..."),
    ('%', "##..# ##.#. ...#. ..#.. .#... .#.## #..##"),
    ('?', ".###. #...# ....# ...#. ..#.. ..... ..#.."),
    ('|', "..#.. ..#.. ..#.. ..#.. ..#.. ..#.. ..#.."),
    ('<', "...#. ..#.. .#... #.... .#... ..#.. ...#."),
    ('>', ".#... ..#.. ...#. ....# ...#. ..#.. .#..."),
];

/// Horizontal advance of one character at scale 1 (5 columns + 1 of spacing).
const ADVANCE: usize = 6;

/// The glyph rows of `c` (unknown characters draw as `?`, space as nothing).
fn glyph(c: char) -> Option<&'static str> {
    if c == ' ' {
        return None;
    }
    GLYPHS
        .iter()
        .find(|(g, _)| *g == c)
        .or_else(|| GLYPHS.iter().find(|(g, _)| *g == '?'))
        .map(|(_, rows)| *rows)
}

/// Width in pixels of `text` drawn at `scale`.
fn text_width(text: &str, scale: usize) -> usize {
    (text.chars().count() * ADVANCE).saturating_sub(1) * scale
}

// ---------------------------------------------------------------------------------------
// Canvas

type Rgb = [u8; 3];

const WHITE: Rgb = [255, 255, 255];
const INK: Rgb = [40, 40, 40];
const GRID_MAJOR: Rgb = [200, 200, 200];
const GRID_MINOR: Rgb = [234, 234, 234];

/// Series colours (distinct hues, readable on white); cycled beyond ten series.
const PALETTE: [Rgb; 10] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [255, 127, 14],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// The colour of series `i` in [`render_loss_curve`]'s charts.
pub fn series_colour(i: usize) -> [u8; 3] {
    PALETTE[i % PALETTE.len()]
}

/// An RGB8 image being drawn on.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            w,
            h,
            px: WHITE.repeat(w * h),
        }
    }

    fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = 3 * (y as usize * self.w + x as usize);
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        for y in y0..y1 {
            for x in x0..x1 {
                self.set(x, y, c);
            }
        }
    }

    fn hline(&mut self, x0: i64, x1: i64, y: i64, c: Rgb) {
        self.fill_rect(x0, y, x1 + 1, y + 1, c);
    }

    fn vline(&mut self, x: i64, y0: i64, y1: i64, c: Rgb) {
        self.fill_rect(x, y0, x + 1, y1 + 1, c);
    }

    /// Draw `text` with its top-left corner at (x, y).
    fn text(&mut self, x: i64, y: i64, text: &str, scale: usize, c: Rgb) {
        let s = scale as i64;
        for (k, ch) in text.chars().enumerate() {
            let Some(rows) = glyph(ch) else { continue };
            let gx = x + (k * ADVANCE) as i64 * s;
            for (r, row) in rows.split(' ').enumerate() {
                for (col, b) in row.bytes().enumerate() {
                    if b == b'#' {
                        let (px, py) = (gx + col as i64 * s, y + r as i64 * s);
                        self.fill_rect(px, py, px + s, py + s, c);
                    }
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// Axes

/// The plot rectangle in pixels (inclusive edges) and the data ranges it shows.
struct Frame {
    left: i64,
    right: i64,
    top: i64,
    bottom: i64,
    x_lo: f64,
    x_hi: f64,
    /// log10 of the bottom and top of the y axis.
    ly_lo: f64,
    ly_hi: f64,
}

impl Frame {
    /// The plot rectangle of a `width`x`height` chart (room for the title, the axis labels
    /// and the legend) showing x in `x` and y (or log10 y) in `y`.
    fn in_chart(width: usize, height: usize, (x_lo, x_hi): (f64, f64), (ly_lo, ly_hi): (f64, f64)) -> Frame {
        Frame {
            left: 80,
            right: width as i64 - 20,
            top: 44,
            bottom: height as i64 - 46,
            x_lo,
            x_hi,
            ly_lo,
            ly_hi,
        }
    }

    fn px_x(&self, x: f64) -> f64 {
        self.left as f64 + (x - self.x_lo) / (self.x_hi - self.x_lo) * (self.right - self.left) as f64
    }
    fn px_y(&self, log_y: f64) -> f64 {
        self.bottom as f64 - (log_y - self.ly_lo) / (self.ly_hi - self.ly_lo) * (self.bottom - self.top) as f64
    }
    fn inside(&self, x: i64, y: i64) -> bool {
        x >= self.left && x <= self.right && y >= self.top && y <= self.bottom
    }
}

/// The plottable points of all series: finite, positive values (log axis).
fn plottable(series: &[(&str, &[(u64, f32)])]) -> impl Iterator<Item = (f64, f64)> {
    series
        .iter()
        .flat_map(|(_, pts)| pts.iter())
        .filter(|(_, v)| v.is_finite() && *v > 0.0)
        .map(|(s, v)| (*s as f64, *v as f64))
}

/// Data ranges: x from the first to the last step; y (log10) padded by 5 % and at
/// least 0.3 decades tall. Without any plottable point: steps 0..1, y 0.1..10.
fn data_ranges(series: &[(&str, &[(u64, f32)])]) -> (f64, f64, f64, f64) {
    let (mut x_lo, mut x_hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut y_lo, mut y_hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (x, y) in plottable(series) {
        x_lo = x_lo.min(x);
        x_hi = x_hi.max(x);
        y_lo = y_lo.min(y.log10());
        y_hi = y_hi.max(y.log10());
    }
    if !x_lo.is_finite() {
        return (0.0, 1.0, -1.0, 1.0);
    }
    if x_hi <= x_lo {
        x_hi = x_lo + 1.0;
    }
    if y_hi - y_lo < 0.3 {
        let mid = 0.5 * (y_hi + y_lo);
        (y_lo, y_hi) = (mid - 0.15, mid + 0.15);
    }
    let pad = 0.05 * (y_hi - y_lo);
    (x_lo, x_hi, y_lo - pad, y_hi + pad)
}

/// Text of the y tick `m·10^e`: plain decimals for 1e-3..1e4, else `me±e`.
fn y_tick_label(m: u32, e: i32) -> String {
    if (0..=4).contains(&e) {
        format!("{}", m as u64 * 10u64.pow(e as u32))
    } else if (-3..0).contains(&e) {
        format!("{:.*}", (-e) as usize, m as f64 * 10f64.powi(e))
    } else {
        format!("{m}e{e}")
    }
}

/// Log-axis ticks (log10 value, multiplier m, exponent e) inside the range: every
/// m·10^e for m in 1..=9, with whether each is labelled (and so a major line).
fn y_ticks(ly_lo: f64, ly_hi: f64) -> Vec<(f64, u32, i32, bool)> {
    let decades = ly_hi - ly_lo;
    let labelled: &[u32] = if decades > 2.5 {
        &[1]
    } else if decades > 1.2 {
        &[1, 2, 5]
    } else {
        &[1, 2, 3, 4, 5, 6, 7, 8, 9]
    };
    let mut ticks = Vec::new();
    for e in ly_lo.floor() as i32..=ly_hi.ceil() as i32 {
        for m in 1..=9u32 {
            let l = (m as f64).log10() + e as f64;
            if l >= ly_lo && l <= ly_hi && (m == 1 || decades <= 6.0) {
                ticks.push((l, m, e, labelled.contains(&m)));
            }
        }
    }
    ticks
}

/// Linear ticks at multiples of 1, 2 or 5 ·10^k, about eight over the range.
fn x_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let raw = (hi - lo) / 8.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag)
        .max(1.0);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// Grid lines, tick labels, axis captions and the frame.
fn draw_axes(c: &mut Canvas, f: &Frame) {
    for (l, m, e, major) in y_ticks(f.ly_lo, f.ly_hi) {
        let y = f.px_y(l).round() as i64;
        c.hline(f.left, f.right, y, if major { GRID_MAJOR } else { GRID_MINOR });
        if major {
            let label = y_tick_label(m, e);
            let x = f.left - 6 - text_width(&label, 1) as i64;
            c.text(x, y - 3, &label, 1, INK);
            c.hline(f.left - 4, f.left, y, INK);
        }
    }
    for s in x_ticks(f.x_lo, f.x_hi) {
        let x = f.px_x(s).round() as i64;
        c.vline(x, f.top, f.bottom, GRID_MAJOR);
        c.vline(x, f.bottom, f.bottom + 4, INK);
        let label = format!("{}", s as u64);
        c.text(x - text_width(&label, 1) as i64 / 2, f.bottom + 8, &label, 1, INK);
    }
    c.hline(f.left, f.right, f.top, INK);
    c.hline(f.left, f.right, f.bottom, INK);
    c.vline(f.left, f.top, f.bottom, INK);
    c.vline(f.right, f.top, f.bottom, INK);
    let caption = "step";
    let cx = (f.left + f.right) / 2 - text_width(caption, 1) as i64 / 2;
    c.text(cx, f.bottom + 24, caption, 1, INK);
    c.text(f.left - 60, f.top - 14, "loss (log scale)", 1, INK);
}

/// Stamp a round dot of radius `r` at (x, y), clipped to the plot rectangle.
fn stamp(c: &mut Canvas, f: &Frame, x: f64, y: f64, r: i64, col: Rgb) {
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    for dy in -r..=r {
        for dx in -r..=r {
            if dx * dx + dy * dy <= r * r + r / 2 && f.inside(cx + dx, cy + dy) {
                c.set(cx + dx, cy + dy, col);
            }
        }
    }
}

/// One series as a 2-pixel line; non-positive or non-finite values leave gaps, and
/// isolated points are drawn as dots.
fn draw_series(c: &mut Canvas, f: &Frame, pts: &[(u64, f32)], col: Rgb) {
    let to_px =
        |(s, v): (u64, f32)| -> Option<(f64, f64)> { (v.is_finite() && v > 0.0).then(|| (f.px_x(s as f64), f.px_y((v as f64).log10()))) };
    let mapped: Vec<Option<(f64, f64)>> = pts.iter().map(|p| to_px(*p)).collect();
    draw_polyline(c, f, &mapped, col);
}

/// Pixel points joined by a 2-pixel line; `None` leaves a gap, isolated points are dots.
fn draw_polyline(c: &mut Canvas, f: &Frame, mapped: &[Option<(f64, f64)>], col: Rgb) {
    for (i, p) in mapped.iter().enumerate() {
        let Some((x, y)) = *p else { continue };
        let prev = i.checked_sub(1).and_then(|j| mapped[j]);
        let next = mapped.get(i + 1).copied().flatten();
        if prev.is_none() && next.is_none() {
            stamp(c, f, x, y, 2, col);
        }
        if let Some((x1, y1)) = next {
            let n = ((x1 - x).abs().max((y1 - y).abs()) * 2.0).ceil().max(1.0) as usize;
            for k in 0..=n {
                let t = k as f64 / n as f64;
                stamp(c, f, x + t * (x1 - x), y + t * (y1 - y), 1, col);
            }
        }
    }
}

/// The legend box in the plot's top-right corner: a colour bar and each name.
fn draw_legend(c: &mut Canvas, f: &Frame, names: &[&str]) {
    if names.is_empty() {
        return;
    }
    let row_h = 14i64;
    let text_w = names.iter().map(|n| text_width(n, 1)).max().unwrap_or(0) as i64;
    let box_w = 8 + 20 + 6 + text_w + 8;
    let box_h = 6 + row_h * names.len() as i64;
    let (x0, y0) = (f.right - 10 - box_w, f.top + 10);
    c.fill_rect(x0, y0, x0 + box_w, y0 + box_h, WHITE);
    c.hline(x0, x0 + box_w, y0, INK);
    c.hline(x0, x0 + box_w, y0 + box_h, INK);
    c.vline(x0, y0, y0 + box_h, INK);
    c.vline(x0 + box_w, y0, y0 + box_h, INK);
    for (i, name) in names.iter().enumerate() {
        let y = y0 + 6 + row_h * i as i64;
        c.fill_rect(x0 + 8, y + 2, x0 + 28, y + 5, series_colour(i));
        c.text(x0 + 34, y, name, 1, INK);
    }
}

/// Draw the loss chart (RGB8, row-major, `width·height·3` bytes): every series
/// against the step on a log-scale y axis, with grid lines, tick labels, a legend
/// (series `i` in [`series_colour`]`(i)`) and `title` on top. Values that are not
/// finite and positive are left out (gaps in the line). `width` ≥ 320 and
/// `height` ≥ 200 are needed for the layout.
pub fn render_loss_curve(series: &[(&str, &[(u64, f32)])], title: &str, width: usize, height: usize) -> Result<Vec<u8>> {
    if width < 320 || height < 200 {
        return Err(Error::Invalid(format!(
            "loss chart of {width}x{height} pixels is too small (at least 320x200)"
        )));
    }
    let mut c = Canvas::new(width, height);
    let (x_lo, x_hi, ly_lo, ly_hi) = data_ranges(series);
    let f = Frame::in_chart(width, height, (x_lo, x_hi), (ly_lo, ly_hi));
    draw_axes(&mut c, &f);
    for (i, (_, pts)) in series.iter().enumerate() {
        draw_series(&mut c, &f, pts, series_colour(i));
    }
    let names: Vec<&str> = series.iter().map(|(n, _)| *n).collect();
    draw_legend(&mut c, &f, &names);
    let tx = (width as i64 - text_width(title, 2) as i64) / 2;
    c.text(tx.max(4), 10, title, 2, INK);
    Ok(c.px)
}

/// Width and height of the chart [`write_loss_curve_png`] writes.
pub const LOSS_CURVE_SIZE: (usize, usize) = (900, 500);

/// Write the loss chart of [`render_loss_curve`] as a 900×500 PNG, atomically.
pub fn write_loss_curve_png(path: &Path, series: &[(&str, &[(u64, f32)])], title: &str) -> Result<()> {
    let (w, h) = LOSS_CURVE_SIZE;
    let rgb = render_loss_curve(series, title, w, h)?;
    write_png_atomic(path, w, h, &rgb)
}

// ---------------------------------------------------------------------------------------
// Linear x-y charts

/// A chart with linear axes over fixed ranges, e.g. a precision-recall curve.
#[derive(Clone, Copy, Debug)]
pub struct XyChart<'a> {
    pub title: &'a str,
    pub x_caption: &'a str,
    pub y_caption: &'a str,
    /// Axis ranges (lo < hi); points outside are clipped.
    pub x_range: (f64, f64),
    pub y_range: (f64, f64),
}

/// Ticks at multiples of 1, 2 or 5 ·10^k, about `n` over the range, with their labels.
fn linear_ticks(lo: f64, hi: f64, n: f64) -> Vec<(f64, String)> {
    let raw = (hi - lo) / n;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    let (first, last) = ((lo / step - 1e-9).ceil() as i64, (hi / step + 1e-9).floor() as i64);
    (first..=last)
        .map(|k| (k as f64 * step, format!("{:.*}", decimals, k as f64 * step)))
        .collect()
}

fn draw_linear_axes(c: &mut Canvas, f: &Frame, chart: &XyChart) {
    for (v, label) in linear_ticks(f.ly_lo, f.ly_hi, 6.0) {
        let y = f.px_y(v).round() as i64;
        c.hline(f.left, f.right, y, GRID_MAJOR);
        c.hline(f.left - 4, f.left, y, INK);
        c.text(f.left - 6 - text_width(&label, 1) as i64, y - 3, &label, 1, INK);
    }
    for (v, label) in linear_ticks(f.x_lo, f.x_hi, 8.0) {
        let x = f.px_x(v).round() as i64;
        c.vline(x, f.top, f.bottom, GRID_MAJOR);
        c.vline(x, f.bottom, f.bottom + 4, INK);
        c.text(x - text_width(&label, 1) as i64 / 2, f.bottom + 8, &label, 1, INK);
    }
    c.hline(f.left, f.right, f.top, INK);
    c.hline(f.left, f.right, f.bottom, INK);
    c.vline(f.left, f.top, f.bottom, INK);
    c.vline(f.right, f.top, f.bottom, INK);
    let cx = (f.left + f.right) / 2 - text_width(chart.x_caption, 1) as i64 / 2;
    c.text(cx, f.bottom + 24, chart.x_caption, 1, INK);
    c.text(f.left - 60, f.top - 14, chart.y_caption, 1, INK);
}

/// Draw `series` (x, y points; non-finite ones leave gaps, a lone point is a dot) on
/// linear axes, with grid, tick labels, a legend (series `i` in [`series_colour`]`(i)`)
/// and the title. RGB8, row-major; `width` ≥ 320 and `height` ≥ 200.
pub fn render_xy_chart(chart: &XyChart, series: &[(&str, &[(f64, f64)])], width: usize, height: usize) -> Result<Vec<u8>> {
    if width < 320 || height < 200 {
        return Err(Error::Invalid(format!(
            "chart of {width}x{height} pixels is too small (at least 320x200)"
        )));
    }
    let ((x_lo, x_hi), (y_lo, y_hi)) = (chart.x_range, chart.y_range);
    if !(x_lo < x_hi && y_lo < y_hi) {
        return Err(Error::Invalid(format!(
            "chart ranges {:?} x {:?} are empty",
            chart.x_range, chart.y_range
        )));
    }
    let mut c = Canvas::new(width, height);
    let f = Frame::in_chart(width, height, (x_lo, x_hi), (y_lo, y_hi));
    draw_linear_axes(&mut c, &f, chart);
    for (i, (_, pts)) in series.iter().enumerate() {
        let mapped: Vec<Option<(f64, f64)>> = pts
            .iter()
            .map(|&(x, y)| (x.is_finite() && y.is_finite()).then(|| (f.px_x(x), f.px_y(y))))
            .collect();
        draw_polyline(&mut c, &f, &mapped, series_colour(i));
    }
    let names: Vec<&str> = series.iter().map(|(n, _)| *n).collect();
    draw_legend(&mut c, &f, &names);
    let tx = (width as i64 - text_width(chart.title, 2) as i64) / 2;
    c.text(tx.max(4), 10, chart.title, 2, INK);
    Ok(c.px)
}

/// [`render_xy_chart`] at `width`×`height`, written as a PNG atomically.
pub fn write_xy_chart_png(path: &Path, chart: &XyChart, series: &[(&str, &[(f64, f64)])], width: usize, height: usize) -> Result<()> {
    let rgb = render_xy_chart(chart, series, width, height)?;
    write_png_atomic(path, width, height, &rgb)
}

// ---------------------------------------------------------------------------------------
// Image panels

/// A false-colour ramp for `t` in [0, 1] (dark blue → cyan → yellow → dark red);
/// non-finite values are black.
pub fn colour_ramp(t: f32) -> [u8; 3] {
    const STOPS: [(f32, [f32; 3]); 5] = [
        (0.0, [48.0, 18.0, 120.0]),
        (0.3, [30.0, 150.0, 230.0]),
        (0.55, [120.0, 230.0, 110.0]),
        (0.8, [250.0, 200.0, 40.0]),
        (1.0, [150.0, 20.0, 10.0]),
    ];
    if !t.is_finite() {
        return [0, 0, 0];
    }
    let t = t.clamp(0.0, 1.0);
    let k = STOPS.iter().rposition(|(s, _)| *s <= t).unwrap_or(0).min(STOPS.len() - 2);
    let ((t0, a), (t1, b)) = (STOPS[k], STOPS[k + 1]);
    let u = (t - t0) / (t1 - t0);
    [0, 1, 2].map(|c| (a[c] + u * (b[c] - a[c])).round() as u8)
}

/// A scalar map `w`×`h` in false colour between `lo` and `hi` (RGB8).
pub fn false_colour(values: &[f32], lo: f32, hi: f32) -> Vec<u8> {
    let span = if hi > lo { hi - lo } else { 1.0 };
    values.iter().flat_map(|v| colour_ramp((v - lo) / span)).collect()
}

/// One tile of [`render_panel`]: a caption and an RGB8 image.
pub struct Tile<'a> {
    pub caption: &'a str,
    pub width: usize,
    pub height: usize,
    pub rgb: &'a [u8],
}

/// Tiles in a grid of `columns`, each enlarged `scale` times (nearest neighbour) with its
/// caption above, and a title on top. Returns (width, height, RGB8).
pub fn render_panel(title: &str, tiles: &[Tile], columns: usize, scale: usize) -> Result<(usize, usize, Vec<u8>)> {
    let (Some(first), true) = (tiles.first(), columns > 0 && scale > 0) else {
        return Err(Error::Invalid("a panel needs at least one tile, one column and scale 1".into()));
    };
    let (tw, th) = (first.width * scale, first.height * scale);
    if let Some(t) = tiles
        .iter()
        .find(|t| (t.width, t.height) != (first.width, first.height) || t.rgb.len() != 3 * t.width * t.height)
    {
        return Err(Error::Invalid(format!(
            "panel tile `{}` differs in size from the first or is malformed",
            t.caption
        )));
    }
    let (gap, cap, head) = (8usize, 16usize, 30usize);
    let rows = tiles.len().div_ceil(columns);
    let w = columns * (tw + gap) + gap;
    let h = head + rows * (th + cap + gap) + gap;
    let mut c = Canvas::new(w.max(text_width(title, 2) + 16), h);
    c.text(8, 8, title, 2, INK);
    for (i, t) in tiles.iter().enumerate() {
        let x0 = (gap + (i % columns) * (tw + gap)) as i64;
        let y0 = (head + (i / columns) * (th + cap + gap)) as i64;
        c.text(x0, y0, t.caption, 1, INK);
        for y in 0..th {
            for x in 0..tw {
                let s = 3 * ((y / scale) * t.width + x / scale);
                c.set(x0 + x as i64, y0 + cap as i64 + y as i64, [t.rgb[s], t.rgb[s + 1], t.rgb[s + 2]]);
            }
        }
    }
    Ok((c.w, c.h, c.px))
}
