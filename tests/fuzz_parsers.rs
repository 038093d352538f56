//! Every reader of untrusted bytes against many thousands of mutated and random inputs
//! from a seeded generator: the torch checkpoint (zip container and pickle interpreter),
//! safetensors, PFM, EXR, cam.txt, pair.txt, PLY and the training checkpoint.
//!
//! Inputs: every truncation of each small valid file, mutations of valid files (bit
//! flips, bytes set to 0/0xff/0x7f/0x80 or random, insertions, deletions, duplicated
//! chunks, length and count fields set to interesting values: zip record fields, the
//! safetensors header length, number tokens of text headers; for zip checkpoints also
//! mutations of one entry re-zipped with a valid CRC, so they reach the pickle), and
//! random bytes, some behind the format's magic.
//!
//! Each case is a file in a temp folder (in /dev/shm where there is one) read by the
//! public reader. A panic (caught), a case over 10 s (a watchdog ends the process,
//! naming the case, if one never returns), an error that does not name the file, or a
//! single allocation beyond [`allocation_budget`] of the file's size fails the test,
//! naming the parser and the case. A counting global allocator records the largest
//! single allocation of each case and refuses (the process then aborts, after naming
//! the case on stderr) any request over 256 MiB.
//!
//! Reproduce one case: `DDLMVS_FUZZ_CASE=<parser>:<case> cargo test --release --test
//! fuzz_parsers -- --nocapture` with the case as the failure names it (e.g.
//! `pfm:mutate:1234`, or `pfm:#17` for the 17th case of the parser's run); it prints
//! the input.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use common::torch::{TorchTensor, stored_zip};
use ddlmvs::HostTensor;
use ddlmvs::fusion::PointCloud;
use ddlmvs::fusion::ply::{read_ply, write_ply};
use ddlmvs::io::camera::read_cam_file;
use ddlmvs::io::checkpoint::StateDict;
use ddlmvs::io::exr_io::{read_exr_channels, write_exr_channels};
use ddlmvs::io::pair::read_pair_file;
use ddlmvs::io::pfm::{encode_pfm, read_pfm};
use ddlmvs::io::safetensors_io::{encode_safetensors, load_weights};
use ddlmvs::train::init::TensorRole;
use ddlmvs::train::rng::Rng as TrainRng;
use ddlmvs::train::state::{TrainState, load_checkpoint, load_checkpoint_expecting, save_checkpoint};

// ---------------------------------------------------------------------------------------
// Allocation guard

/// A single allocation above this while a case runs is refused (the process aborts).
const HARD_LIMIT: usize = 256 << 20;

thread_local! {
    static ACTIVE: Cell<bool> = const { Cell::new(false) };
    static PEAK: Cell<usize> = const { Cell::new(0) };
    static CASE: Cell<(&'static str, u64)> = const { Cell::new(("", 0)) };
}

struct Guard;

/// Records `size` for the running case; false (refuse) when it is over [`HARD_LIMIT`].
fn admit(size: usize) -> bool {
    if !ACTIVE.try_with(Cell::get).unwrap_or(false) {
        return true;
    }
    let _ = PEAK.try_with(|p| p.set(p.get().max(size)));
    if size <= HARD_LIMIT {
        return true;
    }
    // no allocation from here on: the message is assembled on the stack
    let (parser, seed) = CASE.try_with(Cell::get).unwrap_or(("?", 0));
    let mut digits = [0u8; 20];
    let mut n = seed;
    let mut i = digits.len();
    loop {
        i -= 1;
        digits[i] = b'0' + (n % 10) as u8;
        n /= 10;
        if n == 0 {
            break;
        }
    }
    let mut e = std::io::stderr();
    let _ = e.write_all(b"\nfuzz_parsers: refusing an allocation over 256 MiB in parser ");
    let _ = e.write_all(parser.as_bytes());
    let _ = e.write_all(b", case number ");
    let _ = e.write_all(&digits[i..]);
    let _ = e.write_all(b" of its run (DDLMVS_FUZZ_CASE=<parser>:#<number> runs it alone)\n");
    false
}

unsafe impl GlobalAlloc for Guard {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if admit(l.size()) {
            unsafe { System.alloc(l) }
        } else {
            std::ptr::null_mut()
        }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        if admit(l.size()) {
            unsafe { System.alloc_zeroed(l) }
        } else {
            std::ptr::null_mut()
        }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        if admit(new) {
            unsafe { System.realloc(p, l, new) }
        } else {
            std::ptr::null_mut()
        }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static GUARD: Guard = Guard;

/// The largest single allocation a reader may make for a `len`-byte file: a constant for
/// buffers and tables, plus a multiple of the file: 32 for plain formats (f16 tensors
/// decode to twice their bytes; the pickle stack holds 24-byte values), the largest
/// expansion of its compression for EXR.
fn allocation_budget(len: usize, expansion: usize) -> usize {
    (4 << 20) + expansion * len
}

// ---------------------------------------------------------------------------------------
// Seeded generator

/// SplitMix64: every case's input follows from its seed alone.
struct Gen(u64);

impl Gen {
    fn new(seed: u64) -> Self {
        Gen(seed ^ 0x6a09_e667_f3bc_c908)
    }
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        if n == 0 { 0 } else { (self.next() % n as u64) as usize }
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
    fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }
}

const INTERESTING_BYTES: [u8; 4] = [0x00, 0xff, 0x7f, 0x80];

/// Values written over length and count fields.
fn interesting_ints(len: usize) -> Vec<u64> {
    let l = len as u64;
    vec![
        0,
        1,
        2,
        0x7f,
        0x80,
        0xff,
        0xffff,
        0x7fff_ffff,
        0x8000_0000,
        0xffff_ffff,
        l,
        l + 1,
        l.saturating_sub(1),
        1 << 32,
        1 << 40,
        1 << 62,
        u64::MAX,
        u64::MAX - 7,
    ]
}

/// Text put in place of a number token.
const INTERESTING_TOKENS: [&str; 16] = [
    "0",
    "-1",
    "1",
    "nan",
    "inf",
    "-inf",
    "1e39",
    "-0",
    "4294967295",
    "4294967296",
    "18446744073709551615",
    "99999999999999999999",
    "9223372036854775807",
    "",
    "0x10",
    "2.5",
];

/// Overwrites `w` bytes at `at` (clamped) with `v`, little- or big-endian.
fn write_int(d: &mut [u8], at: usize, w: usize, v: u64, big: bool) {
    let bytes = if big {
        v.to_be_bytes()[8 - w..].to_vec()
    } else {
        v.to_le_bytes()[..w].to_vec()
    };
    for (k, b) in bytes.into_iter().enumerate() {
        if let Some(slot) = d.get_mut(at + k) {
            *slot = b;
        }
    }
}

/// Byte ranges of number-like tokens (digits, sign, point, exponent).
fn number_tokens(d: &[u8]) -> Vec<(usize, usize)> {
    let num = |b: u8| b.is_ascii_digit() || b == b'.' || b == b'-' || b == b'+' || b == b'e';
    let mut out = Vec::new();
    let mut i = 0;
    while i < d.len() {
        if d[i].is_ascii_digit() {
            let mut s = i;
            while s > 0 && num(d[s - 1]) {
                s -= 1;
            }
            let mut e = i;
            while e < d.len() && num(d[e]) {
                e += 1;
            }
            out.push((s, e));
            i = e;
        } else {
            i += 1;
        }
    }
    out
}

/// Offsets of the size, count and offset fields after each zip record signature.
fn zip_fields(d: &[u8]) -> Vec<(usize, usize)> {
    const LOCAL: &[(usize, usize)] = &[(8, 2), (14, 4), (18, 4), (22, 4), (26, 2), (28, 2)];
    const CENTRAL: &[(usize, usize)] = &[(10, 2), (16, 4), (20, 4), (24, 4), (28, 2), (30, 2), (32, 2), (42, 4)];
    const END: &[(usize, usize)] = &[(4, 2), (6, 2), (8, 2), (10, 2), (12, 4), (16, 4), (20, 2)];
    const END64: &[(usize, usize)] = &[(4, 8), (24, 8), (32, 8), (40, 8), (48, 8)];
    const LOC64: &[(usize, usize)] = &[(4, 4), (8, 8), (16, 4)];
    let mut out = Vec::new();
    for i in 0..d.len().saturating_sub(4) {
        let table = match &d[i..i + 4] {
            b"PK\x03\x04" => LOCAL,
            b"PK\x01\x02" => CENTRAL,
            b"PK\x05\x06" => END,
            b"PK\x06\x06" => END64,
            b"PK\x06\x07" => LOC64,
            _ => continue,
        };
        out.extend(table.iter().map(|&(o, w)| (i + o, w)));
    }
    out
}

/// How an input is structured, for the structure-aware mutations.
#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Binary,
    Text,
    Zip,
    /// safetensors: an 8-byte header length, then JSON.
    Tensors,
}

