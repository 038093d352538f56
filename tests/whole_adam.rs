//! Adam over the whole DDL-MVS network (issue 19): the reference end-to-end
//! step's gradients of all 154 learnable tensors, applied by one GPU Adam
//! dispatch over the whole flat parameter buffer, against the reference's
//! state dict after its Adam step (`adam1.*`).

mod common;

use std::collections::BTreeMap;

use common::{gpu, ref_tensor, reference_files};
use ddlmvs::gpu::CommandList;
use ddlmvs::nn::fmap::ParamSlice;
use ddlmvs::tensor::HostTensor;
use ddlmvs::train::adam::{Adam, AdamConfig, adam_step_cpu};
use ddlmvs::train::head::HeadParams;
use ddlmvs::train::whole::network_tensors;

fn l2(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>().sqrt()
}

/// Relative L2 of our update against the reference's, ‖Δours − Δref‖ / ‖Δref‖
/// (0 where both are 0).
fn update_rel(p0: &[f32], ours: &[f32], theirs: &[f32]) -> f64 {
    let d_ref = l2(theirs, p0);
    let diff = l2(ours, theirs);
    if d_ref == 0.0 { diff } else { diff / d_ref }
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn one_adam_step_over_the_whole_network_matches_the_reference() {
    let files = ["weights.safetensors", "safetensors"].map(|ext| format!("reference/ddl/ddl_full_train_seed23.{ext}"));
    let Some([w0, step]) = reference_files(files.each_ref().map(String::as_str)) else {
        return;
    };
    let g = gpu();
    let layout = network_tensors(&w0).unwrap();
    let tensors: BTreeMap<String, HostTensor> = w0.iter().map(|(n, t)| (n.to_string(), t.clone())).collect();
    let prm = HeadParams::upload_layout(&g, &tensors, layout).unwrap();
    let learnable: Vec<_> = prm.entries.iter().filter(|e| e.learnable()).collect();
    let mut grads = vec![0f32; prm.n_params];
    for e in &learnable {
        grads[e.range()].copy_from_slice(&ref_tensor(&step, &format!("train.grad.{}", e.name)));
    }
    g.queue.write_buffer(prm.grads.raw(), 0, bytemuck::cast_slice(&grads));
    let n = prm.n_params;
    let (m, v) = (g.buffer(4 * n as u64), g.buffer(4 * n as u64));
    g.queue.write_buffer(m.raw(), 0, bytemuck::cast_slice(&vec![0f32; n]));
    g.queue.write_buffer(v.raw(), 0, bytemuck::cast_slice(&vec![0f32; n]));
    let adam = Adam::new(&g, AdamConfig::default());
    let mut list = CommandList::new();
    let slice = |b: &std::sync::Arc<ddlmvs::gpu::GpuBuffer>| ParamSlice::new(b.clone(), 0, n);
    adam.record_step(&g, &mut list, &prm.all_params(), &prm.all_grads(), &slice(&m), &slice(&v));
    g.run(&list).unwrap();
    let got = g.read_range(&prm.params, 0, n).unwrap();
    // the CPU twin on the same flat vectors
    let mut p_cpu: Vec<f32> = vec![0f32; n];
    for e in &learnable {
        p_cpu[e.range()].copy_from_slice(&ref_tensor(&w0, &e.name));
    }
    let p0 = p_cpu.clone();
    let (mut mc, mut vc) = (vec![0f32; n], vec![0f32; n]);
    adam_step_cpu(&AdamConfig::default(), 1, &mut p_cpu, &grads, &mut mc, &mut vc);
    let cpu_diff = got.iter().zip(&p_cpu).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    let (mut worst, mut worst_name, mut unchanged, mut moved) = (0f64, String::from("-"), 0, 0);
    for e in &learnable {
        let r = e.range();
        let want = ref_tensor(&step, &format!("adam1.{}", e.name));
        let rel = update_rel(&p0[r.clone()], &got[r.clone()], &want);
        moved += usize::from(want != p0[r.clone()]);
        if grads[r.clone()].iter().all(|&x| x == 0.0) {
            assert!(
                got[r.clone()] == p0[r.clone()] && want == p0[r],
                "{}: a zero gradient must leave it unchanged",
                e.name
            );
            unchanged += 1;
        }
        if rel > worst {
            (worst, worst_name) = (rel, e.name.clone());
        }
    }
    println!(
        "{} learnable tensors ({n} values) in one Adam dispatch; update vs adam1.*: worst relative L2 {worst:.2e} ({worst_name}; tolerance 1e-3); {moved} moved by the reference's step, {unchanged} with zero gradients unchanged on both sides; GPU vs CPU twin max |diff| {cpu_diff:.2e} (tolerance 1e-7)",
        learnable.len()
    );
    assert_eq!(learnable.len(), 154);
    assert_eq!(moved + unchanged, 154, "every tensor either moved or had a zero gradient");
    assert!(worst <= 1e-3 && cpu_diff <= 1e-7);
}
