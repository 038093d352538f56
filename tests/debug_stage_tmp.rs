mod common;
use common::*;
use ddlmvs::engine::{Engine, EngineConfig, ImageInput};
use ddlmvs::gpu::CommandList;
use ddlmvs::io::scene::Scene;
use ddlmvs::model::patchmatch::StageUniforms;
use ddlmvs::nn::patchmatch_ops::{warp_bytes, PmParams};
use ddlmvs::model::geometry::warp_rows;
use ddlmvs::HostTensor;

#[test]
fn stage_from_reference_inputs() {
    let w = ddlmvs::cli::infer::load_weights_file(std::path::Path::new("../shared/weights/patchmatchnet/params_000007.ckpt")).unwrap();
    let eng = Engine::with_gpu(gpu(), &w, EngineConfig::default()).unwrap();
    let g = &eng.gpu;
    let scene = Scene::open(std::path::Path::new("../shared/data/temple")).unwrap();
    let ids = [0u32, 9, 1, 8, 13];
    let views: Vec<_> = ids.iter().map(|&i| { let (image, camera) = scene.load_network_image(i, None).unwrap(); eng.prepare(&ImageInput { image, camera }).unwrap() }).collect();
    let r: std::collections::BTreeMap<String, HostTensor> = ddlmvs::io::safetensors_io::load_safetensors(std::path::Path::new("../shared/reference/patchmatchnet/temple_view00.safetensors")).unwrap().into_vec().into_iter().collect();
    let cam = views[0].view.camera;
    {
        let mut sd = ddlmvs::io::checkpoint::StateDict::new();
        for v in 0..5 { for st in 1..=3 {
            let f = views[v].view.features.stage(st);
            sd.insert(format!("feat{v}.s{st}"), HostTensor::new(f.shape.clone(), g.read(f).unwrap()));
        } }
        ddlmvs::io::safetensors_io::save_safetensors(std::path::Path::new("/tmp/feats.safetensors"), &sd, None).unwrap();
    }
    for (s, prev_key, out_key) in [(1usize, "patchmatch2.iter1.depth", "patchmatch1.iter0.depth"), (2, "patchmatch3.iter1.depth", "patchmatch2.iter1.depth")] {
        let stage = &eng.net.stages[s - 1];
        let prevd = &r[prev_key];
        let (ph, pw) = (prevd.shape[0], prevd.shape[1]);
        // nearest x2
        let mut up = vec![0f32; 4 * ph * pw];
        for y in 0..2 * ph { for x in 0..2 * pw { up[y * 2 * pw + x] = prevd.data[(y / 2) * pw + x / 2]; } }
        let d = g.upload(&[2 * ph, 2 * pw], &up);
        let vwr = &r[&format!("patchmatch{s}.view_weights")];
        let vw = g.upload(&vwr.shape, &vwr.data);
        let params = g.uniform(&PmParams::new(cam.depth_min, cam.depth_max, stage.cfg.interval_scale, Some(0.5), 0).bytes());
        let warps = (1..5).map(|v| g.uniform(&warp_bytes(&warp_rows(&cam, &views[v].view.camera, s).unwrap(), (v - 1) as u32, v == 1))).collect();
        let uni = StageUniforms { params, warps };
        let srcs: Vec<_> = (1..5).map(|v| views[v].view.features.stage(s)).collect();
        let mut list = CommandList::new();
        let out = stage.record(g, &mut list, views[0].view.features.stage(s), &srcs, &uni, Some((&d, &vw)), true);
        g.run(&list).unwrap();
        let got = g.read(out.depths.last().unwrap()).unwrap();
        if s == 2 {
            let mut sd = ddlmvs::io::checkpoint::StateDict::new();
            sd.insert("hyp0", HostTensor::new(out.hypotheses[0].shape.clone(), g.read(&out.hypotheses[0]).unwrap()));
            sd.insert("hyp1", HostTensor::new(out.hypotheses[1].shape.clone(), g.read(&out.hypotheses[1]).unwrap()));
            sd.insert("prop", HostTensor::new(out.prop_offsets.as_ref().unwrap().shape.clone(), g.read(out.prop_offsets.as_ref().unwrap()).unwrap()));
            sd.insert("d0", HostTensor::new(out.depths[0].shape.clone(), g.read(&out.depths[0]).unwrap()));
            sd.insert("prev", HostTensor::new(vec![2*ph, 2*pw], up.clone()));
            sd.insert("eval", HostTensor::new(out.eval_offsets.shape.clone(), g.read(&out.eval_offsets).unwrap()));
            sd.insert("cost_probe", HostTensor::new(out.prob.shape.clone(), g.read(&out.prob).unwrap()));
            for v in 0..5 {
                let f = views[v].view.features.stage(2);
                sd.insert(format!("feat{v}"), HostTensor::new(f.shape.clone(), g.read(f).unwrap()));
            }
            ddlmvs::io::safetensors_io::save_safetensors(std::path::Path::new("/tmp/stage2.safetensors"), &sd, None).unwrap();
        }
        let want = &r[out_key].data;
        let range = cam.depth_max - cam.depth_min;
        println!("stage {s} from reference inputs: {out_key} within 0.1%: {:.5}, max {:.3e}, >1e-5: {:.4}, >1e-6: {:.4}", share_within(&got, want, 0.001 * range), max_diff(&got, want).0, 1.0 - share_within(&got, want, 1e-5), 1.0 - share_within(&got, want, 1e-6));
        let pr = g.read(&out.prob).unwrap();
        let want = &r[&format!("patchmatch{s}.score")].data;
        println!("   score within 1e-3: {:.5}, max {:.3e}", share_within(&pr, want, 1e-3), max_diff(&pr, want).0);
        let hw = 4 * ph * pw; let wd = 2 * pw;
        let errs: Vec<(usize, f32)> = (0..hw).map(|i| (i, (got_at(&g.read(out.depths.last().unwrap()).unwrap(), i) - r[out_key].data[i]).abs())).filter(|e| e.1 > 1e-5).take(12).collect();
        println!("   first errs (y,x,err): {:?}", errs.iter().map(|(i, e)| (i / wd, i % wd, *e)).collect::<Vec<_>>());
    }
}
fn got_at(v: &[f32], i: usize) -> f32 { v[i] }
