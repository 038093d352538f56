// Pixel-wise view weight of one view: the max of pm_view_weight's NDG partial
// maxima, written to plane `view` of vw_out [V, H, W].

@group(0) @binding(0) var<uniform> warp: array<vec4<f32>, 4>;        // only row 3: (view index, -, -, -)
@group(0) @binding(1) var<storage, read> part: array<f32>;            // [NDG, H, W]
@group(0) @binding(2) var<storage, read_write> vw_out: array<f32>;    // [V, H, W]


@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let live = linear_id(gid, nwg) < HW;
    let p = clamped_id(gid, nwg, HW);
    var best = part[p];
    for (var k = 1u; k < NDG; k++) {
        best = max(best, part[k * HW + p]);
    }
    let view = bitcast<u32>(warp[3].x);
    if (live) {
        vw_out[view * HW + p] = best;
    }
}
