// View aggregation numerator from stored correlations (SPEC 3.3 d4):
// agg[G, NH, H, W] (+)= VW_v * Sim_v for one source view, as pm_warp_accumulate
// computes it, for the iteration whose correlations pm_view_weight kept.

@group(0) @binding(0) var<uniform> warp: array<vec4<f32>, 4>;        // only row 3: (view index, first view, -, -)
@group(0) @binding(1) var<storage, read> sim: array<f32>;             // [G, NH, H, W]
@group(0) @binding(2) var<storage, read> view_weights: array<f32>;    // [V, H, W]
@group(0) @binding(3) var<storage, read_write> agg: array<f32>;       // [G, NH, H, W]


@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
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
