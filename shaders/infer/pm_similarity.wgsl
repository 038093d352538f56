//#import shared/mlp
// View aggregation (SPEC 3.3 d4) and the similarity MLP (d5): cost[d, p] =
// MLP(agg[:, d, p] / (1e-5 + sum_v VW_v(p))).

@group(0) @binding(0) var<storage, read> agg: array<f32>;           // [G, NH, H, W]
@group(0) @binding(1) var<storage, read> view_weights: array<f32>;  // [V, H, W]
@group(0) @binding(2) var<uniform> mlpw: array<vec4<f32>, 4u * G + 45u>;
@group(0) @binding(3) var<storage, read_write> cost: array<f32>;    // [NH, H, W]


@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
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
