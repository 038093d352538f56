// dst = (src - a) / b elementwise, (a, b) from a uniform (depth normalisation).

//#bindings uniform coef: vec4<f32>; read src; read_write dst

//#entry id < N
    let v = (src[id] - coef.x) / coef.y;
    if (live) {
        dst[id] = v;
    }
}
