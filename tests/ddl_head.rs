//! DDL-MVS head (SPEC 4.2): output kernel and U-Net against their CPU twins,
//! error reporting for bad head tensors, and parity with the reference.

mod common;
use common::{Rng, ddl_check, fixture, gpu, max_diff, share_within};
use ddlmvs::HostTensor;
use ddlmvs::gpu::CommandList;
use ddlmvs::io::safetensors_io::load_weights;
use ddlmvs::model::Weights;
use ddlmvs::model::ddl_head::{DdlHead, DdlLayers, MixtureTensors, output_cpu, record_output};
use ddlmvs::model::refinement::RefinementFront;

/// Head tensor names and shapes (PyTorch layout), BatchNorm included.
fn head_shapes() -> Vec<(String, Vec<usize>)> {
    let mut v = Vec::new();
    let p = "upsample_net";
    let bn = |v: &mut Vec<(String, Vec<usize>)>, name: String, c: usize| {
        for s in ["weight", "bias", "running_mean", "running_var"] {
            v.push((format!("{name}.{s}"), vec![c]));
        }
    };
    for (i, (ci, co, k)) in [
        (16, 16, 3),
        (16, 32, 5),
        (32, 32, 3),
        (32, 64, 5),
        (64, 64, 3),
        (64, 128, 5),
        (128, 128, 3),
    ]
    .into_iter()
    .enumerate()
    {
        v.push((format!("{p}.mlpconv{i}.conv.weight"), vec![co, ci, k, k]));
        bn(&mut v, format!("{p}.mlpconv{i}.bn"), co);
    }
    for (d, b, ci, co) in [
        ("mlpdeconv6", "bn64", 128, 64),
        ("mlpdeconv4", "bn32", 128, 32),
        ("mlpdeconv3", "bn16", 64, 16),
    ] {
        v.push((format!("{p}.{d}.weight"), vec![ci, co, 3, 3]));
        bn(&mut v, format!("{p}.{b}"), co);
    }
    v.push((format!("{p}.mlpconvOut.weight"), vec![6, 32, 1, 1]));
    v.push((format!("{p}.mlpconvOut.bias"), vec![6]));
    v
}

fn random_head_weights(seed: u64) -> Weights {
    let mut rng = Rng::new(seed);
    Weights::from_pairs(head_shapes().into_iter().map(|(n, s)| {
        let len: usize = s.iter().product();
        let data = if n.ends_with("running_var") {
            rng.vec(len, 0.5, 1.5)
        } else if n.ends_with("bn.weight") || n.contains(".bn") && n.ends_with(".weight") {
            rng.vec(len, 0.8, 1.2)
        } else {
            let fan: usize = s[1..].iter().product::<usize>().max(1);
            let a = (3.0 / fan as f32).sqrt();
            rng.vec(len, -a, a)
        };
        (n, HostTensor::new(s, data))
    }))
}

#[test]
fn output_kernel_matches_cpu() {
    let g = gpu();
    let (h, w) = (14usize, 18usize);
    let mut rng = Rng::new(31);
    let mut z = rng.vec(6 * h * w, -4.0, 4.0);
    // saturate a few logits to exercise the clamp and tanh for large |x|
    for i in (0..z.len()).step_by(37) {
        z[i] = if i % 2 == 0 { 60.0 } else { -60.0 };
    }
    let dn = rng.vec(h * w / 4, -0.2, 1.2);
    let (dmin, r) = (450.0f32, 210.0f32);
    let want = output_cpu(&z, &dn, h, w, dmin, r);
    let zt = g.upload(&[6, h, w], &z);
    let dt = g.upload(&[h / 2, w / 2], &dn);
    let range = g.uniform(bytemuck::cast_slice(&[dmin, r, 0.0, 0.0]));
    let out = MixtureTensors {
        depth: g.tensor(&[h, w]),
        mixture: g.tensor(&[6, h, w]),
        mode: g.tensor(&[h, w]),
    };
    let mut list = CommandList::new();
    record_output(&g, &mut list, &range, &dt, &zt, &out);
    g.run(&list).unwrap();
    let depth = g.read(&out.depth).unwrap();
    let mix = g.read(&out.mixture).unwrap();
    let mode = g.read(&out.mode).unwrap();
    let (da, dr) = max_diff(&depth, &want.depth);
    let (ma, mr) = max_diff(&mix, &want.mixture);
    let agree = share_within(&mode, &want.mode, 0.0);
    println!(
        "ddl_output {w}x{h}: max |gpu-cpu| depth {da:.3e} (rel {dr:.1e}), mixture {ma:.3e} (rel {mr:.1e}); tolerance 1e-6 relative to the largest value; mode agreement {agree:.4} (tolerance >= 0.995)"
    );
    assert!(dr <= 1e-6 && mr <= 1e-6);
    assert!(mix.iter().all(|v| v.is_finite()));
    assert!(agree >= 0.995);
}