/// One random mutation of `d`.
fn mutate_once(g: &mut Gen, d: &mut Vec<u8>, kind: Kind) {
    let len = d.len();
    match g.below(11) {
        0 => {
            // bit flips
            for _ in 0..1 + g.below(4) {
                if len > 0 {
                    let i = g.below(len);
                    d[i] ^= 1 << g.below(8);
                }
            }
        }
        1 if len > 0 => {
            let i = g.below(len);
            d[i] = *g.pick(&INTERESTING_BYTES);
        }
        2 if len > 0 => {
            let i = g.below(len);
            d[i] = g.next() as u8;
        }
        3 => {
            let at = g.below(len + 1);
            let n = 1 + g.below(16);
            let ins = if g.below(2) == 0 {
                g.bytes(n)
            } else {
                vec![*g.pick(&INTERESTING_BYTES); n]
            };
            d.splice(at..at, ins);
        }
        4 if len > 0 => {
            let at = g.below(len);
            let n = (1 + g.below(32)).min(len - at);
            d.drain(at..at + n);
        }
        5 => d.truncate(g.below(len + 1)),
        6 if len > 1 => {
            // duplicate a chunk elsewhere
            let a = g.below(len);
            let n = (1 + g.below(64)).min(len - a);
            let chunk = d[a..a + n].to_vec();
            let at = g.below(len + 1);
            d.splice(at..at, chunk);
        }
        _ => length_field_edit(g, d, kind),
    }
}

/// Overwrites a length/count field (or, in text, a number) with an interesting value.
fn length_field_edit(g: &mut Gen, d: &mut [u8], kind: Kind) {
    let len = d.len();
    let v = *g.pick(&interesting_ints(len));
    match kind {
        Kind::Zip => {
            let fields = zip_fields(d);
            if !fields.is_empty() {
                let &(at, w) = g.pick(&fields);
                write_int(d, at, w, v, false);
                return;
            }
        }
        Kind::Tensors if g.below(3) == 0 => {
            write_int(d, 0, 8, v, false);
            return;
        }
        _ => {}
    }
    let toks = number_tokens(d);
    if (kind == Kind::Text || kind == Kind::Tensors || g.below(2) == 0) && !toks.is_empty() {
        // a number token, replaced in place (padded with spaces: the rest stays where it was)
        let &(s, e) = g.pick(&toks);
        let mut repl = g.pick(&INTERESTING_TOKENS).as_bytes().to_vec();
        repl.resize(e - s, b' ');
        d[s..e].copy_from_slice(&repl);
        return;
    }
    if len > 0 {
        let w = *g.pick(&[1usize, 2, 4, 8]);
        let at = g.below(len);
        let big = g.below(2) == 0;
        write_int(d, at, w, v, big);
    }
}

/// Replaces a number token with an interesting one of any length (text formats).
fn token_replace(g: &mut Gen, d: &mut Vec<u8>) {
    let toks = number_tokens(d);
    if toks.is_empty() {
        return;
    }
    let &(s, e) = g.pick(&toks);
    let t = g.pick(&INTERESTING_TOKENS).as_bytes().to_vec();
    d.splice(s..e, t);
}

/// Line-level edits of text: drop, duplicate or swap lines.
fn line_edit(g: &mut Gen, d: &mut Vec<u8>) {
    let text = String::from_utf8_lossy(d).into_owned();
    let mut lines: Vec<&str> = text.split('\n').collect();
    let n = lines.len();
    match g.below(3) {
        0 => {
            lines.remove(g.below(n));
        }
        1 => {
            let i = g.below(n);
            lines.insert(g.below(n + 1), lines[i]);
        }
        _ => lines.swap(g.below(n), g.below(n)),
    }
    *d = lines.join("\n").into_bytes();
}

// ---------------------------------------------------------------------------------------
// Corpora: valid files of each format

