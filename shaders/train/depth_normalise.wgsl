// Training front end: the stage-1 depth normalised linearly per batch item,
// dn = (d - dmin) / R with (dmin, R) = range[2b], range[2b + 1] (SPEC 4).

struct P {
    n: u32,
    per_item: u32,
}

@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> range: array<f32>;
@group(0) @binding(2) var<storage, read> depth: array<f32>;
@group(0) @binding(3) var<storage, read_write> dn: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    //#opaque_locals
    let live = linear_id(gid, nwg) < n;
    let i = clamped_id(gid, nwg, n);
    let b = i / per_item;
    let v = (depth[i] - range[2u * b]) / range[2u * b + 1u];
    if (live) {
        dn[i] = v;
    }
}
