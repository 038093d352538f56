// Pixel-wise view weight, training backward of the final sigmoid and max
// (SPEC 3.3 d3; src/nn/patchmatch_train.rs). Forward: VW(px) = max_d
// sigmoid(y[d, px]) over the MLP's logits y [NH, HW]; the max takes the first
// of equal values, as torch.max does. Backward from dVW [HW]:
//   dy[d*, px] = dVW s (1 - s) at that hypothesis d*, 0 at the others.
// One invocation per pixel.

struct P {
    hw: u32,
    nh: u32,
    pad0: u32,
    pad1: u32,
}

// y: [NH, HW]
// dvw: [HW]
// dy: [NH, HW]
//#bindings uniform p: P; read y, dvw; read_write dy

//#entry px < hw
    var best = 0u;
    var top = sigmoid(y[px]);
    for (var d = 1u; d < nh; d++) {
        let s = sigmoid(y[d * hw + px]);
        let better = s > top;
        best = select(best, d, better);
        top = select(top, s, better);
    }
    let g = dvw[px] * top * (1.0 - top);
    for (var d = 0u; d < nh; d++) {
        if (live) {
            dy[d * hw + px] = select(0.0, g, d == best);
        }
    }
}
