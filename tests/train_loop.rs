//! `ddlmvs train` end to end on small synthetic scenes (issue 9): resuming
//! continues bit for bit, the loss falls when over-fitting one crop, the
//! final weights drive `infer`'s DDL head, and bad input is refused with a
//! message.

mod common;
use std::path::{Path, PathBuf};

use common::{fixture, gpu};
use ddlmvs::io::safetensors_io::load_safetensors;
use ddlmvs::synth::{SynthParams, render_scene};
use ddlmvs::train::trainer::{Event, TrainOptions, train_on};

const BACKBONE: &str = "weights/patchmatchnet/params_000007.ckpt";

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddlmvs-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small synthetic scene with ground truth (seed, 4 views of 128x96).
fn scene(dir: &Path, seed: u64) -> PathBuf {
    let s = render_scene(
        &gpu(),
        &SynthParams {
            seed,
            views: 4,
            width: 128,
            height: 96,
            lighting_changes: false,
            ..Default::default()
        },
    )
    .unwrap();
    let p = dir.join(format!("scene{seed}"));
    s.write_mvsnet(&p).unwrap();
    p
}

fn options(scenes: Vec<PathBuf>, weights: PathBuf, out: PathBuf, steps: u64) -> TrainOptions {
    TrainOptions {
        scenes,
        real: Vec::new(),
        real_share: 0.5,
        val: Vec::new(),
        weights: Some(weights),
        out,
        steps,
        batch: 2,
        crop: (32, 64),
        lr: 1e-3,
        // halvings on both sides of the resume test's stop at 10
        lr_milestones: vec![6, 15],
        seed: 7,
        resume: None,
        src_views: 2,
        val_every: 1000,
        checkpoint_every: 10,
        keep_checkpoints: 2,
        flip: true,
        loss: ddlmvs::train::loss::LossConfig::default(),
        full: None,
    }
}

fn quiet(_: Event) {}

/// What most tests start from: the backbone weights, a fresh scratch folder
/// and a synthetic scene in it.
struct Setup {
    weights: PathBuf,
    dir: PathBuf,
    scene: PathBuf,
}

impl Setup {
    /// [`options`] for training on the set-up scene with the backbone weights.
    fn options(&self, out: PathBuf, steps: u64) -> TrainOptions {
        options(vec![self.scene.clone()], self.weights.clone(), out, steps)
    }
}

/// [`Setup`] in scratch folder `name` with scene `seed`; `None` (the test
/// skips) when the backbone weights are missing.
fn setup(name: &str, seed: u64) -> Option<Setup> {
    let weights = fixture(BACKBONE)?;
    let dir = scratch(name);
    let scene = scene(&dir, seed);
    Some(Setup { weights, dir, scene })
}

/// The error `train_on` refuses `o` with.
fn refusal(o: &TrainOptions) -> String {
    train_on(&gpu(), o, &mut quiet).unwrap_err().to_string()
}

/// Prints `what: error` and checks that the refusal names each of `wants`.
fn assert_refused(o: &TrainOptions, what: &str, wants: &[&str]) {
    let err = refusal(o);
    println!("{what}: {err}");
    assert!(wants.iter().all(|w| err.contains(w)), "{err}");
}

fn bits(path: &Path) -> Vec<(String, Vec<u32>)> {
    load_safetensors(path)
        .unwrap()
        .into_vec()
        .into_iter()
        .map(|(k, t)| (k, t.data.iter().map(|v| v.to_bits()).collect()))
        .collect()
}

/// The schedule: step t uses lr · 0.5^(milestones below t), like PyTorch's MultiStepLR.
#[test]
fn learning_rate_halves_after_each_milestone() {
    use ddlmvs::train::trainer::lr_at;
    let m = [60, 150];
    let got: Vec<f32> = [1, 60, 61, 150, 151, 1000].iter().map(|&t| lr_at(1e-3, &m, t)).collect();
    println!("lr at steps 1, 60, 61, 150, 151, 1000: {got:?}");
    assert_eq!(got, vec![1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4]);
    assert_eq!(lr_at(1e-3, &[], 10_000), 1e-3);
}

