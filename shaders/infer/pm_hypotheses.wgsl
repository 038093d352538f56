// PatchMatch hypothesis generation (SPEC 3.3 a, b) for an H x W stage:
// INIT: NS stratified inverse-depth samples (k = 0 farthest), jitter fixed or seeded;
// else: NS local perturbations around the previous depth (ascending k = descending depth).
// With P > 0, P propagated hypotheses are sampled (variant B) from the middle
// hypothesis at the learned propagation positions, appended, and all NH = NS + P
// hypotheses sorted by ascending depth.

// prev_depth: [H, W] (unused when INIT)
// prop_offsets: [2P, H, W] (unused when P = 0)
// hyp_out: [NH, H, W]
//#bindings uniform prm: PmParams; read prev_depth, prop_offsets; read_write hyp_out


// Seeded draws are keyed by the whole view's pixel, so a window of a view in windows
// (seed.w > 0: the view's width, seed.yz: the window's corner) draws what the whole view does.
fn jitter(pixel: u32, k: u32) -> f32 {
    if (prm.misc.y >= 0.0) {
        return prm.misc.y;
    }
    let whole = (pixel / W + prm.seed.z) * prm.seed.w + pixel % W + prm.seed.y;
    return uniform01(prm.seed.x, select(pixel, whole, prm.seed.w > 0u), k);
}

fn stratum(pixel: u32, k: u32) -> f32 {
    let inv = prm.depth.x + (f32(k) + jitter(pixel, k)) / f32(NS) * (prm.depth.y - prm.depth.x);
    return 1.0 / inv;
}

fn perturbed(pixel: u32, i: u32) -> f32 {
    let k = f32(i32(i) - i32(NS / 2u));
    let inv = clamp(1.0 / prev_depth[pixel] + k * prm.misc.x, prm.depth.x, prm.depth.y);
    return 1.0 / inv;
}

// The hypothesis with index NS/2 at a pixel, the one propagation samples.
fn middle(pixel: u32) -> f32 {
    if (INIT) {
        return stratum(pixel, NS / 2u);
    }
    return perturbed(pixel, NS / 2u);
}

//#entry p < HW
    let x = f32(p % W);
    let y = f32(p / W);
    var hyp: array<f32, NH>;
    for (var i = 0u; i < NS; i++) {
        if (INIT) {
            hyp[i] = stratum(p, i);
        } else {
            hyp[i] = perturbed(p, i);
        }
    }
    if (P > 0u) {
        for (var j = 0u; j < P; j++) {
            let scale = select(1.0, 2.0, j >= 8u) * f32(PD);
            let base = ring8(j % 8u) * scale; // (row, column)
            let sx = x + (base.y + prop_offsets[(2u * j) * HW + p]);
            let sy = y + (base.x + prop_offsets[(2u * j + 1u) * HW + p]);
            let t = taps_variant_b(sx, sy, W, H);
            var v = 0.0;
            for (var q = 0u; q < 4u; q++) {
                if (t.wt[q] != 0.0) {
                    v += t.wt[q] * middle(t.idx[q]);
                }
            }
            hyp[NS + j] = v;
        }
        // insertion sort, ascending depth
        for (var i = 1u; i < NH; i++) {
            let key = hyp[i];
            var j = i;
            while (j > 0u && hyp[j - 1u] > key) {
                hyp[j] = hyp[j - 1u];
                j--;
            }
            hyp[j] = key;
        }
    }
    if (live) {
        for (var i = 0u; i < NH; i++) {
            hyp_out[i * HW + p] = hyp[i];
        }
    }
}
