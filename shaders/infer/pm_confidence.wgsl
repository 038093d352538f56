// Photometric confidence (SPEC 5): the probability mass of the 4 hypotheses
// around the expected hypothesis index, [idx-1, idx+2].

@group(0) @binding(0) var<storage, read> prob: array<f32>;         // [NH, H, W]
@group(0) @binding(1) var<storage, read_write> conf: array<f32>;   // [H, W]


@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let live = linear_id(gid, nwg) < HW;
    let p = clamped_id(gid, nwg, HW);
    var e = 0.0;
    for (var d = 0u; d < NH; d++) {
        e += f32(d) * prob[d * HW + p];
    }
    let idx = i32(clamp(trunc(e), 0.0, f32(NH - 1u)));
    var s = 0.0;
    for (var d = idx - 1; d <= idx + 2; d++) {
        if (d >= 0 && d < i32(NH)) {
            s += prob[u32(d) * HW + p];
        }
    }
    if (live) {
        conf[p] = s;
    }
}
