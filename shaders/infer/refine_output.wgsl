// PatchmatchNet residual refinement output (SPEC 4.1):
// D0 = (up2_nearest(Dn) + r) * (dmax - dmin) + dmin, on an H x W output.

@group(0) @binding(0) var<uniform> coef: vec4<f32>; // (dmin, dmax - dmin, -, -)
@group(0) @binding(1) var<storage, read> dn: array<f32>;
@group(0) @binding(2) var<storage, read> residual: array<f32>;
@group(0) @binding(3) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let live = linear_id(gid, nwg) < H * W;
    let id = clamped_id(gid, nwg, H * W);
    let y = id / W;
    let x = id % W;
    let up = dn[(y / 2u) * (W / 2u) + x / 2u];
    let v = (up + residual[id]) * coef.y + coef.x;
    if (live) {
        dst[id] = v;
    }
}
