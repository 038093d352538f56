//! The convolution tuner: for each layer shape, the fastest [`ConvTiling`]
//! on the device at hand, measured once and remembered in a text file per
//! adapter (`<cache dir>/conv_tuning/<adapter>.txt`, the cache folder of
//! [`default_cache_dir`]).
//!
//! Tuning compiles and times every candidate, so it is not part of a normal
//! run (a first run must stay short): `ddlmvs tune` measures the layers of a
//! model at an image size, or `DDLMVS_TUNE=1` measures each layer shape a
//! run meets that the file does not hold yet. Later runs read the file. Keys
//! bucket the image size (`w * h` to the nearest power of two, see
//! [`layer_key`]); a size class the file lacks takes the entry of the
//! nearest class of the same layer and layouts, and a layer it lacks runs
//! with [`ConvTiling::default_for`]. Files written with exact sizes
//! (`640x480`) still read: their sizes are bucketed on lookup.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use super::conv::{ConvCall, ConvKind, ConvTiling, GpuConv, Layout, View};
use crate::error::{Error, Result};
use crate::gpu::pipeline_cache::{default_cache_dir, file_safe};
use crate::gpu::{CommandList, Gpu};
use crate::nn::Shaped;

/// Environment variable: `1` measures layer shapes missing from the file.
pub const TUNE_ENV: &str = "DDLMVS_TUNE";

static TUNING: AtomicBool = AtomicBool::new(false);

/// Turns measuring of unknown layer shapes on or off for this process
/// (`ddlmvs tune` turns it on; `DDLMVS_TUNE=1` does the same).
pub fn set_tuning(on: bool) {
    TUNING.store(on, Ordering::SeqCst);
}

fn tuning() -> bool {
    TUNING.load(Ordering::SeqCst) || std::env::var(TUNE_ENV).is_ok_and(|v| v.trim() == "1")
}

/// One candidate's time on one layer.
#[derive(Clone, Debug)]
pub struct Trial {
    pub tiling: ConvTiling,
    /// Best of the timed runs, seconds.
    pub seconds: f64,
}

/// What measuring one layer shape found.
#[derive(Clone, Debug)]
pub struct Tuned {
    pub key: String,
    pub macs: u64,
    pub trials: Vec<Trial>,
    pub best: ConvTiling,
}

impl Tuned {
    /// The winner's time, seconds.
    pub fn best_seconds(&self) -> f64 {
        self.trials.iter().find(|t| t.tiling == self.best).map_or(f64::NAN, |t| t.seconds)
    }
}

/// The winners by layer key, for one adapter, and the file they live in.
#[derive(Default)]
struct Table {
    path: Option<PathBuf>,
    entries: BTreeMap<String, ConvTiling>,
}

/// Tables by adapter name, loaded on first use; and every layer measured in
/// this process, in order.
static TABLES: Mutex<BTreeMap<String, Table>> = Mutex::new(BTreeMap::new());
static LOG: Mutex<Vec<Tuned>> = Mutex::new(Vec::new());

/// The layers measured in this process so far (for `ddlmvs tune`'s report).
pub fn measured() -> Vec<Tuned> {
    LOG.lock().unwrap().clone()
}

/// The tuning file of an adapter (None without a cache folder).
pub fn table_path(adapter: &str) -> Option<PathBuf> {
    let name = format!("{}.txt", file_safe(adapter));
    Some(default_cache_dir()?.join("conv_tuning").join(name))
}

/// The key of a layer shape: geometry, channels, input size class and
/// layouts. Image sizes are bucketed: `w * h` rounded to the nearest power
/// of two (in log scale), so that a new image size of about the same area
/// reuses a tuned entry.
pub fn layer_key(conv: &GpuConv, h: usize, w: usize, lin: Layout, lout: Layout) -> String {
    format_key(&conv.layer.shape().key(), size_class(h * w), lin, lout)
}

/// `pixels` rounded to the nearest power of two in log scale, as its exponent.
fn size_class(pixels: usize) -> u32 {
    let p = pixels.max(1);
    let e = p.ilog2();
    // nearer 2^(e+1) than 2^e when p^2 > 2^(2e+1)
    let up = (p as u128) * (p as u128) > 1u128 << (2 * e + 1);
    e + up as u32
}