/// A fresh folder, in memory (/dev/shm) where there is one: tens of thousands of
/// rewrites of a file on ext4 wait for its write-back.
fn tmp_dir(tag: &str) -> PathBuf {
    let shm = Path::new("/dev/shm");
    let base = if shm.is_dir() { shm.to_path_buf() } else { std::env::temp_dir() };
    let d = base.join(format!("ddlmvs_fuzz_{tag}_{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn pfm_corpus() -> Vec<Vec<u8>> {
    let data: Vec<f32> = (0..15).map(|i| i as f32 * 0.25 - 1.0).collect();
    let mut be = b"Pf\n2 2\n1.0\n".to_vec();
    for v in [1.5f32, -2.0, 0.0, 3.0] {
        be.extend_from_slice(&v.to_be_bytes());
    }
    vec![encode_pfm(5, 3, &data).unwrap(), encode_pfm(1, 1, &[7.0]).unwrap(), be]
}

/// A well-formed MVSNet `cam.txt` (the camera parser's unit tests read it too).
const CAM: &str = include_str!("common/sample_cam.txt");

fn cam_corpus() -> Vec<Vec<u8>> {
    vec![
        CAM.as_bytes().to_vec(),
        CAM.replace('\n', "\r\n").into_bytes(),
        format!("\u{feff}{CAM}").into_bytes(),
    ]
}

fn pair_corpus() -> Vec<Vec<u8>> {
    vec![
        b"5\n0\n3 1 0.5 2 0.4 3 0.1\n1\n2 0 0.9 2 0.3\n2\n0\n3\n1 0 1.0\n4\n4 0 1.0 1 2.0 2 3.0 3 4.0\n".to_vec(),
        b"1\n7\n1 3 1e3\n".to_vec(),
    ]
}

fn ply_corpus(dir: &Path) -> Vec<Vec<u8>> {
    let p = dir.join("seed.ply");
    let cloud = PointCloud {
        points: (0..6).map(|i| [i as f32, -0.5 * i as f32, 1.0 + i as f32]).collect(),
        colors: (0..6).map(|i| [i as u8, 255 - i as u8, 7]).collect(),
    };
    write_ply(&p, &cloud).unwrap();
    let written = std::fs::read(&p).unwrap();
    // another layout: a leading element, doubles and ints, comments, no colours
    let mut other = b"ply\nformat binary_little_endian 1.0\ncomment made by hand\nelement camera 1\nproperty int k\n\
                      element vertex 2\nproperty double x\nproperty int16 y\nproperty float z\nproperty uchar red\nend_header\n"
        .to_vec();
    other.extend_from_slice(&9i32.to_le_bytes());
    for i in 0..2 {
        other.extend_from_slice(&(i as f64 * 1.5).to_le_bytes());
        other.extend_from_slice(&(-3i16).to_le_bytes());
        other.extend_from_slice(&2.5f32.to_le_bytes());
        other.push(200);
    }
    vec![written, other]
}

fn exr_corpus(dir: &Path) -> Vec<Vec<u8>> {
    let p = dir.join("seed.exr");
    let (w, h) = (6, 4);
    let a: Vec<f32> = (0..w * h).map(|i| i as f32 * 0.5).collect();
    let b: Vec<f32> = (0..w * h).map(|i| (i % 3) as f32).collect();
    write_exr_channels(&p, w, h, &[("mu0", &a), ("pi0", &b), ("mode", &b)]).unwrap();
    let rle = std::fs::read(&p).unwrap();
    write_exr_channels(&p, 1, 1, &[("edge", &[0.25])]).unwrap();
    let tiny = std::fs::read(&p).unwrap();
    vec![rle, tiny]
}

fn safetensors_corpus() -> Vec<Vec<u8>> {
    let mut sd = StateDict::new();
    sd.insert("conv.weight", HostTensor::new(vec![2, 1, 2, 2], (0..8).map(|i| i as f32).collect()));
    sd.insert("conv.bias", HostTensor::new(vec![2], vec![0.5, -0.5]));
    sd.insert("scalar", HostTensor::new(vec![], vec![3.0]));
    let mut meta = BTreeMap::new();
    meta.insert("source".to_string(), "fuzz".to_string());
    let f32s = encode_safetensors(&sd, Some(&meta)).unwrap();
    // other dtypes: f16, bf16, f64, i64 (dropped), an empty tensor
    use safetensors::{Dtype, tensor::TensorView};
    let f16: Vec<u8> = [0x3c00u16, 0xc000, 0x7bff].iter().flat_map(|v| v.to_le_bytes()).collect();
    let bf16: Vec<u8> = [0x3f80u16, 0x4000].iter().flat_map(|v| v.to_le_bytes()).collect();
    let f64b: Vec<u8> = [1.5f64, -0.25].iter().flat_map(|v| v.to_le_bytes()).collect();
    let i64b = 5i64.to_le_bytes().to_vec();
    let views = vec![
        ("h", TensorView::new(Dtype::F16, vec![3], &f16).unwrap()),
        ("b", TensorView::new(Dtype::BF16, vec![2, 1], &bf16).unwrap()),
        ("d", TensorView::new(Dtype::F64, vec![2], &f64b).unwrap()),
        ("n", TensorView::new(Dtype::I64, vec![], &i64b).unwrap()),
        ("e", TensorView::new(Dtype::F32, vec![0, 3], &[]).unwrap()),
    ];
    let mixed = safetensors::serialize(views, None).unwrap();
    vec![f32s, mixed]
}

// ---- torch zip checkpoints, pickles written as torch.save writes them ----

/// A pickle writer for the opcodes torch.save uses (protocol 2, memoised).
struct Pickle {
    out: Vec<u8>,
    memo: u32,
}

impl Pickle {
    fn new() -> Self {
        Pickle {
            out: vec![0x80, 2],
            memo: 0,
        }
    }
    fn put(&mut self) {
        if self.memo < 256 {
            self.out.extend_from_slice(&[b'q', self.memo as u8]);
        } else {
            self.out.push(b'r');
            self.out.extend_from_slice(&self.memo.to_le_bytes());
        }
        self.memo += 1;
    }
    fn str(&mut self, s: &str) {
        self.out.push(b'X');
        self.out.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.memoised(s.as_bytes());
    }
    fn int(&mut self, v: u32) {
        match v {
            0..=0xff => self.out.extend_from_slice(&[b'K', v as u8]),
            0x100..=0xffff => {
                self.out.push(b'M');
                self.out.extend_from_slice(&(v as u16).to_le_bytes());
            }
            _ => {
                self.out.push(b'J');
                self.out.extend_from_slice(&(v as i32).to_le_bytes());
            }
        }
    }
    fn global(&mut self, module: &str, name: &str) {
        self.memoised(format!("c{module}\n{name}\n").as_bytes());
    }
    fn ints_tuple(&mut self, v: &[u32]) {
        match v.len() {
            0 => self.out.push(b')'),
            1..=3 => {
                for &x in v {
                    self.int(x);
                }
                self.out.push(0x84 + v.len() as u8);
            }
            _ => {
                self.out.push(b'(');
                for &x in v {
                    self.int(x);
                }
                self.out.push(b't');
            }
        }
        self.put();
    }
    /// `op` (a tuple or a call), its result memoised.
    fn memoised(&mut self, op: &[u8]) {
        self.out.extend_from_slice(op);
        self.put();
    }
    /// `OrderedDict()`, memoised.
    fn empty_ordered_dict(&mut self) {
        self.global("collections", "OrderedDict");
        self.memoised(b")R");
    }
    /// `_rebuild_tensor_v2(persistent storage, offset, size, stride, False, OrderedDict())`,
    /// optionally wrapped in `_rebuild_parameter`.
    fn tensor(&mut self, t: &TorchTensor<'_>, parameter: bool) {
        if parameter {
            self.global("torch._utils", "_rebuild_parameter");
        }
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.out.extend_from_slice(b"((");
        self.str("storage");
        self.global("torch", t.storage);
        self.str(t.key);
        self.str("cpu");
        self.int(t.numel);
        self.memoised(b"t");
        self.out.push(b'Q');
        self.int(t.offset);
        self.ints_tuple(t.size);
        self.ints_tuple(t.stride);
        self.out.push(0x89);
        self.empty_ordered_dict();
        self.memoised(b"t");
        self.memoised(b"R");
        if parameter {
            self.out.push(0x88);
            self.empty_ordered_dict();
            self.memoised(b"\x87");
            self.memoised(b"R");
        }
    }
}

/// `{'epoch': 7, 'model': OrderedDict(tensors)}` and its archive entries.
fn torch_entries(prefix: &str, tensors: &[TorchTensor<'_>], blobs: &[(&str, Vec<u8>)]) -> Vec<(String, Vec<u8>)> {
    let mut p = Pickle::new();
    p.memoised(b"}");
    p.out.push(b'(');
    p.str("epoch");
    p.int(7);
    p.str("model");
    p.empty_ordered_dict();
    p.out.push(b'(');
    for (i, t) in tensors.iter().enumerate() {
        p.str(t.name);
        p.tensor(t, i % 2 == 1);
    }
    p.memoised(b"u}");
    p.out.extend_from_slice(b"bu.");
    let mut e = vec![(format!("{prefix}/data.pkl"), p.out)];
    e.push((format!("{prefix}/byteorder"), b"little".to_vec()));
    for (k, b) in blobs {
        e.push((format!("{prefix}/data/{k}"), b.clone()));
    }
    e.push((format!("{prefix}/version"), b"3\n".to_vec()));
    e
}

/// A [`TorchTensor`] as a table row: (name, storage class, storage key, storage elements,
/// offset, size, stride).
type TorchTensorRow = (&'static str, &'static str, &'static str, u32, u32, &'static [u32], &'static [u32]);

/// Small checkpoints: float32, a transposed view, a shared storage, float16, float64 and
/// an int64 `num_batches_tracked`.
fn torch_corpus() -> Vec<Vec<(String, Vec<u8>)>> {
    let f32s = |n: usize| -> Vec<u8> { (0..n).flat_map(|i| (i as f32 * 0.5).to_le_bytes()).collect() };
    let table: [TorchTensorRow; 6] = [
        ("module.conv.weight", "FloatStorage", "0", 6, 0, &[2, 3], &[3, 1]),
        ("module.conv.t", "FloatStorage", "0", 6, 0, &[3, 2], &[1, 3]),
        ("module.bn.bias", "FloatStorage", "1", 4, 1, &[3], &[1]),
        ("module.bn.num_batches_tracked", "LongStorage", "2", 1, 0, &[], &[]),
        ("module.half", "HalfStorage", "3", 4, 0, &[2, 2], &[2, 1]),
        ("module.double", "DoubleStorage", "4", 2, 0, &[1, 1, 1, 2], &[2, 2, 2, 1]),
    ];
    let tensors = table.map(|(name, storage, key, numel, offset, size, stride)| TorchTensor {
        name,
        storage,
        key,
        numel,
        offset,
        size,
        stride,
    });
    let half: Vec<u8> = [0x3c00u16, 0xc000, 0x0001, 0x7bff].iter().flat_map(|v| v.to_le_bytes()).collect();
    let double: Vec<u8> = [1.5f64, -0.25].iter().flat_map(|v| v.to_le_bytes()).collect();
    let blobs = [
        ("0", f32s(6)),
        ("1", f32s(4)),
        ("2", 3i64.to_le_bytes().to_vec()),
        ("3", half),
        ("4", double),
    ];
    let one = [TorchTensor {
        name: "w",
        storage: "FloatStorage",
        key: "0",
        numel: 2,
        offset: 0,
        size: &[2],
        stride: &[1],
    }];
    vec![
        torch_entries("archive", &tensors, &blobs),
        torch_entries("a", &one, &[("0", f32s(2))]),
    ]
}

/// The entries of the real PatchmatchNet checkpoint, when the fixture is there.
fn real_torch_entries() -> Option<Vec<(String, Vec<u8>)>> {
    let p = common::fixture("weights/patchmatchnet/params_000007.ckpt")?;
    let mut z = zip::ZipArchive::new(std::fs::File::open(&p).unwrap()).unwrap();
    let mut entries = Vec::new();
    for i in 0..z.len() {
        let mut f = z.by_index(i).unwrap();
        let mut b = Vec::new();
        std::io::Read::read_to_end(&mut f, &mut b).unwrap();
        entries.push((f.name().to_string(), b));
    }
    Some(entries)
}

// ---- training checkpoints ----

/// Two tensors of `load_checkpoint_expecting`'s list: a learnable weight (with moments)
/// and a running mean (without).
fn small_train_expected() -> Vec<(String, Vec<usize>, TensorRole)> {
    vec![
        ("conv.weight".into(), vec![2, 1, 1, 2], TensorRole::Weight),
        ("bn.running_mean".into(), vec![2], TensorRole::RunningMean),
    ]
}

fn train_corpus(dir: &Path) -> Vec<u8> {
    let mut params = StateDict::new();
    params.insert("conv.weight", HostTensor::new(vec![2, 1, 1, 2], vec![0.5, -1.0, 2.0, 0.25]));
    params.insert("bn.running_mean", HostTensor::new(vec![2], vec![0.0, 1.0]));
    let mut m = StateDict::new();
    m.insert("conv.weight", HostTensor::new(vec![2, 1, 1, 2], vec![0.1; 4]));
    let mut v = StateDict::new();
    v.insert("conv.weight", HostTensor::new(vec![2, 1, 1, 2], vec![0.01; 4]));
    let state = TrainState {
        step: 42,
        params,
        adam_m: m,
        adam_v: v,
        rng: TrainRng::new(9),
        config: "{\"lr\":0.001}".into(),
    };
    saved_canonically(dir, &state)
}

fn real_train_checkpoint(dir: &Path) -> Vec<u8> {
    saved_canonically(dir, &TrainState::fresh(3, "{}"))
}

/// `save_checkpoint`'s file with its metadata entries in sorted order. The safetensors
/// crate writes metadata from a hash map, in a different order in every process; the
/// corpus must be the same bytes in every run for a case seed to name one input.
fn saved_canonically(dir: &Path, state: &TrainState) -> Vec<u8> {
    let p = dir.join("seed_train.safetensors");
    save_checkpoint(&p, state).unwrap();
    let (sd, meta) = ddlmvs::io::safetensors_io::parse_safetensors(&std::fs::read(&p).unwrap(), &p).unwrap();
    canonical_safetensors(&sd, &meta)
}

/// A JSON string as serde_json writes it.
fn json_string(s: &str) -> String {
    let mut o = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => o.push_str("\\\""),
            '\\' => o.push_str("\\\\"),
            '\n' => o.push_str("\\n"),
            '\r' => o.push_str("\\r"),
            '\t' => o.push_str("\\t"),
            c if (c as u32) < 0x20 => o.push_str(&format!("\\u{:04x}", c as u32)),
            c => o.push(c),
        }
    }
    o.push('"');
    o
}

/// float32 safetensors bytes with the metadata in sorted order and the tensors in `sd`'s.
fn canonical_safetensors(sd: &StateDict, meta: &BTreeMap<String, String>) -> Vec<u8> {
    let meta_json: Vec<String> = meta.iter().map(|(k, v)| format!("{}:{}", json_string(k), json_string(v))).collect();
    let mut entries = vec![format!("\"__metadata__\":{{{}}}", meta_json.join(","))];
    let mut data = Vec::new();
    for (name, t) in sd.iter() {
        let start = data.len();
        data.extend(t.data.iter().flat_map(|v| v.to_le_bytes()));
        let shape: Vec<String> = t.shape.iter().map(usize::to_string).collect();
        entries.push(format!(
            "{}:{{\"dtype\":\"F32\",\"shape\":[{}],\"data_offsets\":[{start},{}]}}",
            json_string(name),
            shape.join(","),
            data.len()
        ));
    }
    let mut header = format!("{{{}}}", entries.join(",")).into_bytes();
    header.resize(header.len().next_multiple_of(8), b' ');
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend(header);
    out.extend(data);
    out
}

// ---------------------------------------------------------------------------------------
// Cases and the runner

/// A reader under test: reads the file, returns Ok(()) or the error text.
type Reader = fn(&Path) -> Result<(), String>;

fn err<T>(r: ddlmvs::Result<T>) -> Result<(), String> {
    r.map(|_| ()).map_err(|e| e.to_string())
}

/// How one case's input is made.
#[derive(Clone)]
enum Recipe {
    /// corpus file `k` cut to `n` bytes
    Truncate(usize, usize),
    /// 1..=4 random mutations of a corpus file, from the seed
    Mutate(u64),
    /// random bytes (sometimes behind the format's magic), from the seed
    Random(u64),
    /// zip archives: mutations of one entry, re-zipped (valid CRCs), from the seed
    Entry(u64),
}

impl std::fmt::Display for Recipe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Recipe::Truncate(k, n) => write!(f, "truncate:{k}:{n}"),
            Recipe::Mutate(s) => write!(f, "mutate:{s}"),
            Recipe::Random(s) => write!(f, "random:{s}"),
            Recipe::Entry(s) => write!(f, "entry:{s}"),
        }
    }
}

