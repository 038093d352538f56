// Bilinear x2 upsampling (align_corners=False, the FeatureNet's FPN;
// src/nn/patchmatch_train.rs), training backward as a gather: input texel
// (y, x) of an h x w plane sums dout over the outputs whose taps reach it,
// rows 2y-2 ... 2y+2 and columns 2x-2 ... 2x+2 in order, each with the
// weight the forward (shaders/infer/resize.wgsl, cpu_resize) gave it:
// source c = max(0, (o + 0.5) / 2 - 0.5), i0 = floor(c), i1 = min(i0 + 1, n - 1),
// weight 1 - (c - i0) on i0 and c - i0 on i1. One invocation per input texel
// of every plane; accumulate adds to din.

struct P {
    n: u32, // planes * h * w
    h: u32,
    w: u32,
    accumulate: u32,
}

// dout: [planes, 2h, 2w]
// din: [planes, h, w]
//#bindings uniform p: P; read dout; read_write din

// Weight of input index i in output o of a x2 bilinear upsampling of length n.
fn tap_weight(o: i32, i: u32, n: u32) -> f32 {
    let c = max(0.0, (f32(o) + 0.5) * 0.5 - 0.5);
    let i0 = u32(c);
    let i1 = min(i0 + 1u, n - 1u);
    let l = c - f32(i0);
    return select(0.0, 1.0 - l, i0 == i) + select(0.0, l, i1 == i);
}

//#entry id < n
    let hw = h * w;
    let plane = id / hw;
    let y = (id % hw) / w;
    let x = id % w;
    let oh = 2u * h;
    let ow = 2u * w;
    var acc = 0.0;
    for (var a = 0; a < 5; a++) {
        let oy = 2 * i32(y) - 2 + a;
        let wy = select(0.0, tap_weight(oy, y, h), oy >= 0 && oy < i32(oh));
        for (var b = 0; b < 5; b++) {
            let ox = 2 * i32(x) - 2 + b;
            let inside = oy >= 0 && oy < i32(oh) && ox >= 0 && ox < i32(ow);
            let wx = select(0.0, tap_weight(ox, x, w), inside);
            let o = plane * oh * ow + u32(clamp(oy, 0, i32(oh) - 1)) * ow + u32(clamp(ox, 0, i32(ow) - 1));
            acc += wy * wx * dout[o];
        }
    }
    let total = select(acc, din[id] + acc, accumulate != 0u);
    if (live) {
        din[id] = total;
    }
}
