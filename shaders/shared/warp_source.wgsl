// ---- shared by the warping kernels (pm_view_weight, pm_warp_accumulate) ----
// Bindings 0-3 and bilinear sampling (variant A taps) of the source feature.

// warp: rows [R | t], then (view index, first view, -, -)
// ref_feat: [H, W, C/4]
// src_feat: [SH, SW, C/4] (a crop of its own size when a view runs in tiles)
// hyp: [NH, H, W]
//#bindings uniform warp: array<vec4<f32>, 4>; read ref_feat: array<vec4<f32>>, src_feat: array<vec4<f32>>, hyp

const C4: u32 = C / 4u;
const CG4: u32 = C4 / G;

fn sample_src(t: Taps, v: u32) -> vec4<f32> {
    return t.wt[0] * src_feat[t.idx[0] * C4 + v] + t.wt[1] * src_feat[t.idx[1] * C4 + v]
         + t.wt[2] * src_feat[t.idx[2] * C4 + v] + t.wt[3] * src_feat[t.idx[3] * C4 + v];
}
