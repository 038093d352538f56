//! The convolution tuner measures a layer, keeps the winner in the adapter's
//! file and reads it back.

mod common;
use common::{Rng, gpu};
use ddlmvs::nn::conv_tune;
use ddlmvs::nn::{Conv2d, ConvKind, Layout};

#[test]
fn tuner_keeps_the_fastest_tiling_in_a_file_per_adapter() {
    let dir = std::env::temp_dir().join(format!("ddlmvs-conv-tune-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    // the only test in this binary, so no other thread reads the variable
    unsafe { std::env::set_var("DDLMVS_CACHE_DIR", &dir) };
    let g = gpu();
    let mut rng = Rng::new(3);
    let kind = ConvKind::Conv {
        k: 3,
        stride: 1,
        pad: 1,
        dil: 1,
    };
    let conv = Conv2d::new("t", 8, 16, kind, true, rng.vec(16 * 8 * 9, -0.5, 0.5), vec![0.1; 16]).to_gpu(&g);
    let (h, w) = (24, 32);
    let tuned = conv_tune::tune(&g, &conv, h, w, Layout::Chw, Layout::Chw).unwrap();
    let best = tuned.trials.iter().min_by(|a, b| a.seconds.total_cmp(&b.seconds)).unwrap();
    for t in &tuned.trials {
        println!("{:?}: {:.3} ms", t.tiling, t.seconds * 1e3);
    }
    assert_eq!(best.tiling, tuned.best, "the winner is the fastest trial");
    assert_eq!(tuned.trials.len(), conv_tune::candidates(&g, &conv).len(), "every candidate timed");
    let path = conv_tune::table_path(&g.adapter_name).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    println!("{}:\n{text}", path.display());
    assert!(text.contains(&tuned.key), "the file holds the layer");
    assert_eq!(
        conv_tune::tiling_for(&g, &conv, h, w, Layout::Chw, Layout::Chw),
        tuned.best,
        "later recordings use the winner"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
