// Pixel-wise view weight, training forward (SPEC 3.3 d3; src/train/stage_train.rs):
// VW_v(px) = max_d sigmoid(y[d, px]) over the pixel-wise net's logits
// y [NH, HW] (at y_off), the first of equal values as torch.max, written to
// row `view` of vw [V, HW] (at vw_off). Twin: view_weight_t. One invocation per pixel.

struct P {
    hw: u32,
    nh: u32,
    view: u32,
    y_off: u32,
    vw_off: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// y: [NH, HW] at y_off
// vw: [V, HW] at vw_off
//#bindings uniform p: P; read y; read_write vw

//#entry px < hw
    var top = sigmoid(y[y_off + px]);
    for (var d = 1u; d < nh; d++) {
        let s = sigmoid(y[y_off + d * hw + px]);
        top = select(top, s, s > top);
    }
    if (live) {
        vw[vw_off + view * hw + px] = top;
    }
}