/// A case as `DDLMVS_FUZZ_CASE` gives it: a recipe, or `#N` for the run's N-th case.
enum Pick {
    Recipe(Recipe),
    Index(usize),
}

fn parse_pick(s: &str) -> Option<Pick> {
    match s.strip_prefix('#') {
        Some(n) => n.parse().ok().map(Pick::Index),
        None => parse_recipe(s).map(Pick::Recipe),
    }
}

fn parse_recipe(s: &str) -> Option<Recipe> {
    let mut it = s.split(':');
    let kind = it.next()?;
    let a: u64 = it.next()?.parse().ok()?;
    Some(match kind {
        "truncate" => Recipe::Truncate(a as usize, it.next()?.parse().ok()?),
        "mutate" => Recipe::Mutate(a),
        "random" => Recipe::Random(a),
        "entry" => Recipe::Entry(a),
        _ => return None,
    })
}

/// One parser's fuzzing plan.
struct Target {
    name: &'static str,
    /// file name the reader is given (its errors must name it)
    file: &'static str,
    kind: Kind,
    read: Reader,
    corpus: Vec<Vec<u8>>,
    /// for zip formats: the corpus as entries, for [`Recipe::Entry`]
    entries: Vec<Vec<(String, Vec<u8>)>>,
    /// magic prefixes for random inputs
    magics: &'static [&'static str],
    mutations: u64,
    randoms: u64,
    entry_mutations: u64,
    /// truncate corpus files of at most this many bytes at every length
    truncate_all_up_to: usize,
    /// allocation budget per file byte (see [`allocation_budget`])
    expansion: usize,
}

