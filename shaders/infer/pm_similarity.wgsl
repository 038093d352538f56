//#import shared/mlp
// View aggregation (SPEC 3.3 d4) and the similarity MLP (d5): cost[d, p] =
// MLP(agg[:, d, p] / (1e-5 + sum_v VW_v(p))).

// agg: [G, NH, H, W]
// view_weights: [V, H, W]
// cost: [NH, H, W]
//#bindings read agg, view_weights; uniform mlpw: array<vec4<f32>, 4u * G + 45u>; read_write cost


//#entry
    let live = linear_id(gid, nwg) < NH * HW;
    let id = clamped_id(gid, nwg, NH * HW);
    let d = div_rt(id, HW); // HW known at run time
    let p = id - d * HW;
    var wsum = 1e-5;
    for (var v = 0u; v < V; v++) {
        wsum += view_weights[v * HW + p];
    }
    var h = mlp_start();
    for (var g = 0u; g < G; g++) {
        h = mlp_add(h, g, agg[(g * NH + d) * HW + p] / wsum);
    }
    let c = mlp_finish(h);
    if (live) {
        cost[id] = c;
    }
}