fn format_key(shape: &str, class: u32, lin: Layout, lout: Layout) -> String {
    let lay = |x: Layout| if x == Layout::Chw { "chw" } else { "hwc" };
    format!("{shape} ~{}px {}>{}", 1u64 << class, lay(lin), lay(lout))
}

/// A key split into (layer and layouts, size class), for finding the nearest
/// tuned size. Reads the bucketed form (`~65536px`) and the exact image size
/// older files hold (`320x240`), which it buckets.
fn split_key(key: &str) -> Option<(String, u32)> {
    let words: Vec<&str> = key.split_whitespace().collect();
    let (i, class) = words.iter().enumerate().find_map(|(i, t)| {
        if let Some(px) = t.strip_prefix('~').and_then(|t| t.strip_suffix("px")) {
            let n: u64 = px.parse().ok()?;
            return n.is_power_of_two().then(|| (i, n.ilog2()));
        }
        let (w, h) = t.split_once('x')?;
        Some((i, size_class(w.parse::<usize>().ok()? * h.parse::<usize>().ok()?)))
    })?;
    let rest: Vec<&str> = words.iter().enumerate().filter(|&(j, _)| j != i).map(|(_, t)| *t).collect();
    Some((rest.join(" "), class))
}

/// The entry for `key`, else the one of the nearest size class of the same
/// layer and layouts (the larger on a tie).
fn nearest_entry(entries: &BTreeMap<String, ConvTiling>, key: &str) -> Option<ConvTiling> {
    if let Some(t) = entries.get(key) {
        return Some(*t);
    }
    let (layer, class) = split_key(key)?;
    entries
        .iter()
        .filter_map(|(k, t)| {
            let (l, c) = split_key(k)?;
            (l == layer).then_some((class.abs_diff(c), std::cmp::Reverse(c), *t))
        })
        .min_by_key(|&(d, c, _)| (d, c))
        .map(|(_, _, t)| t)
}

fn format_tiling(t: &ConvTiling) -> String {
    format!("px{} cob{} {}", t.px, t.cob, if t.sg { "subgroup" } else { "lane" })
}

/// Parses `px8 cob16 subgroup`.
fn parse_tiling(text: &str) -> Option<ConvTiling> {
    let mut it = text.split_whitespace();
    let px = it.next()?.strip_prefix("px")?.parse().ok()?;
    let cob = it.next()?.strip_prefix("cob")?.parse().ok()?;
    let sg = match it.next()? {
        "subgroup" => true,
        "lane" => false,
        _ => return None,
    };
    (it.next().is_none() && [2, 4, 8, 16].contains(&px) && [8, 16, 32].contains(&cob)).then_some(ConvTiling { px, cob, sg })
}

/// Reads a tuning file: `key<TAB>tiling` lines, `#` comments. A line that
/// does not parse is skipped with a warning naming the file and line.
fn read_table(path: &std::path::Path) -> BTreeMap<String, ConvTiling> {
    let mut entries = BTreeMap::new();
    let Ok(text) = std::fs::read_to_string(path) else {
        return entries;
    };
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() || line.starts_with('#') {
            continue;
        }
        match line.split_once('\t').and_then(|(k, t)| Some((k, parse_tiling(t)?))) {
            Some((k, t)) => {
                entries.insert(k.to_string(), t);
            }
            None => eprintln!("warning: {}:{}: not a convolution tuning line, ignored", path.display(), n + 1),
        }
    }
    entries
}

/// Writes the table whole to a temporary file, then renames it over the old
/// one, so a reader never sees half a file.
fn write_table(path: &std::path::Path, adapter: &str, entries: &BTreeMap<String, ConvTiling>) -> Result<()> {
    let mut text = format!("# ddlmvs convolution tuning for {adapter}\n# layer\ttiling (written by the tuner)\n");
    for (k, t) in entries {
        text.push_str(&format!("{k}\t{}\n", format_tiling(t)));
    }
    crate::io::atomic::write_atomic_creating_dir(path, text.as_bytes())
}

fn with_table<R>(gpu: &Gpu, f: impl FnOnce(&mut Table) -> R) -> R {
    let mut tables = TABLES.lock().unwrap();
    let table = tables.entry(gpu.adapter_name.clone()).or_insert_with(|| {
        let path = table_path(&gpu.adapter_name);
        let entries = path.as_deref().map(read_table).unwrap_or_default();
        Table { path, entries }
    });
    f(table)
}

