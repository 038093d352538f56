// View aggregation numerator from stored correlations (SPEC 3.3 d4):
// agg[G, NH, H, W] (+)= VW_v * Sim_v for one source view, as pm_warp_accumulate
// computes it, for the iteration whose correlations pm_view_weight kept.

// warp: only row 3: (view index, first view, -, -)
// sim: [G, NH, H, W]
// view_weights: [V, H, W]
// agg: [G, NH, H, W]
//#bindings uniform warp: array<vec4<f32>, 4>; read sim, view_weights; read_write agg


//#entry
    let live = linear_id(gid, nwg) < G * NH * HW;
    let id = clamped_id(gid, nwg, G * NH * HW);
    let p = id - div_rt(id, HW) * HW; // id % HW, HW known at run time
    let view = bitcast<u32>(warp[3].x);
    let first = bitcast<u32>(warp[3].y) != 0u;
    let contrib = view_weights[view * HW + p] * sim[id];
    let total = select(agg[id] + contrib, contrib, first);
    if (live) {
        agg[id] = total;
    }
}
