//! Every WGSL template, instantiated with its example constants, parses and
//! validates with naga, and stays within WebGPU's default of 8 storage
//! buffers per shader stage; no kernel returns early past its last item.

use ddlmvs::gpu::registry::{TEMPLATES, binding_layout, example_specs, parse_and_validate};

#[test]
fn every_shader_validates_with_naga() {
    let mut failures = Vec::new();
    let mut most = (0, "");
    // every template in both forms: run-time shape values read from their
    // uniform block, and baked in as constants (benchmarks compare the two)
    let both = example_specs().into_iter().flat_map(|s| {
        let baked = ddlmvs::gpu::KernelSpec { bake: true, ..s.clone() };
        [s, baked]
    });
    for spec in both {
        match parse_and_validate(&spec.source()) {
            Err(e) => failures.push(format!("{}: {e}", spec.name)),
            Ok(module) => {
                let storage = binding_layout(&module)
                    .iter()
                    .filter(|e| {
                        matches!(
                            e.ty,
                            wgpu::BindingType::Buffer {
                                ty: wgpu::BufferBindingType::Storage { .. },
                                ..
                            }
                        )
                    })
                    .count();
                if storage > most.0 {
                    most = (storage, spec.name);
                }
                if storage > 8 {
                    failures.push(format!("{}: {storage} storage buffers (> 8)", spec.name));
                }
            }
        }
    }
    let on_disk = kernel_files().len();
    println!(
        "validated {} templates ({} kernel files in shaders/<folder>/, prelude and snippets in shaders/shared/); most storage buffers: {} ({}), limit 8",
        TEMPLATES.len(),
        on_disk,
        most.0,
        most.1
    );
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}

/// The kernel files, `shaders/<folder>/*.wgsl` for every folder but `shared/` (the prelude
/// and the snippets).
fn kernel_files() -> Vec<std::path::PathBuf> {
    let folders = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders")).unwrap();
    let mut files: Vec<std::path::PathBuf> = folders
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir() && !p.ends_with("shared"))
        .flat_map(|dir| std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()))
        .filter(|p| p.extension().is_some_and(|x| x == "wgsl"))
        .collect();
    files.sort();
    files
}

/// The typed list build.rs writes from `shaders/<folder>/*.wgsl` and the templates agree one
/// to one, each kernel lies where its path says, and every snippet of `shaders/shared/` is
/// imported by some template.
#[test]
fn every_shader_file_is_registered() {
    use ddlmvs::gpu::Shader;
    let missing: Vec<&str> = Shader::ALL
        .iter()
        .map(|s| s.name())
        .filter(|n| !TEMPLATES.iter().any(|t| t.name == *n))
        .collect();
    let extra: Vec<&str> = TEMPLATES
        .iter()
        .map(|t| t.name)
        .filter(|n| !Shader::ALL.iter().any(|s| s.name() == *n))
        .collect();
    let misplaced: Vec<&str> = Shader::ALL
        .iter()
        .filter(|s| {
            let file = format!("{}/shaders/{}.wgsl", env!("CARGO_MANIFEST_DIR"), s.path());
            std::fs::read_to_string(file).ok().as_deref() != Some(s.source())
        })
        .map(|s| s.path())
        .collect();
    let shared = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/shared")).unwrap();
    let loose: Vec<String> = shared
        .map(|e| e.unwrap().file_name().to_string_lossy().trim_end_matches(".wgsl").to_string())
        .filter(|n| n != "common")
        .filter(|n| {
            let line = format!("//#import shared/{n}\n");
            let snippets = ddlmvs::gpu::registry::SNIPPETS.iter().map(|(_, text)| *text);
            !TEMPLATES.iter().map(|t| t.source).chain(snippets).any(|text| text.contains(&line))
        })
        .collect();
    println!(
        "{} kernels in the typed list; without a template: {missing:?}; templates without a file: {extra:?}; \
         not at their path: {misplaced:?}; snippets nothing imports: {loose:?}",
        Shader::ALL.len()
    );
    assert!(missing.is_empty() && extra.is_empty() && misplaced.is_empty() && loose.is_empty());
}