impl Target {
    fn recipes(&self) -> Vec<Recipe> {
        let mut r = Vec::new();
        for (k, c) in self.corpus.iter().enumerate() {
            if c.len() <= self.truncate_all_up_to {
                r.extend((0..c.len()).map(|n| Recipe::Truncate(k, n)));
            }
        }
        let base = fxhash(self.name);
        r.extend((0..self.mutations).map(|i| Recipe::Mutate(base ^ (i << 2))));
        r.extend((0..self.randoms).map(|i| Recipe::Random(base ^ (i << 2 | 1))));
        r.extend((0..self.entry_mutations).map(|i| Recipe::Entry(base ^ (i << 2 | 2))));
        r
    }

    fn input(&self, recipe: &Recipe) -> Vec<u8> {
        match *recipe {
            Recipe::Truncate(k, n) => self.corpus[k][..n].to_vec(),
            Recipe::Mutate(seed) => {
                let mut g = Gen::new(seed);
                let mut d = g.pick(&self.corpus).clone();
                for _ in 0..1 + g.below(4) {
                    match (self.kind, g.below(4)) {
                        (Kind::Text, 0) => token_replace(&mut g, &mut d),
                        (Kind::Text, 1) => line_edit(&mut g, &mut d),
                        _ => mutate_once(&mut g, &mut d, self.kind),
                    }
                }
                d
            }
            Recipe::Random(seed) => {
                let mut g = Gen::new(seed);
                let cap = if g.below(4) == 0 { 4096 } else { 128 };
                let n = g.below(cap);
                let mut d = Vec::new();
                if !self.magics.is_empty() && g.below(2) == 0 {
                    d.extend_from_slice(g.pick(self.magics).as_bytes());
                }
                d.extend(g.bytes(n));
                d
            }
            Recipe::Entry(seed) => {
                let mut g = Gen::new(seed);
                let mut entries = g.pick(&self.entries).clone();
                let i = if g.below(2) == 0 { 0 } else { g.below(entries.len()) }; // data.pkl half the time
                for _ in 0..1 + g.below(3) {
                    mutate_once(&mut g, &mut entries[i].1, Kind::Binary);
                }
                if g.below(8) == 0 {
                    // a renamed or dropped entry
                    let j = g.below(entries.len());
                    if g.below(2) == 0 {
                        entries.remove(j);
                    } else {
                        entries[j].0.push('x');
                    }
                }
                stored_zip(&entries)
            }
        }
    }
}

