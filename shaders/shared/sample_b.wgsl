// ---- variant-B sampling with its position gradient (training kernels) ----
// The taps of pixel-space position (px, py) exactly as taps_variant_b
// computes them, the fractions, and d(u, v)/d(px, py): W/(W-1) and H/(H-1)
// where the position lies inside the clamp range, 0 where it was clamped
// (PyTorch's border padding passes no gradient there).

struct SampleB {
    t: Taps,
    fx: f32,
    fy: f32,
    gx: f32,
    gy: f32,
}

fn sample_b(px: f32, py: f32, w: u32, h: u32) -> SampleB {
    let fw = f32(w);
    let fh = f32(h);
    let xn = px / ((fw - 1.0) / 2.0) - 1.0;
    let yn = py / ((fh - 1.0) / 2.0) - 1.0;
    let ur = (xn + 1.0) * (fw / 2.0) - 0.5;
    let vr = (yn + 1.0) * (fh / 2.0) - 0.5;
    let u = clamp(ur, 0.0, fw - 1.0);
    let v = clamp(vr, 0.0, fh - 1.0);
    let gx = select(0.0, fw / (fw - 1.0), ur >= 0.0 && ur <= fw - 1.0);
    let gy = select(0.0, fh / (fh - 1.0), vr >= 0.0 && vr <= fh - 1.0);
    return SampleB(bilinear_taps(u, v, w, h), u - floor(u), v - floor(v), gx, gy);
}

// Evaluation position (SPEC 3.2.4) of neighbour k at pixel px: base offset
// grid9(k) dilated by ed plus the learned offset [18, HW], summed as
// eval_taps.wgsl does.
fn eval_position(offsets_x: f32, offsets_y: f32, px: u32, k: u32, w: u32, ed: u32) -> vec2<f32> {
    let base = grid9(k) * f32(ed);
    return vec2<f32>(f32(px % w) + (base.y + offsets_x), f32(px / w) + (base.x + offsets_y));
}

// Propagation position (SPEC 3.2.4) of neighbour j at pixel px: ring8(j % 8)
// scaled by the dilation pd (doubled for j >= 8) plus the learned offset
// [2P, HW], summed as pm_hypotheses.wgsl does.
fn prop_position(offsets_x: f32, offsets_y: f32, px: u32, j: u32, w: u32, pd: u32) -> vec2<f32> {
    let scale = select(1.0, 2.0, j >= 8u) * f32(pd);
    let base = ring8(j % 8u) * scale;
    return vec2<f32>(f32(px % w) + (base.y + offsets_x), f32(px / w) + (base.x + offsets_y));
}

// d(sample)/d(position) of a bilinear sample whose four tap values (in tap
// order) are `v`, the clamp's zero gradient included.
fn position_grad(b: SampleB, v: vec4<f32>) -> vec2<f32> {
    let du = (1.0 - b.fy) * (v[1] - v[0]) + b.fy * (v[3] - v[2]);
    let dv = (1.0 - b.fx) * (v[2] - v[0]) + b.fx * (v[3] - v[1]);
    return vec2<f32>(du * b.gx, dv * b.gy);
}