/// Kernels must not return early for the invocations past their last item:
/// on lavapipe all code after a divergent return runs masked and loads
/// uniforms lane by lane (shaders/shared/common.wgsl). Each kernel clamps its index
/// with `clamped_id` instead, and no `if (a >= b) { return; }` is left.
#[test]
fn kernels_clamp_their_index_instead_of_returning_early() {
    let mut offenders = Vec::new();
    let mut kernels = 0;
    for path in kernel_files() {
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let file = std::fs::read_to_string(&path).unwrap();
        // with its snippets, where a kernel may take its index (shared/bn_plane.wgsl), and its
        // `//#entry` prologue
        let text = ddlmvs::gpu::preprocess::expand_imports(&file, &ddlmvs::gpu::registry::snippet);
        let text = ddlmvs::gpu::preprocess::expand_entry(&text);
        if !text.contains("@compute") || name == "fma_probe.wgsl" {
            continue; // not a kernel; the probe runs one invocation
        }
        kernels += 1;
        if !text.contains("clamped_id(gid, nwg,") {
            offenders.push(format!("{name}: no clamped_id"));
        }
        let lines: Vec<&str> = text.lines().collect();
        for w in lines.windows(2) {
            if w[0].trim_start().starts_with("if (") && w[0].contains(">=") && w[1].trim() == "return;" {
                offenders.push(format!("{name}: `{}` returns", w[0].trim()));
            }
        }
    }
    println!("{kernels} kernels checked; offenders: {offenders:?}");
    assert!(kernels > 15, "expected the engine's kernels, found {kernels}");
    assert!(offenders.is_empty(), "{offenders:?}");
}

/// Every typed uniform struct of the host has the size naga gives its WGSL twin, so a field
/// added on one side only fails here instead of shifting every later value on the device.
/// One convention for bindings: every kernel and snippet declares its own
/// with `//#bindings` (numbered by the preprocessor in the order the Rust side
/// passes its buffers), none writes `@binding(n)` by hand.
#[test]
fn bindings_come_from_the_directive_only() {
    let shared = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/shared");
    let snippets = std::fs::read_dir(shared).unwrap().map(|e| e.unwrap().path());
    let (mut files, mut directives, mut offenders) = (0, 0, Vec::new());
    for path in kernel_files().into_iter().chain(snippets) {
        let text = std::fs::read_to_string(&path).unwrap();
        files += 1;
        directives += text.lines().filter(|l| l.trim_start().starts_with("//#bindings ")).count();
        if let Some(line) = text.lines().find(|l| l.contains("@binding(")) {
            offenders.push(format!("{}: `{}`", path.display(), line.trim()));
        }
    }
    println!("{files} shader files, {directives} //#bindings lines, hand-numbered bindings: {offenders:?}");
    assert!(directives > 0 && offenders.is_empty());
}

