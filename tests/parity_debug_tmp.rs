mod common;
use common::*;
use ddlmvs::gpu::CommandList;
use ddlmvs::io::camera::Camera;
use ddlmvs::model::network::PreparedView;
use ddlmvs::model::{NetworkConfig, PatchmatchNet, Weights};
use ddlmvs::HostTensor;
use safetensors::SafeTensors;

fn load_st(path: &std::path::Path) -> Vec<(String, HostTensor)> {
    let bytes = std::fs::read(path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .filter(|(_, t)| t.dtype() == safetensors::Dtype::F32)
        .map(|(n, t)| (n.to_string(), HostTensor::new(t.shape().to_vec(), bytemuck::pod_collect_to_vec(t.data()))))
        .collect()
}

#[test]
fn debug_view03() {
    let g = gpu();
    let w = Weights::from_pairs(load_st(std::path::Path::new("/tmp/pm.safetensors")));
    let net = PatchmatchNet::load(&w, &g).unwrap();
    let r: std::collections::BTreeMap<String, HostTensor> = load_st(&fixture("reference/patchmatchnet/temple_view03_max320.safetensors").unwrap()).into_iter().collect();
    let imgs = &r["images"];
    let (h, wd) = (imgs.shape[2], imgs.shape[3]);
    let mut views = Vec::new();
    let mut list = CommandList::new();
    for v in 0..5 {
        let n = 3 * h * wd;
        let img = g.upload(&[3, h, wd], &imgs.data[v * n..(v + 1) * n]);
        let k = &r["intrinsics"].data[v * 9..v * 9 + 9];
        let e = &r["extrinsics"].data[v * 16..v * 16 + 16];
        let cam = Camera {
            intrinsic: [[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]],
            extrinsic: [[e[0], e[1], e[2], e[3]], [e[4], e[5], e[6], e[7]], [e[8], e[9], e[10], e[11]], [e[12], e[13], e[14], e[15]]],
            depth_min: r["depth_min"].data[0],
            depth_max: r["depth_max"].data[0],
        };
        let features = net.feature.record(&g, &mut list, &img);
        views.push(PreparedView { image: img, features, camera: cam });
    }
    let srcs: Vec<&PreparedView> = views[1..].iter().collect();
    let out = net.record_view(&g, &mut list, &views[0], &srcs, &NetworkConfig::default()).unwrap();
    let t0 = std::time::Instant::now();
    g.prepare(&list).unwrap();
    println!("compile {:.2}s", t0.elapsed().as_secs_f64());
    let t0 = std::time::Instant::now();
    g.run(&list).unwrap();
    println!("first run {:.2}s", t0.elapsed().as_secs_f64());
    let t0 = std::time::Instant::now();
    g.run(&list).unwrap();
    println!("second run {:.2}s", t0.elapsed().as_secs_f64());
    for (l, t, m) in g.run_timed(&list).unwrap() { println!("  {l:16} {t:.3}s {:.2} GFLOP/s", 2.0*m as f64/t/1e9); }
    let range = r["depth_max"].data[0] - r["depth_min"].data[0];
    // features
    for s in 1..=3 {
        let f = g.read(views[0].features.stage(s)).unwrap();
        let t = &views[0].features.stage(s).shape;
        let (fh, fw, fc) = (t[0], t[1], t[2]);
        let mut chw = vec![0f32; f.len()];
        for y in 0..fh { for x in 0..fw { for c in 0..fc { chw[(c*fh+y)*fw+x] = f[(y*fw+x)*fc+c]; } } }
        let (a, rel) = max_diff(&chw, &r[&format!("feature.stage{s}")].data);
        println!("feature.stage{s}: max abs {a:.3e} rel {rel:.3e}");
    }
    for s in [3usize, 2, 1] {
        let so = &out.stages[s - 1];
        for (t, d) in so.depths.iter().enumerate() {
            let got = g.read(d).unwrap();
            let want = &r[&format!("patchmatch{s}.iter{t}.depth")].data;
            println!("patchmatch{s}.iter{t}.depth: within 0.1% range: {:.4}  max {:.3e}", share_within(&got, want, 0.001 * range), max_diff(&got, want).0);
        }
        let vw = g.read(&so.view_weights).unwrap();
        println!("patchmatch{s}.view_weights: {:.4} max {:.3e}", share_within(&vw, &r[&format!("patchmatch{s}.view_weights")].data, 1e-3), max_diff(&vw, &r[&format!("patchmatch{s}.view_weights")].data).0);
        let pr = g.read(&so.prob).unwrap();
        println!("patchmatch{s}.score: {:.4}", share_within(&pr, &r[&format!("patchmatch{s}.score")].data, 1e-3));
    }
    let d = g.read(&out.depth).unwrap();
    println!("depth: {:.4}", share_within(&d, &r["depth"].data, 0.001 * range));
    let c = g.read(&out.confidence).unwrap();
    println!("confidence: {:.4}", share_within(&c, &r["confidence"].data, 1e-3));
}