/// Whether the device can run a tiling (subgroup tilings need subgroups).
fn runnable(gpu: &Gpu, t: &ConvTiling) -> bool {
    !t.sg || gpu.subgroups()
}

/// The tiling for `conv` on an `h` x `w` input: the file's winner, else (when
/// tuning) a measurement now, else the default.
pub fn tiling_for(gpu: &Gpu, conv: &GpuConv, h: usize, w: usize, lin: Layout, lout: Layout) -> ConvTiling {
    let key = layer_key(conv, h, w, lin, lout);
    if let Some(t) = with_table(gpu, |t| t.entries.get(&key).copied()).filter(|t| runnable(gpu, t)) {
        return t;
    }
    let default = ConvTiling::default_for(gpu, &conv.layer);
    if !tuning() {
        // an untuned size takes the nearest tuned size's tiling
        let near = with_table(gpu, |t| nearest_entry(&t.entries, &key)).filter(|t| runnable(gpu, t));
        return near.unwrap_or(default);
    }
    match tune(gpu, conv, h, w, lin, lout) {
        Ok(tuned) => tuned.best,
        Err(e) => {
            eprintln!("warning: tuning {key} failed ({e}); using {}", format_tiling(&default));
            default
        }
    }
}

/// Recording with the tuned tiling: the layer's entry points choose it here,
/// and [`GpuConv::record_with`] (conv.rs) records whichever it is given, so
/// the tuner may time candidates through it.
impl GpuConv {
    /// Records the layer on an input of size h x w.
    pub fn record(&self, gpu: &Gpu, list: &mut CommandList, input: View, h: usize, w: usize, output: View) {
        self.record_call(gpu, list, ConvCall::new(input, (h, w), output))
    }

    /// Records one call of the layer with the tuned (or default) tiling.
    pub fn record_call(&self, gpu: &Gpu, list: &mut CommandList, call: ConvCall) {
        let (h, w) = call.hw;
        let tiling = tiling_for(gpu, self, h, w, call.input.layout, call.output.layout);
        self.record_with(gpu, list, call, tiling)
    }
}

/// The tilings the tuner tries for a layer: the default first, then pixels x
/// channels per invocation, weights shared across a subgroup or loaded by
/// each lane.
pub fn candidates(gpu: &Gpu, conv: &GpuConv) -> Vec<ConvTiling> {
    let blocks: &[(usize, usize)] = match conv.layer.kind {
        ConvKind::Conv { .. } => &[(8, 16), (4, 16), (8, 8), (4, 32), (16, 8)],
        ConvKind::Transposed => &[(2, 16), (2, 8), (4, 8), (4, 16)],
    };
    let mut out = vec![ConvTiling::default_for(gpu, &conv.layer)];
    for sg in [true, false] {
        if sg && !gpu.subgroups() {
            continue;
        }
        for &(px, cob) in blocks {
            // a block much wider than the layer only adds idle channels
            if cob > 8 && conv.layer.cout <= cob / 2 {
                continue;
            }
            let t = ConvTiling { px, cob, sg };
            if !out.contains(&t) {
                out.push(t);
            }
        }
    }
    out
}