fn fxhash(s: &str) -> u64 {
    s.bytes()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// Per-parser figures.
#[derive(Default)]
struct Tally {
    cases: usize,
    ok: usize,
    refused: usize,
    slowest: f64,
    /// largest (single allocation, its budget), by share of the budget
    worst_alloc: (usize, usize),
    failures: Vec<String>,
}

/// A case that takes longer is a hang. Cases take milliseconds; the limit is
/// far above that so that a slow or loaded machine never trips it (the
/// result must not depend on the machine's speed).
const HANG_SECONDS: u64 = 10;

/// Held by each test for its whole run: the watchdog watches one case at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// The case in progress, for the watchdog: (started, description).
static WATCH: Mutex<Option<(Instant, String)>> = Mutex::new(None);

/// Ends the process, naming the case, when one runs for more than
/// [`HANG_SECONDS`] (a hang: the reader cannot be stopped any other way).
fn start_watchdog() {
    static STARTED: std::sync::Once = std::sync::Once::new();
    STARTED.call_once(|| {
        std::thread::spawn(|| {
            loop {
                std::thread::sleep(Duration::from_millis(50));
                let w = WATCH.lock().unwrap_or_else(|e| e.into_inner());
                if let Some((t0, case)) = &*w
                    && t0.elapsed() > Duration::from_secs(HANG_SECONDS)
                {
                    let msg = format!("\nfuzz_parsers: FAIL {case}: no answer within {HANG_SECONDS} s (hang?)\n");
                    let _ = std::io::stderr().write_all(msg.as_bytes());
                    std::process::exit(101);
                }
            }
        });
    });
}

/// Runs `read` on `path` under the allocation guard; (result or panic message, peak, seconds).
fn guarded(read: Reader, path: &Path, name: &'static str, i: u64) -> (Result<Result<(), String>, String>, usize, f64) {
    CASE.with(|c| c.set((name, i)));
    PEAK.with(|c| c.set(0));
    let t0 = Instant::now();
    ACTIVE.with(|a| a.set(true));
    let result = std::panic::catch_unwind(|| read(path));
    ACTIVE.with(|a| a.set(false));
    let seconds = t0.elapsed().as_secs_f64();
    let result = result.map_err(|e| {
        e.downcast_ref::<String>()
            .cloned()
            .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default()
    });
    (result, PEAK.with(Cell::get), seconds)
}

/// Runs every recipe of `t` (or the one picked) through its reader.
fn run_target(t: &Target, dir: &Path, only: Option<&Pick>) -> Tally {
    start_watchdog();
    let path = dir.join(t.file);
    let recipes = match only {
        Some(Pick::Recipe(r)) => vec![r.clone()],
        Some(Pick::Index(i)) => vec![t.recipes().get(*i).expect("DDLMVS_FUZZ_CASE: no such case index").clone()],
        None => t.recipes(),
    };
    let mut tally = Tally::default();
    for (i, recipe) in recipes.iter().enumerate() {
        let bytes = t.input(recipe);
        if only.is_some() {
            println!(
                "{} case {recipe}: {} bytes: {:02x?}",
                t.name,
                bytes.len(),
                &bytes[..bytes.len().min(512)]
            );
        }
        std::fs::write(&path, &bytes).unwrap();
        let case = format!("parser {} case {recipe} (#{i})", t.name);
        *WATCH.lock().unwrap() = Some((Instant::now(), case.clone()));
        let (result, peak, seconds) = guarded(t.read, &path, t.name, i as u64);
        *WATCH.lock().unwrap() = None;
        tally.cases += 1;
        tally.slowest = tally.slowest.max(seconds);
        let budget = allocation_budget(bytes.len(), t.expansion);
        if peak as u128 * tally.worst_alloc.1.max(1) as u128 >= tally.worst_alloc.0 as u128 * budget as u128 {
            tally.worst_alloc = (peak, budget);
        }
        if peak > budget {
            tally
                .failures
                .push(format!("{case}: allocated {peak} bytes at once for a {}-byte file", bytes.len()));
        }
        if seconds > 1.0 {
            tally.failures.push(format!("{case}: took {seconds:.2} s"));
        }
        match result {
            Err(panic) => tally.failures.push(format!("{case}: panicked: {panic}")),
            Ok(Ok(())) => tally.ok += 1,
            Ok(Err(e)) => {
                tally.refused += 1;
                if !e.contains(t.file) {
                    tally.failures.push(format!("{case}: error does not name the file: {e}"));
                }
            }
        }
    }
    tally
}

impl Target {
    /// A target with the usual plan: 15000 mutations, 3000 random inputs, every truncation
    /// of corpus files up to 4 KiB, 32 bytes of allocation per file byte, no zip entries.
    fn new(
        name: &'static str,
        file: &'static str,
        kind: Kind,
        read: Reader,
        corpus: Vec<Vec<u8>>,
        magics: &'static [&'static str],
    ) -> Target {
        Target {
            name,
            file,
            kind,
            read,
            corpus,
            entries: Vec::new(),
            magics,
            mutations: 15000,
            randoms: 3000,
            entry_mutations: 0,
            truncate_all_up_to: 4096,
            expansion: 32,
        }
    }
}

