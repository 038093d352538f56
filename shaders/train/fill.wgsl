// Sets n elements of dst, from element off on, to value (run-time parameters).
// Pooled buffers come back with old contents: gradients that are summed into
// start from a fill.

struct P {
    n: u32,
    off: u32,
    value: f32,
}

//#bindings uniform p: P; read_write dst

//#entry i < n
    if (live) {
        dst[off + i] = value;
    }
}