#[test]
fn host_uniform_structs_match_their_wgsl_layout() {
    use ddlmvs::fusion::matrices::{FinalParams, PairParams};
    use ddlmvs::gpu::Shader;
    use ddlmvs::gpu::registry::wgsl_struct_size;
    use ddlmvs::nn::patchmatch_ops::PmParamsBlock;
    use ddlmvs::nn::{batchnorm, conv_train, mixture, patchmatch_train, reduce};
    use std::mem::size_of;
    let pairs = [
        (Shader::FuseReproject, "PairParams", std::mem::size_of::<PairParams>()),
        (Shader::FuseFinal, "FinalParams", std::mem::size_of::<FinalParams>()),
        (Shader::PmHypotheses, "PmParams", std::mem::size_of::<PmParamsBlock>()),
        // src/nn training kernels (helper B2)
        (Shader::BatchnormTrain, "P", size_of::<batchnorm::BnBlock>()),
        (Shader::BatchnormStats, "P", size_of::<batchnorm::BnBlock>()),
        (Shader::BatchnormFinalize, "P", size_of::<batchnorm::BnBlock>()),
        (Shader::BatchnormBwdFinalize, "P", size_of::<batchnorm::BnBlock>()),
        (Shader::BatchnormBwdReduce, "P", size_of::<batchnorm::BnBlock>()),
        (Shader::BatchnormBwd, "P", size_of::<batchnorm::BnBlock>()),
        (Shader::Conv2dPack, "P", size_of::<conv_train::PackParams>()),
        (Shader::Conv2dTrain, "P", size_of::<conv_train::ConvTrainParams>()),
        (Shader::Conv2dBwdWeight, "P", size_of::<conv_train::BwdWeightParams>()),
        (Shader::Conv2dBwdBias, "P", size_of::<conv_train::BwdBiasParams>()),
        (Shader::ReduceRows, "P", size_of::<reduce::ReduceRowsParams>()),
        (Shader::Fill, "P", size_of::<reduce::FillParams>()),
        (Shader::DdlOutputTrain, "P", size_of::<mixture::OutputTrainParams>()),
        (Shader::DdlOutputBwd, "P", size_of::<mixture::OutputBwdParams>()),
        (Shader::DdlLossPartials, "P", size_of::<ddlmvs::train::loss::LossBlock>()),
        (Shader::DdlLossFinalize, "P", size_of::<ddlmvs::train::loss::LossBlock>()),
        (Shader::DdlLossGrad, "P", size_of::<ddlmvs::train::loss::LossBlock>()),
        (
            Shader::PmDepthLossPartials,
            "P",
            size_of::<ddlmvs::train::pm_loss::PmDepthLossParams>(),
        ),
        (Shader::PmDepthLossGrad, "P", size_of::<ddlmvs::train::pm_loss::PmDepthLossParams>()),
        // PatchMatch training backward (issue 19)
        (Shader::PmRegressBwd, "P", size_of::<patchmatch_train::RegressBwdParams>()),
        (Shader::PmCorrelationBwd, "P", size_of::<patchmatch_train::CorrelationBwdParams>()),
        (Shader::PmWarpTrain, "P", size_of::<patchmatch_train::WarpTrainParams>()),
        (Shader::PmWarpKeys, "P", size_of::<patchmatch_train::WarpTrainParams>()),
        (Shader::TapCount, "P", size_of::<patchmatch_train::TapSortParams>()),
        (Shader::TapScan, "P", size_of::<patchmatch_train::TapSortParams>()),
        (Shader::TapPlace, "P", size_of::<patchmatch_train::TapSortParams>()),
        (Shader::TapBucketSort, "P", size_of::<patchmatch_train::TapSortParams>()),
        (Shader::TapGather, "P", size_of::<patchmatch_train::TapGatherParams>()),
        (Shader::PmSampleKeys, "P", size_of::<patchmatch_train::SampleKeysParams>()),
        (Shader::PmAggregateBwd, "P", size_of::<patchmatch_train::AggregateBwdParams>()),
        (Shader::PmPropagationBwd, "P", size_of::<patchmatch_train::PropagationBwdParams>()),
        (
            Shader::PmFeatureWeightsBwd,
            "P",
            size_of::<patchmatch_train::FeatureWeightsBwdParams>(),
        ),
        (Shader::PmViewWeightBwd, "P", size_of::<patchmatch_train::ViewWeightBwdParams>()),
        (Shader::PmViewCorrBwd, "P", size_of::<patchmatch_train::ViewCorrBwdParams>()),
        (Shader::PmCorrTrain, "P", size_of::<patchmatch_train::CorrTrainParams>()),
        (Shader::PmFeatureCorr, "P", size_of::<patchmatch_train::FeatureCorrParams>()),
        (Shader::PmViewWeightTrain, "P", size_of::<patchmatch_train::ViewWeightTrainParams>()),
        (Shader::MlpSigmoid, "P", size_of::<ddlmvs::nn::mlp_train::MlpSigmoidParams>()),
        (Shader::Upsample2Bwd, "P", size_of::<ddlmvs::nn::resize::Upsample2BwdParams>()),
        (Shader::ConvDilatedFwd, "P", size_of::<ddlmvs::nn::conv_dilated::DilatedParams>()),
        (
            Shader::ConvDilatedBwdData,
            "P",
            size_of::<ddlmvs::nn::conv_dilated::DilatedParams>(),
        ),
        (
            Shader::ConvDilatedBwdWeight,
            "P",
            size_of::<ddlmvs::nn::conv_dilated::DilatedParams>(),
        ),
        // helper B1: the training step's uniforms
        (Shader::Adam, "P", std::mem::size_of::<ddlmvs::train::adam::AdamParams>()),
        (
            Shader::DepthNormalise,
            "P",
            std::mem::size_of::<ddlmvs::train::head::NormaliseParams>(),
        ),
    ];
    for (shader, name, host) in pairs {
        let wgsl = wgsl_struct_size(shader, name);
        println!("{}: struct {name}: WGSL {wgsl:?} bytes, host {host} bytes", shader.name());
        assert_eq!(
            wgsl,
            Some(host as u32),
            "{name} differs between shaders/{}.wgsl and the host",
            shader.name()
        );
    }
}