fn targets(dir: &Path) -> Vec<Target> {
    let torch = torch_corpus();
    let real = real_torch_entries();
    let torch_files: Vec<Vec<u8>> = torch.iter().map(|e| stored_zip(e)).collect();
    let train_small = train_corpus(dir);
    let torch_magics = &["PK\x03\x04", "PK\x05\x06"];
    let tensor_magics = &["\x40\x00\x00\x00\x00\x00\x00\x00{", "\x08\x00\x00\x00\x00\x00\x00\x00{\"a\":{}}"];
    let ply_magics = &["ply\nformat binary_little_endian 1.0\nelement vertex 1\nend_header\n"];
    let mut v = vec![
        Target {
            entries: torch,
            mutations: 6000,
            randoms: 2000,
            entry_mutations: 8000,
            ..Target::new(
                "torch-checkpoint",
                "fuzz_case.ckpt",
                Kind::Zip,
                |p| err(load_weights(p)),
                torch_files,
                torch_magics,
            )
        },
        Target::new(
            "safetensors",
            "fuzz_case.safetensors",
            Kind::Tensors,
            |p| err(load_weights(p)),
            safetensors_corpus(),
            tensor_magics,
        ),
        Target::new(
            "pfm",
            "fuzz_case.pfm",
            Kind::Text,
            |p| err(read_pfm(p)),
            pfm_corpus(),
            &["Pf\n", "Pf\n3 2\n-1\n"],
        ),
        Target {
            expansion: 1400, // ZIP: the largest expansion read_exr_channels admits
            ..Target::new(
                "exr",
                "fuzz_case.exr",
                Kind::Binary,
                |p| err(read_exr_channels(p)),
                exr_corpus(dir),
                &["\x76\x2f\x31\x01\x02\x00\x00\x00"],
            )
        },
        Target::new(
            "cam.txt",
            "fuzz_case_cam.txt",
            Kind::Text,
            |p| err(read_cam_file(p)),
            cam_corpus(),
            &["extrinsic\n"],
        ),
        Target::new(
            "pair.txt",
            "fuzz_case_pair.txt",
            Kind::Text,
            |p| err(read_pair_file(p)),
            pair_corpus(),
            &["1\n0\n", "4294967295\n"],
        ),
        Target::new(
            "ply",
            "fuzz_case.ply",
            Kind::Text,
            |p| err(read_ply(p)),
            ply_corpus(dir),
            ply_magics,
        ),
        Target {
            mutations: 12000,
            randoms: 1000,
            ..Target::new(
                "train-checkpoint",
                "fuzz_case_train.safetensors",
                Kind::Tensors,
                |p| err(load_checkpoint_expecting(p, &small_train_expected())),
                vec![train_small],
                &[],
            )
        },
        Target {
            mutations: 300,
            randoms: 0,
            truncate_all_up_to: 0,
            ..Target::new(
                "train-checkpoint-ddl-head",
                "fuzz_case_head.safetensors",
                Kind::Tensors,
                |p| err(load_checkpoint(p)),
                vec![real_train_checkpoint(dir)],
                &[],
            )
        },
    ];
    if let Some(real) = real {
        let corpus = vec![stored_zip(&real)];
        v.push(Target {
            entries: vec![real],
            mutations: 60,
            randoms: 0,
            entry_mutations: 150,
            truncate_all_up_to: 0,
            ..Target::new(
                "torch-checkpoint-patchmatchnet",
                "fuzz_case_real.ckpt",
                Kind::Zip,
                |p| err(load_weights(p)),
                corpus,
                &[],
            )
        });
    }
    v
}

#[test]
fn parsers_survive_mutated_and_random_inputs() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tmp_dir("run");
    let only = std::env::var("DDLMVS_FUZZ_CASE").ok();
    let only = only
        .as_deref()
        .and_then(|s| s.split_once(':'))
        .map(|(p, r)| (p.to_string(), parse_pick(r).expect("DDLMVS_FUZZ_CASE: bad case")));
    let t_all = Instant::now();
    let mut failures = Vec::new();
    let mut total = 0;
    for t in targets(&dir) {
        if only.as_ref().is_some_and(|(p, _)| p != t.name) {
            continue;
        }
        // the seeds themselves must be valid, or the mutations test little
        for (k, c) in t.corpus.iter().enumerate() {
            let p = dir.join(t.file);
            std::fs::write(&p, c).unwrap();
            if let Err(e) = (t.read)(&p) {
                panic!("{} corpus file {k} ({} bytes) does not read: {e}", t.name, c.len());
            }
        }
        let t0 = Instant::now();
        let tally = run_target(&t, &dir, only.as_ref().map(|(_, r)| r));
        total += tally.cases;
        println!(
            "{:>31}: {:>5} cases ({} read, {} refused) in {:.1} s; slowest {:.1} ms; largest allocation {} B ({:.0} % of its budget)",
            t.name,
            tally.cases,
            tally.ok,
            tally.refused,
            t0.elapsed().as_secs_f64(),
            tally.slowest * 1e3,
            tally.worst_alloc.0,
            100.0 * tally.worst_alloc.0 as f64 / tally.worst_alloc.1.max(1) as f64
        );
        for f in tally.failures.iter().take(20) {
            println!("  FAIL {f}");
        }
        failures.extend(tally.failures);
    }
    println!("{total} cases in {:.1} s", t_all.elapsed().as_secs_f64());
    let _ = std::fs::remove_dir_all(&dir);
    assert!(failures.is_empty(), "{} failing cases; first: {}", failures.len(), failures[0]);
    assert!(only.is_some() || total > 100_000, "only {total} cases ran");
}

// ---------------------------------------------------------------------------------------
// Regressions: one input per bug found (by the fuzzer or the allocation audit), each
// refused quickly, with an error naming the file, within the allocation budget.

/// Index of the first occurrence of `needle` in `hay`.
fn find(hay: &[u8], needle: &[u8]) -> usize {
    hay.windows(needle.len()).position(|w| w == needle).expect("marker not found")
}

