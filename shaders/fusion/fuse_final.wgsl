// Depth fusion, per reference pixel (SPEC 6 steps 1, 3-5): photometric mask,
// consistent-view threshold, averaged depth, back-projection to world space.
//   to_world [A | b]: (E_r^-1)[0:3] (K_r^-1 q d; 1) = d A q + b   (composed in f64 on the host)
// Output per pixel: (x, y, z, w) with w = +(n + 1) where kept and -(n + 1) where not.

struct FinalParams {
    to_world: array<vec4<f32>, 3>,
    thr: vec4<f32>, // (photometric threshold, minimum consistent views, -, -)
}

// ref_depth: [H, W]
// ref_conf: [H, W]
// acc: [2, H, W] (unread when !HAS_ACC)
// out: [H, W]
//#bindings uniform fp: FinalParams; read ref_depth, ref_conf, acc; read_write out: array<vec4<f32>>

const INVALID_BELOW: f32 = -1.0e37;

//#entry p < HW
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
