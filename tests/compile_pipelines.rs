//! Pipeline compilation: `prepare` compiles each distinct spec once, parallel
//! compilation gives working pipelines, and a corrupt or unwritable
//! pipeline-cache file never fails a run.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ddlmvs::gpu::pipeline_cache::{cache_file_name, last_warning, unwrap_blob};
use ddlmvs::gpu::{CommandList, Gpu, KernelSpec, Shader};

/// A fresh context (its own counters and pipelines) whose cache file, if the
/// adapter supports pipeline caches, lives in `cache_dir`.
fn fresh_gpu(cache_dir: Option<&Path>) -> (Arc<Gpu>, wgpu::AdapterInfo) {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))
        .expect("no GPU adapter: install mesa-vulkan-drivers (lavapipe)");
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        required_features: adapter.features() & wgpu::Features::PIPELINE_CACHE,
        ..Default::default()
    }))
    .expect("device");
    (Gpu::from_adapter_device(device, queue, &adapter, cache_dir), adapter.get_info())
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddlmvs-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn affine(n: usize) -> KernelSpec {
    KernelSpec::new(Shader::Affine).u("N", n)
}

/// Runs `affine` over `x` with (a, b) = (0.25, 2) and returns the output.
fn run_affine(g: &Gpu, x: &[f32]) -> Vec<f32> {
    let coef = g.uniform(bytemuck::cast_slice(&[0.25f32, 2.0, 0.0, 0.0]));
    let src = g.upload(&[x.len()], x);
    let dst = g.tensor(&[x.len()]);
    let mut list = CommandList::new();
    list.push_kernel(
        g,
        affine(x.len()),
        vec![(&coef).into(), (&src.buffer).into(), (&dst.buffer).into()],
        x.len(),
        0,
    );
    g.run(&list).unwrap();
    g.read(&dst).unwrap()
}

#[test]
fn prepare_compiles_each_distinct_spec_once() {
    let (g, _) = fresh_gpu(None);
    // N is a run-time size of `affine`: affine(100) and affine(200) share one pipeline.
    let specs = vec![
        affine(100),
        affine(100),
        affine(200),
        KernelSpec::new(Shader::FmaProbe),
        KernelSpec::new(Shader::Fill),
    ];
    let first = g.prepare_specs_threads(&specs, 2).unwrap();
    println!("first prepare: {first}");
    assert_eq!(first.pipelines, 3, "3 distinct pipelines among 5 specs");
    let again = g.prepare_specs(&specs).unwrap();
    assert_eq!(again.pipelines, 0, "nothing left to compile");
    // A list of already compiled kernels compiles nothing, at prepare or at submit.
    let x: Vec<f32> = (0..100).map(|i| i as f32).collect();
    let out = run_affine(&g, &x);
    assert_eq!(out[8], (8.0 - 0.25) / 2.0);
    let total = g.compile_stats();
    println!("context total: {total}");
    assert_eq!(total.pipelines, 3, "running a prepared kernel compiled nothing more");
    // Another size of a compiled kernel compiles nothing, at submit either.
    run_affine(&g, &x[..37]);
    assert_eq!(g.compile_stats().pipelines, 3);
}

#[test]
fn parallel_compilation_gives_working_pipelines() {
    let sizes = [64usize, 100, 129, 257, 1000];
    let specs: Vec<KernelSpec> = [
        Shader::Affine,
        Shader::FmaProbe,
        Shader::Fill,
        Shader::ReduceRows,
        Shader::DepthNormalise,
    ]
    .into_iter()
    .map(KernelSpec::new)
    .collect();
    let mut outputs = Vec::new();
    for threads in [1usize, 2] {
        let (g, _) = fresh_gpu(None);
        let s = g.prepare_specs_threads(&specs, threads).unwrap();
        println!("{threads} thread(s): {s}");
        assert_eq!((s.pipelines, s.threads), (specs.len(), threads));
        let per_size: Vec<Vec<f32>> = sizes
            .iter()
            .map(|&n| run_affine(&g, &(0..n).map(|i| (i as f32).sin()).collect::<Vec<_>>()))
            .collect();
        assert_eq!(g.compile_stats().pipelines, specs.len(), "no kernel compiled twice");
        outputs.push(per_size);
    }
    assert_eq!(outputs[0], outputs[1], "1- and 2-thread pipelines compute the same bits");
    let n = sizes[4];
    let worst = (0..n)
        .map(|i| (outputs[1][4][i] - ((i as f32).sin() - 0.25) / 2.0).abs())
        .fold(0f32, f32::max);
    println!("largest difference from the CPU over {n} values: {worst:e} (tolerance 0: same f32 ops)");
    assert_eq!(worst, 0.0);
}

