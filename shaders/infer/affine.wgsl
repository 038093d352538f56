// dst = (src - a) / b elementwise, (a, b) from a uniform (depth normalisation).

@group(0) @binding(0) var<uniform> coef: vec4<f32>;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let live = linear_id(gid, nwg) < N;
    let id = clamped_id(gid, nwg, N);
    let v = (src[id] - coef.x) / coef.y;
    if (live) {
        dst[id] = v;
    }
}
