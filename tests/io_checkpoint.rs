//! Torch zip checkpoints, safetensors round trips and hostile weight files.

mod common;
use common::fixture;
use common::torch::{TorchTensor, stored_zip};

use std::path::{Path, PathBuf};

use ddlmvs::io::checkpoint::{StateDict, load_torch_checkpoint, normalise_state_dict};
use ddlmvs::io::safetensors_io::{WeightFormat, load_safetensors, load_weights, save_safetensors, sniff_weight_format};

fn tmp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddlmvs_io_ckpt_{tag}_{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Checksums from the reference PyTorch `torch.load` of the same files:
/// (number of float values, sum |v|, sum v·(1-based index within its tensor)).
fn checksums(sd: &StateDict) -> (usize, f64, f64) {
    let mut abs = 0f64;
    let mut weighted = 0f64;
    for (_, t) in sd.iter() {
        for (i, &v) in t.data.iter().enumerate() {
            abs += (v as f64).abs();
            weighted += v as f64 * (i + 1) as f64;
        }
    }
    (sd.num_values(), abs, weighted)
}

/// `sd` has `n` values whose [`checksums`] are `abs` (to 1e-6 relative) and `weighted`
/// (to 1e-9 of 1.1e8).
fn assert_checksums(sd: &StateDict, n: usize, abs: f64, weighted: f64) {
    let (got_n, got_abs, got_weighted) = checksums(sd);
    println!("values {got_n}, sum|v| {got_abs}, weighted {got_weighted}");
    assert_eq!(got_n, n);
    assert!((got_abs - abs).abs() < 1e-6 * abs.abs());
    assert!((got_weighted - weighted).abs() < 1e-9 * 1.1e8);
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn patchmatchnet_checkpoint_loads_with_spec_shapes() {
    let Some(p) = fixture("weights/patchmatchnet/params_000007.ckpt") else {
        return;
    };
    let t0 = std::time::Instant::now();
    let raw = load_torch_checkpoint(&p).unwrap();
    println!("loaded {} float tensors in {:?}", raw.len(), t0.elapsed());
    // 242 entries - 34 int64 `num_batches_tracked` = 208 = 140 weights/biases + 34 BN x 2 stats.
    assert_eq!(raw.len(), 208);
    assert!(raw.names().all(|n| n.starts_with("module.")));
    assert!(raw.names().all(|n| !n.ends_with("num_batches_tracked")));
    assert_eq!(raw.names().next(), Some("module.feature.conv0.conv.weight"));
    assert_eq!(raw.names().last(), Some("module.upsample_net.res.weight"));

    let sd = normalise_state_dict(raw).unwrap();
    let means = sd.names().filter(|n| n.ends_with(".running_mean")).count();
    let vars = sd.names().filter(|n| n.ends_with(".running_var")).count();
    println!("running_mean {means}, running_var {vars}, other {}", sd.len() - means - vars);
    assert_eq!((means, vars, sd.len() - means - vars), (34, 34, 140));

    let shapes: &[(&str, &[usize])] = &[
        ("feature.conv0.conv.weight", &[8, 3, 3, 3]),
        ("feature.conv2.conv.weight", &[16, 8, 5, 5]),
        ("feature.conv8.conv.weight", &[64, 32, 5, 5]),
        ("feature.conv10.bn.running_var", &[64]),
        ("feature.output1.weight", &[64, 64, 1, 1]),
        ("feature.inner1.weight", &[64, 32, 1, 1]),
        ("feature.inner2.bias", &[64]),
        ("feature.output3.weight", &[16, 64, 1, 1]),
        ("patchmatch_1.evaluation.pixel_wise_net.conv0.conv.weight", &[16, 4, 1, 1, 1]),
        ("patchmatch_3.evaluation.pixel_wise_net.conv0.conv.weight", &[16, 8, 1, 1, 1]),
        ("patchmatch_2.evaluation.similarity_net.similarity.weight", &[1, 8, 1, 1, 1]),
        ("patchmatch_2.feature_weight_net.conv1.conv.weight", &[8, 16, 1, 1, 1]),
        ("patchmatch_1.propa_conv.weight", &[1, 16, 3, 3]),
        ("patchmatch_2.propa_conv.weight", &[16, 32, 3, 3]),
        ("patchmatch_3.propa_conv.bias", &[32]),
        ("patchmatch_3.eval_conv.weight", &[18, 64, 3, 3]),
        ("upsample_net.conv1.conv.weight", &[8, 1, 3, 3]),
        ("upsample_net.deconv.weight", &[8, 8, 3, 3]),
        ("upsample_net.bn.running_mean", &[8]),
        ("upsample_net.conv3.conv.weight", &[8, 16, 3, 3]),
        ("upsample_net.res.weight", &[1, 8, 3, 3]),
    ];
    for (name, shape) in shapes {
        let t = sd.get(name).unwrap_or_else(|| panic!("{name} missing"));
        assert_eq!(&t.shape[..], *shape, "{name}");
    }
    // Values, against torch.load of the same file.
    assert_eq!(sd.get("feature.conv0.conv.weight").unwrap().data[0], -0.39544785f32);
    assert_eq!(
        sd.get("upsample_net.bn.running_var").unwrap().data,
        [
            2.2779541015625f64,
            0.9915781021118164,
            1.0432010889053345,
            0.5589478015899658,
            1.1719639301300049,
            1.3692891597747803,
            0.9062183499336243,
            1.1552643775939941
        ]
        .map(|v| v as f32)
        .to_vec()
    );
    assert!(sd.get("patchmatch_1.propa_conv.weight").unwrap().data.iter().all(|&v| v == 0.0));
    assert_checksums(&sd, 223_848, 99988.88873849263, -110198879.79768665);
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn ddl_checkpoint_loads() {
    let Some(p) = fixture("reference/ddl/ddlmvs_seed23.ckpt") else {
        return;
    };
    let sd = normalise_state_dict(load_weights(&p).unwrap()).unwrap();
    // 274 entries - 40 `num_batches_tracked` counters.
    println!("DDL float tensors: {}", sd.len());
    assert_eq!(sd.len(), 234);
    assert_eq!(sd.get("upsample_net.mlpconv0.conv.weight").unwrap().shape, vec![16, 16, 3, 3]);
    assert!(sd.contains("upsample_net.mlpconvOut.bias"));
    assert!(!sd.contains("patchmatch_1.propa_conv.weight"));
    assert_checksums(&sd, 809_995, 111220.83720967235, -109734990.35749957);
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn safetensors_round_trip_is_identical() {
    let Some(p) = fixture("weights/patchmatchnet/params_000007.ckpt") else {
        return;
    };
    let sd = load_weights(&p).unwrap();
    let dir = tmp_dir("rt");
    let out = dir.join("pm.safetensors");
    let mut meta = std::collections::BTreeMap::new();
    meta.insert("source".to_string(), "params_000007.ckpt".to_string());
    save_safetensors(&out, &sd, Some(&meta)).unwrap();
    assert_eq!(sniff_weight_format(&out).unwrap(), WeightFormat::Safetensors);
    assert_eq!(sniff_weight_format(&p).unwrap(), WeightFormat::TorchZip);
    // Content, not extension, decides.
    let disguised = dir.join("pm.ckpt");
    std::fs::copy(&out, &disguised).unwrap();
    for back in [load_weights(&disguised).unwrap(), load_safetensors(&out).unwrap()] {
        assert_eq!(back.len(), sd.len());
        for (name, t) in sd.iter() {
            let b = back.get(name).unwrap_or_else(|| panic!("{name} missing after round trip"));
            assert_eq!(b.shape, t.shape, "{name}");
            assert!(b.data.iter().zip(&t.data).all(|(x, y)| x.to_bits() == y.to_bits()), "{name}");
        }
    }
    println!("round trip of {} tensors bit-identical", sd.len());
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------
// Hand-made checkpoints

fn unicode(out: &mut Vec<u8>, s: &str) {
    out.push(b'X');
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

fn int(out: &mut Vec<u8>, v: u32) {
    out.push(b'J');
    out.extend_from_slice(&(v as i32).to_le_bytes());
}

/// `{'epoch': 3, 'model': {name: tensor, ...}}` as torch writes it (float32 storages).
fn state_pickle(tensors: &[TorchTensor<'_>]) -> Vec<u8> {
    let mut p = vec![0x80, 2, b'}', b'('];
    unicode(&mut p, "epoch");
    int(&mut p, 3);
    unicode(&mut p, "model");
    p.extend_from_slice(b"}(");
    for t in tensors {
        unicode(&mut p, t.name);
        p.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n((");
        unicode(&mut p, "storage");
        p.extend_from_slice(format!("ctorch\n{}\n", t.storage).as_bytes());
        unicode(&mut p, t.key);
        unicode(&mut p, "cpu");
        int(&mut p, t.numel);
        p.extend_from_slice(b"tQ");
        int(&mut p, t.offset);
        p.push(b'(');
        for &s in t.size {
            int(&mut p, s);
        }
        p.extend_from_slice(b"t(");
        for &s in t.stride {
            int(&mut p, s);
        }
        p.extend_from_slice(b"t\x89ccollections\nOrderedDict\n)RtR");
    }
    p.extend_from_slice(b"uu.");
    p
}

/// One tensor `w` on storage `0`.
fn tensor_pickle(numel: u32, offset: u32, size: &[u32], stride: &[u32]) -> Vec<u8> {
    state_pickle(&[TorchTensor {
        name: "w",
        storage: "FloatStorage",
        key: "0",
        numel,
        offset,
        size,
        stride,
    }])
}

/// Tensor `name`: 3 contiguous elements from `offset` of storage `0`, declared with `numel` elements.
fn view3(name: &str, numel: u32, offset: u32) -> TorchTensor<'_> {
    TorchTensor {
        name,
        storage: "FloatStorage",
        key: "0",
        numel,
        offset,
        size: &[3],
        stride: &[1],
    }
}

fn write_zip(path: &Path, entries: &[(&str, &[u8])]) {
    std::fs::write(path, stored_zip(entries)).unwrap();
}

fn floats(n: usize) -> Vec<u8> {
    (0..n).flat_map(|i| (i as f32).to_le_bytes()).collect()
}

fn expect_err(path: &Path, wants: &[&str]) -> String {
    let e = load_weights(path).expect_err("must be refused").to_string();
    println!("{e}");
    let name = path.file_name().unwrap().to_string_lossy().to_string();
    assert!(e.contains(&name), "error must name the file: {e}");
    for w in wants {
        assert!(e.contains(w), "error must mention `{w}`: {e}");
    }
    e
}

#[test]
fn handmade_checkpoints_strides_and_bounds() {
    let dir = tmp_dir("hand");
    let p = dir.join("ok.ckpt");
    // transposed view of a 2x3 storage, offset 0
    write_zip(
        &p,
        &[
            ("arch/data.pkl", &tensor_pickle(6, 0, &[3, 2], &[1, 3])),
            ("arch/data/0", &floats(6)),
            ("arch/version", b"3\n"),
        ],
    );
    let sd = load_weights(&p).unwrap();
    assert_eq!(sd.get("w").unwrap().shape, vec![3, 2]);
    assert_eq!(sd.get("w").unwrap().data, vec![0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
    // offset and stride
    write_zip(
        &p,
        &[("arch/data.pkl", &tensor_pickle(6, 1, &[2], &[3])), ("arch/data/0", &floats(6))],
    );
    assert_eq!(load_weights(&p).unwrap().get("w").unwrap().data, vec![1.0, 4.0]);

    let oob = dir.join("oob.ckpt");
    write_zip(
        &oob,
        &[("a/data.pkl", &tensor_pickle(4, 0, &[3, 2], &[2, 1])), ("a/data/0", &floats(4))],
    );
    expect_err(&oob, &["storage with 4 elements"]);

    let short = dir.join("short.ckpt");
    write_zip(
        &short,
        &[("a/data.pkl", &tensor_pickle(10, 0, &[10], &[1])), ("a/data/0", &floats(8))],
    );
    expect_err(&short, &["a/data/0", "32 bytes"]);

    // Tensors that claim 2^31 or 2^27 elements without the bytes: refused without allocating them.
    let huge = dir.join("huge.ckpt");
    write_zip(
        &huge,
        &[
            ("a/data.pkl", &tensor_pickle(0x7fff_ffff, 0, &[0x7fff_ffff], &[1])),
            ("a/data/0", &floats(8)),
        ],
    );
    expect_err(&huge, &["too large"]);
    write_zip(
        &huge,
        &[
            ("a/data.pkl", &tensor_pickle(1 << 27, 0, &[1 << 27], &[1])),
            ("a/data/0", &floats(8)),
        ],
    );
    expect_err(&huge, &["a/data/0", "32 bytes"]);

    // Two tensors sharing a storage (as views do), then a storage re-declared larger.
    let shared = dir.join("shared.ckpt");
    let (a, b) = (view3("a", 6, 0), view3("b", 6, 3));
    write_zip(&shared, &[("a/data.pkl", &state_pickle(&[a, b])), ("a/data/0", &floats(6))]);
    let sd = load_weights(&shared).unwrap();
    assert_eq!(sd.get("b").unwrap().data, vec![3.0, 4.0, 5.0]);
    let (a, b) = (view3("a", 6, 0), view3("b", 600, 500));
    write_zip(&shared, &[("a/data.pkl", &state_pickle(&[a, b])), ("a/data/0", &floats(6))]);
    expect_err(&shared, &["storage `0`", "600"]);

    let missing = dir.join("missing.ckpt");
    write_zip(&missing, &[("a/data.pkl", &tensor_pickle(6, 0, &[6], &[1]))]);
    expect_err(&missing, &["a/data/0"]);

    let no_pkl = dir.join("nopkl.ckpt");
    write_zip(&no_pkl, &[("a/other.txt", b"hello")]);
    expect_err(&no_pkl, &["data.pkl"]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn hostile_pickle_global_is_refused() {
    let dir = tmp_dir("evil");
    let p = dir.join("evil.ckpt");
    let mut pkl = b"\x80\x02cos\nsystem\n(".to_vec();
    unicode(&mut pkl, "echo pwned > /tmp/ddlmvs_pwned");
    pkl.extend_from_slice(b"tR.");
    write_zip(&p, &[("archive/data.pkl", &pkl), ("archive/version", b"3\n")]);
    expect_err(&p, &["os.system", "refusing"]);
    assert!(!Path::new("/tmp/ddlmvs_pwned").exists());

    // STACK_GLOBAL spelling of another callable
    let mut pkl = vec![0x80, 4, 0x8c, 8];
    pkl.extend_from_slice(b"builtins");
    pkl.extend_from_slice(&[0x8c, 4]);
    pkl.extend_from_slice(b"exec");
    pkl.extend_from_slice(&[0x93, b'.']);
    write_zip(&p, &[("archive/data.pkl", &pkl)]);
    expect_err(&p, &["builtins.exec"]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn truncated_random_and_mutated_files_never_panic() {
    let dir = tmp_dir("fuzz");
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let mut rnd = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };

    let rand_path = dir.join("random.bin");
    let bytes: Vec<u8> = (0..4096).map(|_| rnd() as u8).collect();
    std::fs::write(&rand_path, &bytes).unwrap();
    expect_err(&rand_path, &["neither"]);
    let empty = dir.join("empty.bin");
    std::fs::write(&empty, b"").unwrap();
    expect_err(&empty, &["empty"]);
    let zipish = dir.join("zipish.bin");
    std::fs::write(&zipish, [b"PK\x03\x04".as_slice(), &bytes].concat()).unwrap();
    expect_err(&zipish, &["zip"]);

    if let Some(real) = fixture("weights/patchmatchnet/params_000007.ckpt") {
        let all = std::fs::read(&real).unwrap();
        let cut = dir.join("truncated.ckpt");
        for len in [10, 1000, all.len() / 2, all.len() - 30, all.len() - 1] {
            std::fs::write(&cut, &all[..len]).unwrap();
            expect_err(&cut, &[]);
        }
        // Mutations of the real pickle (memo, marks, persistent ids...), storages kept.
        let mut z = zip::ZipArchive::new(std::fs::File::open(&real).unwrap()).unwrap();
        let mut entries: Vec<(String, Vec<u8>)> = Vec::new();
        for i in 0..z.len() {
            let mut f = z.by_index(i).unwrap();
            let mut b = Vec::new();
            std::io::Read::read_to_end(&mut f, &mut b).unwrap();
            entries.push((f.name().to_string(), b));
        }
        let pkl_idx = entries.iter().position(|(n, _)| n.ends_with("data.pkl")).unwrap();
        let original = entries[pkl_idx].1.clone();
        let mp = dir.join("mutated_real.ckpt");
        let (mut ok, mut bad) = (0, 0);
        for round in 0..24 {
            let mut m = original.clone();
            if round % 4 == 3 {
                m.truncate((rnd() as usize) % m.len());
            } else {
                for _ in 0..1 + rnd() % 4 {
                    let i = (rnd() as usize) % m.len();
                    m[i] = rnd() as u8;
                }
            }
            entries[pkl_idx].1 = m;
            let refs: Vec<(&str, &[u8])> = entries.iter().map(|(n, b)| (n.as_str(), b.as_slice())).collect();
            write_zip(&mp, &refs);
            match load_weights(&mp) {
                Ok(_) => ok += 1,
                Err(e) => {
                    assert!(e.to_string().contains("mutated_real.ckpt"), "{e}");
                    bad += 1;
                }
            }
        }
        println!("mutated real pickles: {ok} loaded, {bad} refused, none panicked");
    }

    // Every truncation and many random mutations of a small valid checkpoint's pickle.
    let pkl = tensor_pickle(6, 0, &[2, 3], &[3, 1]);
    let data = floats(6);
    let p = dir.join("mut.ckpt");
    let (mut ok, mut refused) = (0, 0);
    let mut try_one = |code: &[u8]| {
        write_zip(&p, &[("a/data.pkl", code), ("a/data/0", &data)]);
        match load_weights(&p) {
            Ok(_) => ok += 1,
            Err(e) => {
                assert!(e.to_string().contains("mut.ckpt"), "{e}");
                refused += 1
            }
        }
    };
    for len in 0..pkl.len() {
        try_one(&pkl[..len]);
    }
    for _ in 0..400 {
        let mut m = pkl.clone();
        for _ in 0..1 + rnd() % 3 {
            let i = (rnd() as usize) % m.len();
            m[i] = rnd() as u8;
        }
        try_one(&m);
    }
    println!("mutated checkpoints: {ok} loaded, {refused} refused, none panicked");
    assert!(refused > pkl.len());
    let _ = std::fs::remove_dir_all(&dir);
}
