// Pixel-wise view weight of one view: the max of pm_view_weight's NDG partial
// maxima, written to plane `view` of vw_out [V, H, W].

// warp: only row 3: (view index, -, -, -)
// part: [NDG, H, W]
// vw_out: [V, H, W]
//#bindings uniform warp: array<vec4<f32>, 4>; read part; read_write vw_out


//#entry p < HW
    var best = part[p];
    for (var k = 1u; k < NDG; k++) {
        best = max(best, part[k * HW + p]);
    }
    let view = bitcast<u32>(warp[3].x);
    if (live) {
        vw_out[view * HW + p] = best;
    }
}