/// A one-tensor checkpoint `w` of `size`/`stride` on a FloatStorage of `numel` elements
/// whose blob has `blob` bytes.
fn one_tensor_ckpt(numel: u32, size: &'static [u32], stride: &'static [u32], blob: usize) -> Vec<(String, Vec<u8>)> {
    let t = [TorchTensor {
        name: "w",
        storage: "FloatStorage",
        key: "0",
        numel,
        offset: 0,
        size,
        stride,
    }];
    torch_entries("a", &t, &[("0", vec![0u8; blob])])
}

/// A pickle calling `_rebuild_tensor_v2` `calls` times with one argument tuple of
/// `extra` + 4 items (memoised): each call used to copy the whole tuple.
fn repeated_call_pickle(extra: usize, calls: usize) -> Vec<u8> {
    let mut p = Pickle::new();
    p.global("torch._utils", "_rebuild_tensor_v2");
    let f = p.memo - 1;
    p.out.extend_from_slice(b"((");
    p.str("storage");
    p.global("torch", "FloatStorage");
    p.str("0");
    p.str("cpu");
    p.int(1);
    p.out.extend_from_slice(b"tQ");
    p.int(0);
    p.out.extend_from_slice(b"))");
    p.out.extend(std::iter::repeat_n(b'N', extra));
    p.memoised(b"t");
    let a = p.memo - 1;
    p.out.extend_from_slice(b"00");
    for _ in 0..calls {
        p.out.extend_from_slice(&[b'h', f as u8, b'h', a as u8, b'R', b'0']);
    }
    p.out.extend_from_slice(b"}.");
    p.out
}

/// The writer's 6x4 RLE EXR with one attribute's value bytes changed at `offset`.
fn exr_with(dir: &Path, attribute: &[u8], offset: usize, value: &[u8]) -> Vec<u8> {
    let mut b = exr_corpus(dir).remove(0);
    let at = find(&b, attribute) + attribute.len() + 4 + offset; // name, type, 4-byte size, value
    b[at..at + value.len()].copy_from_slice(value);
    b
}

#[test]
fn regressions_of_fixed_bugs() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tmp_dir("regress");
    let ply_overflow = {
        // 1229782938247303441 records of 15 bytes: exactly usize::MAX bytes, so the
        // end offset wrapped around and the count reached Vec::with_capacity
        let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 1229782938247303441\nproperty float x\n\
                      property float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
            .to_vec();
        b.extend_from_slice(&[0; 30]);
        b
    };
    let repeated_calls = stored_zip(&[
        ("a/data.pkl".to_string(), repeated_call_pickle(200_000, 20_000)),
        ("a/data/0".to_string(), vec![0; 4]),
    ]);
    let declared_size = {
        // the storage entry's central-directory size says 64 MiB; the file has 4 bytes of it
        let mut b = stored_zip(&one_tensor_ckpt(1 << 24, &[1], &[1], 4));
        let mut at = find(&b, b"PK\x01\x02"); // central records, until the one of a/data/0
        while !b[at + 46..].starts_with(b"a/data/0") {
            at = at + 4 + find(&b[at + 4..], b"PK\x01\x02");
        }
        write_int(&mut b, at + 24, 4, 1 << 26, false);
        b
    };
    let stride_zero = stored_zip(&one_tensor_ckpt(1, &[1 << 24], &[0], 4));
    let exr_window = {
        // as the fuzzer found it: the optional chunkCount attribute's name corrupted (so
        // nothing cross-checks the window) and the data window 8323076 rows high
        let mut b = exr_with(&dir, b"dataWindow\0box2i\0", 12, &0x007f_0003i32.to_le_bytes());
        let at = find(&b, b"chunkCount\0");
        b[at + 3] = b'x';
        b
    };
    let exr_dwa = exr_with(&dir, b"compression\0compression\0", 0, &[8]);
    // (what, file name, reader, file bytes, what the error must say)
    let ckpt: Reader = |p| err(load_weights(p));
    let exr: Reader = |p| err(read_exr_channels(p));
    let cases: Vec<(&'static str, &'static str, Reader, Vec<u8>, &str)> = vec![
        (
            "ply: vertex count whose byte size wraps around",
            "regress.ply",
            |p| err(read_ply(p)),
            ply_overflow,
            "do not fit",
        ),
        (
            "zip: entry size field far beyond the file",
            "regress_size.ckpt",
            ckpt,
            declared_size,
            "regress_size.ckpt",
        ),
        (
            "pickle: stride-0 view of 16M elements on a 1-element storage",
            "regress_stride.ckpt",
            ckpt,
            stride_zero,
            "can hold",
        ),
        (
            "exr: data window of 6 x 8323076 in a 700-byte file",
            "regress_window.exr",
            exr,
            exr_window,
            "can hold",
        ),
        // not a bug before, a rule now: compressions without a bound on their expansion
        (
            "exr: DWAA compression (no bound on its expansion)",
            "regress_dwa.exr",
            exr,
            exr_dwa,
            "not supported",
        ),
        // last: before the fix it hung (the watchdog ends the run)
        (
            "pickle: one long argument tuple called 20000 times",
            "regress_calls.ckpt",
            ckpt,
            repeated_calls,
            "not a state dict",
        ),
    ];
    start_watchdog();
    let mut failures = Vec::new();
    for (what, file, read, bytes, want) in cases {
        let path = dir.join(file);
        std::fs::write(&path, &bytes).unwrap();
        *WATCH.lock().unwrap() = Some((Instant::now(), format!("regression {what}")));
        let (result, peak, seconds) = guarded(read, &path, "regression", 0);
        *WATCH.lock().unwrap() = None;
        let budget = allocation_budget(bytes.len(), 32);
        let verdict = match &result {
            Err(panic) => format!("panicked: {panic}"),
            Ok(Ok(())) => "read without an error".to_string(),
            Ok(Err(e)) if !e.contains(file) || !e.contains(want) => format!("error should name {file} and say `{want}`: {e}"),
            Ok(Err(_)) if peak > budget => format!("allocated {peak} bytes at once for {} bytes", bytes.len()),
            Ok(Err(_)) if seconds > 1.0 => format!("took {seconds:.2} s"),
            Ok(Err(_)) => String::new(),
        };
        println!(
            "{what}: {} bytes, {:.1} ms, largest allocation {peak} B: {}",
            bytes.len(),
            seconds * 1e3,
            result
                .as_ref()
                .map(|r| r.as_ref().err().cloned().unwrap_or_default())
                .unwrap_or_default()
        );
        if !verdict.is_empty() {
            println!("  FAIL {verdict}");
            failures.push(format!("{what}: {verdict}"));
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert!(failures.is_empty(), "{failures:#?}");
}
