// Fused homography warping + group-wise correlation + view-weighted
// accumulation for one source view (SPEC 3.3 d1, d2, d4 numerator). One
// invocation per (hypothesis, pixel); no warped feature volume is stored, only
// the running sum agg[G, NH, H, W] += VW_v * Sim_v.

@group(0) @binding(0) var<uniform> warp: array<vec4<f32>, 4>;      // rows [R | t], then (view index, first view, -, -)
@group(0) @binding(1) var<storage, read> ref_feat: array<f32>;      // [H, W, C]
@group(0) @binding(2) var<storage, read> src_feat: array<f32>;      // [H, W, C]
@group(0) @binding(3) var<storage, read> hyp: array<f32>;           // [NH, H, W]
@group(0) @binding(4) var<storage, read> view_weights: array<f32>;  // [V, H, W]
@group(0) @binding(5) var<storage, read_write> agg: array<f32>;     // [G, NH, H, W]

const HW: u32 = H * W;
const CG: u32 = C / G;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = linear_id(gid, nwg);
    if (id >= NH * HW) {
        return;
    }
    let d = id / HW;
    let p = id % HW;
    let view = bitcast<u32>(warp[3].x);
    let first = bitcast<u32>(warp[3].y) != 0u;
    let pix = vec3<f32>(f32(p % W), f32(p / W), 1.0);
    let rx = vec3<f32>(dot(warp[0].xyz, pix), dot(warp[1].xyz, pix), dot(warp[2].xyz, pix));
    let q = rx * hyp[id] + vec3<f32>(warp[0].w, warp[1].w, warp[2].w);
    let vw = view_weights[view * HW + p];
    var corr: array<f32, G>;
    if (q.z > 1e-3) {
        let t = taps_variant_a(q.x / q.z, q.y / q.z, W, H);
        for (var g = 0u; g < G; g++) {
            var acc = 0.0;
            for (var j = 0u; j < CG; j++) {
                let c = g * CG + j;
                let s = t.wt[0] * src_feat[t.idx[0] * C + c] + t.wt[1] * src_feat[t.idx[1] * C + c]
                      + t.wt[2] * src_feat[t.idx[2] * C + c] + t.wt[3] * src_feat[t.idx[3] * C + c];
                acc += s * ref_feat[p * C + c];
            }
            corr[g] = acc / f32(CG);
        }
    }
    for (var g = 0u; g < G; g++) {
        let o = (g * NH + d) * HW + p;
        if (first) {
            agg[o] = vw * corr[g];
        } else {
            agg[o] = agg[o] + vw * corr[g];
        }
    }
}