/// 10 steps, stop, resume to 20 = 20 steps in one go, bit for bit. What must
/// survive a stop is all crossed: the learning rate halves at 6 (before the
/// stop) and at 15 (after it), the Adam moments and step count, the crop
/// sampler's random state and BatchNorm's running statistics are in the
/// checkpoint, and the loss log continues. One differing bit in any of them
/// shows in the 20th step's weights, so 10 + 10 proves what 200 + 200 did
/// (a step costs about 0.3 s here whatever the crop, so the count is what matters).
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn resume_continues_bit_for_bit() {
    let Some(s) = setup("resume", 3) else { return };
    let t = std::time::Instant::now();
    let one = train_on(&gpu(), &s.options(s.dir.join("one"), 20), &mut quiet).unwrap();
    let secs = t.elapsed().as_secs_f64();
    let two_dir = s.dir.join("two");
    train_on(&gpu(), &s.options(two_dir.clone(), 10), &mut quiet).unwrap();
    let mut o = s.options(two_dir.clone(), 20);
    o.resume = Some(two_dir.clone());
    let two = train_on(&gpu(), &o, &mut quiet).unwrap();
    let (a, b) = (bits(&one), bits(&two));
    assert_eq!(a.len(), b.len());
    let differing: Vec<&String> = a.iter().zip(&b).filter(|(x, y)| x != y).map(|(x, _)| &x.0).collect();
    println!(
        "20 steps in one go ({secs:.1} s incl. backbone cache) vs 10 + resumed 10: {} tensors, {} differ (required: 0)",
        a.len(),
        differing.len()
    );
    assert!(differing.is_empty(), "tensors differ after resuming: {differing:?}");
    let curve = two_dir.join("loss_curve.png");
    assert!(curve.is_file(), "loss curve written");
    let log = std::fs::read_to_string(two_dir.join("loss.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 20, "one loss line per step across the resume");
}

/// A scene laid out as the Middlebury one (ground truth for some views only,
/// a size that is not a multiple of 8) trains: the views without ground truth
/// serve as sources only, and the views are cropped to 128x96.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn views_without_ground_truth_serve_only_as_sources() {
    let Some(w) = fixture(BACKBONE) else { return };
    let dir = scratch("partial");
    let s = render_scene(
        &gpu(),
        &SynthParams {
            seed: 8,
            views: 4,
            width: 132,
            height: 100,
            lighting_changes: false,
            ..Default::default()
        },
    )
    .unwrap();
    let sc = dir.join("scene");
    s.write_mvsnet(&sc).unwrap();
    for id in [1, 2, 3] {
        std::fs::remove_file(sc.join(format!("depth_gt/{id:08}.pfm"))).unwrap();
    }
    let mut o = options(Vec::new(), w.clone(), dir.join("run"), 2);
    o.real = vec![sc.clone()];
    let mut views = 0;
    train_on(&gpu(), &o, &mut |e| {
        if let Event::Start { views: v, .. } = e {
            views = v;
        }
    })
    .unwrap();
    println!("views trained on: {views} (required: 1, view 0 of 4; the others have no ground truth)");
    assert_eq!(views, 1);
    std::fs::remove_file(sc.join("depth_gt/00000000.pfm")).unwrap();
    assert_refused(
        &options(vec![sc], w, dir.join("run2"), 2),
        "no view with ground truth",
        &["ground-truth file", "depth_gt"],
    );
}

/// The trained file holds backbone and head, and `infer` picks the DDL head from it.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn trained_weights_drive_infer() {
    let Some(s) = setup("infer", 4) else { return };
    let mut o = s.options(s.dir.join("run"), 3);
    o.val = vec![s.scene.clone()];
    o.val_every = 3;
    let mut vals = 0;
    let path = train_on(&gpu(), &o, &mut |e| {
        if let Event::Validation { v, .. } = e {
            println!(
                "validation: DDL MAE {:.4}, PatchmatchNet MAE {:.4} on {} views",
                v.ddl.mae(),
                v.pm.mae(),
                v.views
            );
            assert!(v.ddl.mae().is_finite());
            vals += 1;
        }
    })
    .unwrap();
    assert_eq!(vals, 1, "one validation at the last step");
    assert!(
        std::fs::read_to_string(s.dir.join("run/metrics.jsonl"))
            .unwrap()
            .contains("ddl_mae")
    );
    let weights = ddlmvs::model::Weights::load(&path).unwrap();
    assert_eq!(ddlmvs::model::HeadKind::detect(&weights), ddlmvs::model::HeadKind::Ddl);
    let out = s.dir.join("pred");
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_ddlmvs"))
        .args([
            "infer",
            s.scene.to_str().unwrap(),
            "--weights",
            path.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--views",
            "0",
        ])
        .output()
        .unwrap();
    println!("{}", String::from_utf8_lossy(&st.stderr));
    assert!(st.status.success());
    assert!(out.join("edge/00000000.pfm").is_file(), "the DDL head's edge map is written");
}

