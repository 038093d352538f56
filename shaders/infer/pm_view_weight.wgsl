//#import shared/mlp
//#import shared/warp_source
// Pixel-wise view weight of one source view (SPEC 3.3 d3): for every hypothesis,
// warp the source feature (variant A), group-correlate with the reference, run
// the pixel-wise MLP and keep the max of its sigmoid over hypotheses. The
// correlations are also stored (sim_out), so that the same iteration's view
// aggregation needs no second warp. An invocation handles DPI hypotheses of a
// pixel (sharing one load of the reference feature) and writes their max to
// part_out[NDG, H, W]; pm_view_weight_max reduces the NDG partial maxima.

// part_out: [NDG, H, W] of this view
// sim_out: [G, NH, H, W] of this view
//#bindings uniform mlpw: array<vec4<f32>, 4u * G + 45u>; read_write part_out, sim_out

// Bindings 0-3 (warp block, reference and source features, hypotheses) and
// sample_src come from warp_source.wgsl.

const NDG: u32 = (NH + DPI - 1u) / DPI;

// Running maximum of the view-weight sigmoid, skipping padding hypotheses d >= NH.
fn best_of(best: f32, c: array<f32, 8>, d: u32) -> f32 {
    return select(best, max(best, sigmoid(mlp_eval(c))), d < NH);
}

//#entry
    let live = linear_id(gid, nwg) < NDG * HW;
    let id = clamped_id(gid, nwg, NDG * HW);
    let dg = id / HW;
    let p = id % HW;
    var rf: array<vec4<f32>, C4>;
    for (var v = 0u; v < C4; v++) {
        rf[v] = ref_feat[p * C4 + v];
    }
    let pix = vec3<f32>(f32(p % W), f32(p / W), 1.0);
    let rx = vec3<f32>(dot(warp[0].xyz, pix), dot(warp[1].xyz, pix), dot(warp[2].xyz, pix));
    let tr = vec3<f32>(warp[0].w, warp[1].w, warp[2].w);
    // correlations of the DPI (at most 8) hypotheses first; their MLPs run
    // after the loop, unrolled (see mlp_eval)
    var corrs: array<array<f32, 8>, 8>;
    for (var i = 0u; i < DPI; i++) {
        let d = min(dg * DPI + i, NH - 1u);
        let q = rx * hyp[d * HW + p] + tr;
        let valid = q.z > 1e-3;
        let t = taps_variant_a(q.x / q.z, q.y / q.z, SW, SH);
        var c = array<f32, 8>();
        for (var g = 0u; g < G; g++) {
            var acc = 0.0;
            if (valid) {
                for (var j = 0u; j < CG4; j++) {
                    let v = g * CG4 + j;
                    acc += dot(sample_src(t, v), rf[v]);
                }
            }
            c[g] = acc / f32(4u * CG4);
            if (live && dg * DPI + i < NH) {
                sim_out[(g * NH + d) * HW + p] = c[g];
            }
        }
        corrs[i] = c;
    }
    var best = 0.0;
    best = best_of(best, corrs[0], dg * DPI);
    if (DPI > 1u) { best = best_of(best, corrs[1], dg * DPI + 1u); }
    if (DPI > 2u) { best = best_of(best, corrs[2], dg * DPI + 2u); }
    if (DPI > 3u) { best = best_of(best, corrs[3], dg * DPI + 3u); }
    if (DPI > 4u) { best = best_of(best, corrs[4], dg * DPI + 4u); }
    if (DPI > 5u) { best = best_of(best, corrs[5], dg * DPI + 5u); }
    if (DPI > 6u) { best = best_of(best, corrs[6], dg * DPI + 6u); }
    if (DPI > 7u) { best = best_of(best, corrs[7], dg * DPI + 7u); }
    if (live) {
        part_out[dg * HW + p] = best;
    }
}
