// Photometric confidence (SPEC 5): the probability mass of the 4 hypotheses
// around the expected hypothesis index, [idx-1, idx+2].

// prob: [NH, H, W]
// conf: [H, W]
//#bindings read prob; read_write conf


//#entry p < HW
    var e = 0.0;
    for (var d = 0u; d < NH; d++) {
        e += f32(d) * prob[d * HW + p];
    }
    let idx = i32(clamp(trunc(e), 0.0, f32(NH - 1u)));
    var s = 0.0;
    for (var d = idx - 1; d <= idx + 2; d++) {
        if (d >= 0 && d < i32(NH)) {
            s += prob[u32(d) * HW + p];
        }
    }
    if (live) {
        conf[p] = s;
    }
}