#[test]
fn unet_matches_cpu() {
    let g = gpu();
    let layers = DdlLayers::load(&random_head_weights(41)).unwrap();
    let (h, w) = (16usize, 24usize);
    let mut rng = Rng::new(42);
    let cat = rng.vec(16 * h * w, 0.0, 1.0);
    let want = layers.cpu(&cat, h, w);
    let head = DdlHead::from_layers(&layers, &g);
    let (ca, cb) = (g.upload(&[8, h, w], &cat[..8 * h * w]), g.upload(&[8, h, w], &cat[8 * h * w..]));
    let mut list = CommandList::new();
    let z = head.record_unet(&g, &mut list, &ca, &cb);
    g.run(&list).unwrap();
    let got = g.read(&z).unwrap();
    let (abs, rel) = max_diff(&got, &want);
    println!(
        "DDL U-Net {w}x{h}: max |gpu-cpu| = {abs:.3e} (rel {rel:.3e}), tolerance 1e-4 rel; {} MMAC",
        head.macs(h, w) as f64 / 1e6
    );
    assert!(rel < 1e-4);
}

#[test]
fn bad_head_tensors_are_named() {
    let base = random_head_weights(5);
    assert!(DdlLayers::load(&base).is_ok());
    for name in [
        "upsample_net.mlpconv5.conv.weight",
        "upsample_net.bn32.running_var",
        "upsample_net.mlpconvOut.bias",
        "upsample_net.mlpdeconv4.weight",
    ] {
        let mut w = base.clone();
        w.tensors.remove(name);
        let e = DdlLayers::load(&w).unwrap_err().to_string();
        println!("missing {name}: {e}");
        assert!(e.contains(name) && e.contains("missing"), "{e}");
        let mut w = base.clone();
        let t = w.tensors.get_mut(name).unwrap();
        t.shape.push(1);
        let e = DdlLayers::load(&w).unwrap_err().to_string();
        println!("mis-shaped {name}: {e}");
        assert!(e.contains(name) && e.contains("shape"), "{e}");
    }
}

