//! Issue 12: a new image size must not mean a new set of pipelines. Records
//! (without running) the whole inference of one reference view against four
//! sources, FeatureNet included, with PatchmatchNet's refinement head and with
//! the DDL head, at two image sizes, and counts the distinct kernel keys (one
//! compiled pipeline each) per size and shared between the sizes.

mod common;
use std::collections::BTreeSet;

use common::gpu;
use ddlmvs::gpu::{CommandList, Gpu};
use ddlmvs::io::camera::Camera;
use ddlmvs::model::network::PreparedView;
use ddlmvs::model::{HeadKind, NetworkConfig, PatchmatchNet, Weights};
use ddlmvs::train::init::init_head;
use ddlmvs::train::rng::Rng;

/// New pipelines a second image size may add to an engine that already ran
/// one size (the two heads together): none, every image-size value is a
/// run-time value (before issue 12: 65 of 73).
const MAX_NEW_PIPELINES: usize = 0;

/// A pinhole camera for a `w` x `h` image, `dx` to the side of the reference.
fn camera(w: usize, h: usize, dx: f32) -> Camera {
    common::pinhole::pinhole_camera(w, h, dx, (1.0, 10.0))
}

/// The kernel keys of one view's inference at `w` x `h` (five images).
fn keys(gpu: &Gpu, net: &PatchmatchNet, w: usize, h: usize) -> BTreeSet<String> {
    let mut list = CommandList::new();
    let views: Vec<PreparedView> = (0..5)
        .map(|i| {
            let image = gpu.tensor(&[3, h, w]);
            let features = net.feature.record(gpu, &mut list, &image);
            PreparedView {
                image,
                features,
                camera: camera(w, h, 0.1 * i as f32),
            }
        })
        .collect();
    let sources: Vec<&PreparedView> = views[1..].iter().collect();
    let cfg = NetworkConfig {
        propagate_stage3_first: net.head_kind().propagate_stage3_first(),
        ..NetworkConfig::default()
    };
    net.record_view(gpu, &mut list, &views[0], &sources, &cfg, None).unwrap();
    list.dispatches.iter().map(|d| d.kernel.key()).collect()
}

#[test]
fn a_second_image_size_adds_few_pipelines() {
    let gpu = gpu();
    let mut pairs = Weights::bundled_patchmatchnet().unwrap().tensors;
    pairs.extend(init_head(&mut Rng::new(7)).into_vec());
    let weights = Weights::from_pairs(pairs);
    let sizes = [(320, 240), (640, 480)];
    let (mut all_a, mut all_b) = (BTreeSet::new(), BTreeSet::new());
    for head in [HeadKind::PatchmatchNet, HeadKind::Ddl] {
        let net = PatchmatchNet::load_with_head(&weights, &gpu, Some(head)).unwrap();
        let a = keys(&gpu, &net, sizes[0].0, sizes[0].1);
        let b = keys(&gpu, &net, sizes[1].0, sizes[1].1);
        let shared = a.intersection(&b).count();
        let new: Vec<&String> = b.difference(&a).collect();
        println!(
            "head {}: {} pipelines at {}x{}, {} at {}x{}, {shared} shared, {} new for the second size",
            head.name(),
            a.len(),
            sizes[0].0,
            sizes[0].1,
            b.len(),
            sizes[1].0,
            sizes[1].1,
            new.len()
        );
        for k in &new {
            println!("  new: {k}");
        }
        all_a.extend(a);
        all_b.extend(b);
    }
    let mut per_template: std::collections::BTreeMap<&str, usize> = Default::default();
    for k in &all_a {
        *per_template.entry(k.split(';').next().unwrap()).or_default() += 1;
    }
    println!("pipelines per template (both heads): {per_template:?}");
    let total_new = all_b.difference(&all_a).count();
    println!(
        "both heads: {} pipelines at the first size, {} at the second, {} shared, {total_new} new (bound {MAX_NEW_PIPELINES})",
        all_a.len(),
        all_b.len(),
        all_a.intersection(&all_b).count()
    );
    // `<=` against a bound of 0 is `==` (clippy: absurd comparison)
    assert_eq!(
        total_new, MAX_NEW_PIPELINES,
        "a second image size compiles {total_new} new pipelines (bound {MAX_NEW_PIPELINES})"
    );
}
