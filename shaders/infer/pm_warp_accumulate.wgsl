//#import shared/warp_source
// Fused homography warping + group-wise correlation + view-weighted
// accumulation for one source view (SPEC 3.3 d1, d2, d4 numerator). One
// invocation per (hypothesis, pixel); no warped feature volume is stored, only
// the running sum agg[G, NH, H, W] += VW_v * Sim_v.

// view_weights: [V, H, W]
// agg: [G, NH, H, W]
//#bindings read view_weights; read_write agg

// Bindings 0-3 (warp block, reference and source features, hypotheses) and
// sample_src come from warp_source.wgsl.

// DPI hypotheses per invocation share one load of the reference feature.
const NDG: u32 = (NH + DPI - 1u) / DPI;

//#entry
    let live = linear_id(gid, nwg) < NDG * HW;
    let id = clamped_id(gid, nwg, NDG * HW);
    let d0 = (id / HW) * DPI;
    let p = id % HW;
    let view = bitcast<u32>(warp[3].x);
    let first = bitcast<u32>(warp[3].y) != 0u;
    var rf: array<vec4<f32>, C4>;
    if (DPI > 1u) {
        for (var v = 0u; v < C4; v++) {
            rf[v] = ref_feat[p * C4 + v];
        }
    }
    let pix = vec3<f32>(f32(p % W), f32(p / W), 1.0);
    let rx = vec3<f32>(dot(warp[0].xyz, pix), dot(warp[1].xyz, pix), dot(warp[2].xyz, pix));
    let tr = vec3<f32>(warp[0].w, warp[1].w, warp[2].w);
    let vw = view_weights[view * HW + p];
    // a constant trip count and no branch around the sampling: the loop body
    // runs unmasked on lavapipe (taps of an invalid projection have weight 0
    // and clamped indices; its correlation is replaced by 0)
    for (var i = 0u; i < DPI; i++) {
        let d = min(d0 + i, NH - 1u);
        let q = rx * hyp[d * HW + p] + tr;
        let valid = q.z > 1e-3;
        let t = taps_variant_a(q.x / q.z, q.y / q.z, SW, SH);
        for (var g = 0u; g < G; g++) {
            var acc = 0.0;
            for (var j = 0u; j < CG4; j++) {
                let v = g * CG4 + j;
                var r: vec4<f32>;
                if (DPI > 1u) {
                    r = rf[v];
                } else {
                    r = ref_feat[p * C4 + v];
                }
                acc += dot(sample_src(t, v), r);
            }
            let o = (g * NH + d) * HW + p;
            let contrib = vw * (select(0.0, acc, valid) / f32(4u * CG4));
            let total = select(agg[o] + contrib, contrib, first);
            if (live && d0 + i < NH) {
                agg[o] = total;
            }
        }
    }
}