/// Times every candidate on `conv` (random input, warm pipelines, best of 3
/// runs each), records the winner in the adapter's table and file, and
/// returns what was measured.
pub fn tune(gpu: &Gpu, conv: &GpuConv, h: usize, w: usize, lin: Layout, lout: Layout) -> Result<Tuned> {
    let l = &conv.layer;
    let (oh, ow) = l.out_size(h, w);
    let input: Vec<f32> = (0..l.cin * h * w).map(|i| ((i * 7919 % 2003) as f32 / 1001.5) - 1.0).collect();
    let x = gpu.upload(&[input.len()], &input);
    let y = gpu.tensor(&[l.cout * oh * ow]);
    let (vin, vout) = (
        View {
            layout: lin,
            ..View::chw(&x)
        },
        View {
            layout: lout,
            ..View::chw(&y)
        },
    );
    let mut trials = Vec::new();
    for tiling in candidates(gpu, conv) {
        let mut list = CommandList::new();
        conv.record_with(gpu, &mut list, ConvCall::new(vin, (h, w), vout).labeled("tune"), tiling);
        gpu.prepare(&list)?;
        gpu.run(&list)?;
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let t = Instant::now();
            gpu.run(&list)?;
            best = best.min(t.elapsed().as_secs_f64());
        }
        trials.push(Trial { tiling, seconds: best });
    }
    let fastest = trials
        .iter()
        .min_by(|a, b| a.seconds.total_cmp(&b.seconds))
        .cloned()
        .ok_or_else(|| Error::Gpu(format!("no convolution tiling runs on {}", gpu.adapter_name)))?;
    let best = fastest.tiling;
    let key = layer_key(conv, h, w, lin, lout);
    with_table(gpu, |t| {
        t.entries.insert(key.clone(), best);
        if let Some(path) = &t.path
            && let Err(e) = write_table(path, &gpu.adapter_name, &t.entries)
        {
            eprintln!(
                "warning: could not write {}: {e} (the tuning holds for this run only)",
                path.display()
            );
        }
    });
    let tuned = Tuned {
        key,
        macs: l.macs(h, w),
        trials,
        best,
    };
    let secs = fastest.seconds;
    eprintln!(
        "tuned {}: {} ({:.1} ms, {:.1} GFLOP/s; {} candidates)",
        tuned.key,
        format_tiling(&best),
        secs * 1e3,
        2.0 * tuned.macs as f64 / secs / 1e9,
        tuned.trials.len()
    );
    LOG.lock().unwrap().push(tuned.clone());
    Ok(tuned)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tilings_round_trip_and_bad_lines_are_refused() {
        let t = ConvTiling { px: 8, cob: 16, sg: true };
        assert_eq!(parse_tiling(&format_tiling(&t)), Some(t));
        for bad in [
            "",
            "px8 cob16",
            "px3 cob16 lane",
            "px8 cob12 lane",
            "px8 cob16 lane extra",
            "x8 cob16 lane",
        ] {
            assert_eq!(parse_tiling(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn table_files_survive_a_round_trip_and_skip_garbage() {
        let dir = std::env::temp_dir().join(format!("ddlmvs-tune-test-{}", std::process::id()));
        let path = dir.join("t.txt");
        let mut entries = BTreeMap::new();
        entries.insert(
            "conv k3 s1 p1 d1 16>16 640x480 chw>chw".to_string(),
            ConvTiling { px: 4, cob: 32, sg: false },
        );
        write_table(&path, "test adapter", &entries).unwrap();
        let mut text = std::fs::read_to_string(&path).unwrap();
        text.push_str("garbage line\nconv k1\tpx9 cob16 lane\n");
        std::fs::write(&path, text).unwrap();
        assert_eq!(read_table(&path), entries, "garbage lines skipped, the good one kept");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn sizes_are_bucketed_and_old_keys_find_their_nearest_entry() {
        assert_eq!(size_class(640 * 480), 18, "307200 px is nearer 2^18 than 2^19");
        assert_eq!(size_class(700 * 500), 18);
        assert_eq!(size_class(800 * 600), 19);
        assert_eq!(size_class(1), 0);
        let t = |px| ConvTiling { px, cob: 16, sg: false };
        let mut entries = BTreeMap::new();
        // an old file's exact-size key, and a bucketed one
        entries.insert("conv k3 s1 p1 d1 16>16 640x480 chw>chw".to_string(), t(4));
        entries.insert("conv k3 s1 p1 d1 16>16 ~4096px chw>chw".to_string(), t(16));
        entries.insert("conv k3 s1 p1 d1 16>32 ~262144px chw>chw".to_string(), t(2));
        let key = |class| format_key("conv k3 s1 p1 d1 16>16", class, Layout::Chw, Layout::Chw);
        assert_eq!(nearest_entry(&entries, &key(18)), Some(t(4)), "the old 640x480 entry is class 18");
        assert_eq!(nearest_entry(&entries, &key(17)), Some(t(4)));
        assert_eq!(nearest_entry(&entries, &key(12)), Some(t(16)));
        assert_eq!(nearest_entry(&entries, &key(15)), Some(t(4)), "a tie takes the larger size");
        let other = format_key("conv k3 s1 p1 d1 8>16", 18, Layout::Chw, Layout::Chw);
        assert_eq!(nearest_entry(&entries, &other), None, "another layer never matches");
    }
}
