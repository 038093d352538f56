// Sets n elements of dst, from element off on, to value (run-time parameters).
// Pooled buffers come back with old contents: gradients that are summed into
// start from a fill.

struct P {
    n: u32,
    off: u32,
    value: f32,
}

@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    //#opaque_locals
    let live = linear_id(gid, nwg) < n;
    let i = clamped_id(gid, nwg, n);
    if (live) {
        dst[off + i] = value;
    }
}