fn tensor<'a>(sd: &'a ddlmvs::io::checkpoint::StateDict, name: &str) -> &'a HostTensor {
    sd.get(name).unwrap_or_else(|| panic!("reference tensor {name} missing"))
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn head_matches_reference_seed23() {
    let (Some(wp), Some(rp)) = (
        fixture("reference/ddl/ddl_head_seed23.weights.safetensors"),
        fixture("reference/ddl/ddl_head_seed23.temple_view00.safetensors"),
    ) else {
        return;
    };
    let g = gpu();
    let weights = Weights::from_pairs(load_weights(&wp).unwrap().into_vec());
    let r = load_weights(&rp).unwrap();
    let front = RefinementFront::load(&weights, &g).unwrap();
    let head = DdlHead::load(&weights, &g).unwrap();
    let img = tensor(&r, "eval.input.image");
    let d1 = tensor(&r, "eval.input.depth");
    let (dmin, dmax) = (
        tensor(&r, "eval.input.depth_min").data[0],
        tensor(&r, "eval.input.depth_max").data[0],
    );
    let range = dmax - dmin;
    let it = g.upload(&img.shape, &img.data);
    let dt = g.upload(&d1.shape, &d1.data);
    let ru = g.uniform(bytemuck::cast_slice(&[dmin, range, 0.0, 0.0]));
    let mut list = CommandList::new();
    let fo = front.record(&g, &mut list, &it, &dt, &ru);
    let out = head.record(&g, &mut list, &fo, &ru);
    g.run(&list).unwrap();
    let n = img.shape[1] * img.shape[2];
    let depth = g.read(&out.depth).unwrap();
    let mix = g.read(&out.mixture).unwrap();
    let mode = g.read(&out.mode).unwrap();
    let ch = |k: usize| &mix[k * n..(k + 1) * n];
    let got: Vec<(&str, &[f32])> = vec![
        ("depth", &depth),
        ("mu0", ch(0)),
        ("mu1", ch(1)),
        ("sigma0", ch(2)),
        ("sigma1", ch(3)),
        ("pi0", ch(4)),
        ("edge", ch(5)),
        ("mode_mask", &mode),
    ];
    let fails = ddl_check("head", &got, &|k| tensor(&r, &format!("eval.{k}")).data.clone(), range, true, &[]);
    assert!(fails.is_empty(), "out of tolerance: {fails:?}");
}

/// The layer table is self-consistent: every input has the channels the layer takes,
/// every concatenation is tiled exactly by the layers writing into it, and each
/// ConvBn's BatchNorm is its own `name.bn`.
#[test]
fn layer_table_is_consistent() {
    use ddlmvs::model::ddl_head::{CONCATS, FRONT_END, HEAD_LAYERS, LayerInput, LayerOp, LayerOutput, UNET};
    assert_eq!(FRONT_END.len() + UNET.len(), HEAD_LAYERS.len());
    assert_eq!(
        ddlmvs::train::init::HEAD_PREFIX,
        format!("{}.", ddlmvs::model::ddl_head::HEAD_MODULE)
    );
    for (i, l) in HEAD_LAYERS.iter().enumerate() {
        let cin = match l.input {
            LayerInput::Image => 3,
            LayerInput::DepthNorm => 1,
            LayerInput::Prev => HEAD_LAYERS[i - 1].cout,
            LayerInput::Concat(c) => CONCATS[c.0].channels,
        };
        assert_eq!(l.cin, cin, "{} reads {cin} channels, takes {}", l.name, l.cin);
        match l.op {
            LayerOp::ConvBn => assert_eq!(l.bn.map(str::to_string), Some(format!("{}.bn", l.name)), "{}", l.name),
            LayerOp::DeconvBn => assert!(l.bn.is_some() && (l.k, l.stride) == (3, 2), "{}", l.name),
            LayerOp::ConvBias => assert!(l.bn.is_none(), "{}", l.name),
        }
    }
    for (c, shape) in CONCATS.iter().enumerate() {
        let mut parts: Vec<(usize, usize)> = HEAD_LAYERS
            .iter()
            .filter_map(|l| match l.output {
                LayerOutput::Concat(k, start) if k.0 == c => Some((start, l.cout)),
                _ => None,
            })
            .collect();
        parts.sort();
        let mut next = 0;
        for (start, len) in parts {
            assert_eq!(start, next, "concatenation {c} has a gap or an overlap at channel {start}");
            next += len;
        }
        assert_eq!(next, shape.channels, "concatenation {c} is not filled");
        let readers = HEAD_LAYERS
            .iter()
            .filter(|l| l.input == LayerInput::Concat(ddlmvs::model::ddl_head::Concat(c)))
            .count();
        assert_eq!(readers, 1, "concatenation {c} is read by {readers} layers");
    }
}