#[test]
fn corrupt_or_unwritable_cache_is_ignored_with_a_warning() {
    let (probe, info) = fresh_gpu(None);
    let Some(name) = cache_file_name(&info).filter(|_| probe.device.features().contains(wgpu::Features::PIPELINE_CACHE)) else {
        println!("skipped: adapter {} has no pipeline cache", info.name);
        return;
    };
    drop(probe);
    // Corrupt file: ignored, the run succeeds, the file is rewritten valid.
    let dir = temp_dir("corrupt-cache");
    let file = dir.join(&name);
    std::fs::write(&file, b"DDLPC001 this is not a cache").unwrap();
    let (g, _) = fresh_gpu(Some(&dir));
    assert_eq!(g.pipeline_cache_path(), Some(file.as_path()));
    let warning = last_warning().expect("a warning about the corrupt file");
    println!("warning: {warning}");
    assert!(warning.contains("ignoring") && warning.contains(&name), "{warning}");
    g.prepare_specs(&[affine(300)]).unwrap();
    let out = run_affine(&g, &[1.25; 300]);
    assert_eq!(out[299], 0.5);
    let written = std::fs::read(&file).unwrap();
    let blob = unwrap_blob(&written).expect("rewritten with a valid header");
    println!("rewritten cache file: {} bytes of driver data", blob.len());

    // Unwritable folder (below a regular file): warned, the run succeeds.
    let blocker = dir.join("not-a-dir");
    std::fs::write(&blocker, b"x").unwrap();
    let (g, _) = fresh_gpu(Some(&blocker.join("cache")));
    g.prepare_specs(&[affine(301)]).unwrap();
    assert_eq!(run_affine(&g, &[1.25; 301])[0], 0.5);
    let warning = last_warning().unwrap();
    println!("warning: {warning}");
    assert!(warning.contains("cannot write"), "{warning}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn precompile_covers_every_kernel_of_a_view() {
    use ddlmvs::engine::{Engine, EngineConfig, ImageInput};
    use ddlmvs::io::scene::Scene;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let scene = Scene::open(&root).unwrap();
    let (g, _) = fresh_gpu(None);
    let engine = Engine::with_gpu(
        g.clone(),
        &ddlmvs::model::Weights::bundled_patchmatchnet().unwrap(),
        EngineConfig::default(),
    )
    .unwrap();
    // 100x75: not a multiple of 8, so the resizes in and out are recorded too.
    let load = |id: u32| {
        let (image, camera) = scene.load_network_image(id, Some(100)).unwrap();
        ImageInput { image, camera }
    };
    let (reference, sources) = (load(0), vec![load(1), load(2)]);
    let size = (reference.image.shape[1], reference.image.shape[2]);
    let first = engine.precompile(size, sources.len()).unwrap();
    println!("precompile {size:?}, 2 sources: {first}");
    assert!(first.pipelines > 10, "a view needs many kernels");
    assert_eq!(
        engine.precompile(size, sources.len()).unwrap().pipelines,
        0,
        "second call compiles nothing"
    );
    let res = engine.infer(&reference, &sources).unwrap();
    assert_eq!(res.depth.shape, vec![size.0, size.1]);
    let after = g.compile_stats();
    println!("after one view: {after}");
    assert_eq!(after.pipelines, first.pipelines, "the view compiled nothing precompile missed");
}
