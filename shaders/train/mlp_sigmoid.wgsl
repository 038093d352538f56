// The feature-weight net's final sigmoid in training (SPEC 3.2.5;
// src/nn/mlp_train.rs), element-wise over b items of n elements each:
//   forward  (backward = 0): dst = sigmoid(src)          (src: the logits z)
//   backward (backward = 1): dst = src * y * (1 - y)     (src: dL/dy, y: the forward's output)
// The forward binds src again as y. Views: element i of item k is
// buf[off + k * bstride + i].

struct P {
    n: u32, b: u32, backward: u32, pad0: u32,
    src_off: u32, src_bstride: u32,
    y_off: u32, y_bstride: u32,
    dst_off: u32, dst_bstride: u32,
    pad1: u32, pad2: u32,
}

// src, y: [B, n] views; dst: [B, n] view
//#bindings uniform p: P; read src, y; read_write dst

//#entry j < n * b
    let k = div_rt(j, n);
    let i = j - k * n;
    let a = src[src_off + k * src_bstride + i];
    let s = y[y_off + k * y_bstride + i];
    let value = select(sigmoid(a), a * s * (1.0 - s), backward == 1u);
    if (live) {
        dst[dst_off + k * dst_bstride + i] = value;
    }
}
