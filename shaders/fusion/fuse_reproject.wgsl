// Depth fusion, geometric check of one reference view against one source view
// (SPEC 6 step 2). The per-pair matrices are composed in f64 on the host:
//   to_src  [B | c]: K_j (E_j E_r^-1)[0:3] (K_r^-1 q d; 1)  = d B q + c
//   back_z  row 2 of [C | e]: reference-camera z of K_j^-1 [u v 1] s, moved to view r
//   to_ref  [F | g]: K_r of the same point                  = s F [u v 1] + g
// Accumulates the consistent-view count and the sum of re-projected depths.

struct PairParams {
    to_src: array<vec4<f32>, 3>,
    back_z: vec4<f32>,
    to_ref: array<vec4<f32>, 3>,
    thr: vec4<f32>, // (pixel threshold, relative depth threshold, -, -)
}

// ref_depth: [H, W]
// src_depth: [SH, SW]
// acc: [2, H, W]: count, depth sum
//#bindings uniform pp: PairParams; read ref_depth, src_depth; read_write acc

// Non-finite input values arrive as this sentinel (anything below -1e37).
const INVALID_BELOW: f32 = -1.0e37;

// OpenCV remap, bilinear, constant border 0: taps outside the map contribute 0.
// Returns a value below INVALID_BELOW when a tap that lies inside is non-finite.
fn sample_src(u: f32, v: f32) -> f32 {
    if (!(u > -1.0 && u < f32(SW) && v > -1.0 && v < f32(SH))) {
        return 0.0;
    }
    let x0 = floor(u);
    let y0 = floor(v);
    let fx = u - x0;
    let fy = v - y0;
    let ix = i32(x0);
    let iy = i32(y0);
    var s = 0.0;
    var bad = false;
    for (var k = 0; k < 4; k++) {
        let xi = ix + (k & 1);
        let yi = iy + (k >> 1u);
        if (xi >= 0 && xi < i32(SW) && yi >= 0 && yi < i32(SH)) {
            let val = src_depth[u32(yi) * SW + u32(xi)];
            bad = bad || val < INVALID_BELOW;
            let wx = select(1.0 - fx, fx, (k & 1) == 1);
            let wy = select(1.0 - fy, fy, (k >> 1u) == 1);
            s += wx * wy * val;
        }
    }
    return select(s, -3.0e38, bad);
}

//#entry p < HW
    var n = 0.0;
    var sum = 0.0;
    if (!FIRST) {
        n = acc[p];
        sum = acc[HW + p];
    }
    let d = ref_depth[p];
    if (d != 0.0 && d > INVALID_BELOW) {
        let x = f32(p % W);
        let y = f32(p / W);
        let q = vec3<f32>(x, y, 1.0);
        let pj = d * vec3<f32>(dot(pp.to_src[0].xyz, q), dot(pp.to_src[1].xyz, q), dot(pp.to_src[2].xyz, q))
            + vec3<f32>(pp.to_src[0].w, pp.to_src[1].w, pp.to_src[2].w);
        if (pj.z != 0.0) {
            let u = pj.x / pj.z;
            let v = pj.y / pj.z;
            let s = sample_src(u, v);
            if (s > INVALID_BELOW) {
                let r = vec3<f32>(u, v, 1.0);
                let dre = s * dot(pp.back_z.xyz, r) + pp.back_z.w;
                let k = s * vec3<f32>(dot(pp.to_ref[0].xyz, r), dot(pp.to_ref[1].xyz, r), dot(pp.to_ref[2].xyz, r))
                    + vec3<f32>(pp.to_ref[0].w, pp.to_ref[1].w, pp.to_ref[2].w);
                if (k.z != 0.0) {
                    let dx = k.x / k.z - x;
                    let dy = k.y / k.z - y;
                    let dist = sqrt(dx * dx + dy * dy);
                    let rel = abs(dre - d) / abs(d);
                    // the reference divides by the signed depth
                    let rel_ok = select(rel < pp.thr.y, true, d < 0.0);
                    if (dist < pp.thr.x && rel_ok) {
                        n += 1.0;
                        sum += dre;
                    }
                }
            }
        }
    }
    if (live) {
        acc[p] = n;
        acc[HW + p] = sum;
    }
}