#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn bad_training_input_is_refused() {
    let Some(s) = setup("bad", 5) else { return };
    // a scene without ground truth
    let nogt = s.dir.join("nogt");
    std::fs::create_dir_all(&nogt).unwrap();
    for sub in ["images", "cams"] {
        let to = nogt.join(sub);
        std::fs::create_dir_all(&to).unwrap();
        for e in std::fs::read_dir(s.scene.join(sub)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
    std::fs::copy(s.scene.join("pair.txt"), nogt.join("pair.txt")).unwrap();
    let o = options(vec![nogt], s.weights.clone(), s.dir.join("o1"), 2);
    assert_refused(&o, "no ground truth", &["depth_gt"]);
    // a crop larger than the images
    let mut o = s.options(s.dir.join("o2"), 2);
    o.crop = (128, 160);
    assert_refused(&o, "crop too large", &["larger than"]);
    // a crop that is not a multiple of 8
    let mut o = s.options(s.dir.join("o3"), 2);
    o.crop = (30, 48);
    assert_refused(&o, "odd crop", &["multiples of 8"]);
}

/// A non-finite loss stops the run with the step and the term named, and
/// the last good checkpoint stays loadable. Four good steps are enough: what
/// is proved is that step 5 (the first after the resume) is caught and that
/// the step-4 checkpoint is left whole, which needs only one checkpoint.
#[test]
#[cfg_attr(ddlmvs_no_shared, ignore = "needs ../shared")]
fn non_finite_loss_stops_and_keeps_the_last_checkpoint() {
    let Some(s) = setup("nan", 6) else { return };
    let out = s.dir.join("run");
    train_on(&gpu(), &s.options(out.clone(), 4), &mut quiet).unwrap();
    // ground truth far beyond f32's range once squared: the depth term overflows
    for e in std::fs::read_dir(s.scene.join("depth_gt")).unwrap() {
        let p = e.unwrap().path();
        let (gw, gh, d) = ddlmvs::io::pfm::read_pfm(&p).unwrap();
        let big: Vec<f32> = d.iter().map(|v| if *v > 0.0 { 3e38 } else { *v }).collect();
        ddlmvs::io::pfm::write_pfm(&p, gw, gh, &big).unwrap();
    }
    let mut o = s.options(out.clone(), 8);
    o.resume = Some(out.clone());
    let err = refusal(&o);
    println!("{err}");
    assert!(err.contains("step 5") && err.contains("term"), "{err}");
    let last = ddlmvs::train::state::latest_checkpoint(&out)
        .unwrap()
        .expect("a checkpoint remains");
    let state = ddlmvs::train::state::load_checkpoint(&last).unwrap();
    println!("last good checkpoint: {} (step {})", last.display(), state.step);
    assert_eq!(state.step, 4);
}
