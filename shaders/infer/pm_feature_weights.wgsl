//#import shared/mlp
//#import shared/eval_taps
// Feature weights FW [9, H, W] (SPEC 3.2.5): sample the reference feature at the
// 9 evaluation positions (variant B), group-correlate with the centre feature,
// then sigmoid(MLP). Features are channel-interleaved [H, W, C] as vec4.

// feat: [H, W, C/4]
// eval_offsets: [18, H, W]
// fw_out: [9, H, W]
//#bindings read feat: array<vec4<f32>>, eval_offsets; uniform mlpw: array<vec4<f32>, 4u * G + 45u>; read_write fw_out

// C4 = C / 4 and CG4 = C4 / G are run-time values, like C and ED (one
// pipeline per group count G).

fn sample_feat(t: Taps, v: u32) -> vec4<f32> {
    return t.wt[0] * feat[t.idx[0] * C4 + v] + t.wt[1] * feat[t.idx[1] * C4 + v]
         + t.wt[2] * feat[t.idx[2] * C4 + v] + t.wt[3] * feat[t.idx[3] * C4 + v];
}

// Group correlations of the centre feature with the one sampled at evaluation
// position k (entries from G on unused).
fn correlations(p: u32, k: u32) -> array<f32, 8> {
    let t = eval_taps(p, k);
    var c = array<f32, 8>();
    for (var g = 0u; g < G; g++) {
        var acc = 0.0;
        for (var j = 0u; j < CG4; j++) {
            let v = g * CG4 + j;
            acc += dot(sample_feat(t, v), feat[p * C4 + v]);
        }
        c[g] = acc / f32(4u * CG4);
    }
    return c;
}

//#entry p < HW
    // The nine positions' correlations three at a time in a loop, then the
    // nine MLPs unrolled, outside any loop (see mlp_eval). With all nine
    // correlations unrolled, a pipeline took 12-20 s to compile on lavapipe
    // (three of them over half the inference's compile time); in threes about
    // 2.7 s, and in the same process 0.96x and 1.14x the unrolled time per view.
    var c: array<array<f32, 8>, 9>;
    for (var r = 0u; r < 3u; r++) {
        c[3u * r] = correlations(p, 3u * r);
        c[3u * r + 1u] = correlations(p, 3u * r + 1u);
        c[3u * r + 2u] = correlations(p, 3u * r + 2u);
    }
    let w = array<f32, 9>(
        sigmoid(mlp_eval(c[0])),
        sigmoid(mlp_eval(c[1])),
        sigmoid(mlp_eval(c[2])),
        sigmoid(mlp_eval(c[3])),
        sigmoid(mlp_eval(c[4])),
        sigmoid(mlp_eval(c[5])),
        sigmoid(mlp_eval(c[6])),
        sigmoid(mlp_eval(c[7])),
        sigmoid(mlp_eval(c[8])),
    );
    if (live) {
        for (var k = 0u; k < 9u; k++) {
            fw_out[k * HW + p] = w[k];
        }
    }
}
