// Depth fusion, per reference pixel (SPEC 6 steps 1, 3-5): photometric mask,
// consistent-view threshold, averaged depth, back-projection to world space.
//   to_world [A | b]: (E_r^-1)[0:3] (K_r^-1 q d; 1) = d A q + b   (composed in f64 on the host)
// Output per pixel: (x, y, z, w) with w = +(n + 1) where kept and -(n + 1) where not.

struct FinalParams {
    to_world: array<vec4<f32>, 3>,
    thr: vec4<f32>, // (photometric threshold, minimum consistent views, -, -)
}

@group(0) @binding(0) var<uniform> fp: FinalParams;
@group(0) @binding(1) var<storage, read> ref_depth: array<f32>;   // [H, W]
@group(0) @binding(2) var<storage, read> ref_conf: array<f32>;    // [H, W]
@group(0) @binding(3) var<storage, read> acc: array<f32>;         // [2, H, W] (unread when !HAS_ACC)
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>; // [H, W]

const INVALID_BELOW: f32 = -1.0e37;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let live = linear_id(gid, nwg) < HW;
    let p = clamped_id(gid, nwg, HW);
    let d = ref_depth[p];
    var n = 0.0;
    var sum = 0.0;
    if (HAS_ACC) {
        n = acc[p];
        sum = acc[HW + p];
    }
    let valid = d > INVALID_BELOW;
    let keep = valid && ref_conf[p] > fp.thr.x && n >= fp.thr.y;
    let avg = (sum + d) / (n + 1.0);
    let q = vec3<f32>(f32(p % W), f32(p / W), 1.0);
    let world = avg * vec3<f32>(dot(fp.to_world[0].xyz, q), dot(fp.to_world[1].xyz, q), dot(fp.to_world[2].xyz, q))
        + vec3<f32>(fp.to_world[0].w, fp.to_world[1].w, fp.to_world[2].w);
    if (live) {
        out[p] = vec4<f32>(select(vec3<f32>(0.0), world, keep), select(-(n + 1.0), n + 1.0, keep));
    }
}
