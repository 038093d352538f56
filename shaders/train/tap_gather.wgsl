// The input gradient of a bilinear sampling as a gather (src/nn/patchmatch_train.rs;
// the last step of the warp and of the spatial aggregation backward). Entry
// e = 4 (j HW + px) + q is tap q of sample j at pixel px (j: a hypothesis of
// the warp, a neighbour of the aggregation); with the entries sorted by texel
// then entry index (tap_count, tap_scan, tap_place, tap_bucket_sort), texel s
// owns the run sorted[start[s] .. start[s + 1]] and sums over it in ascending
// entry order:
//   dsrc[c, s] (+)= sum_{e in run} wt[e] dsamp[c, e / 4]    (dsamp: [C, NJ, HW]).
// c is a channel of the warped features, or a hypothesis plane of the cost
// (all planes share the neighbours' taps). One invocation per texel.

struct P {
    hw: u32,
    nj: u32,
    c: u32,
    accumulate: u32,
}

// start: [HW + 1]
// dsamp: [C, NJ, HW]
// dsrc: [C, HW]
//#bindings uniform p: P; read start: array<u32>, sorted: array<u32>, wt, dsamp; read_write dsrc

//#entry s < hw
    let first = start[s];
    let end = start[s + 1u];
    let plane = nj * hw;
    // four channels per pass: each entry's index and weight are read once for
    // the four (every channel's sum keeps its own ascending entry order)
    for (var c0 = 0u; c0 < c; c0 += 4u) {
        let cs = min(vec4<u32>(c0, c0 + 1u, c0 + 2u, c0 + 3u), vec4<u32>(c - 1u)) * plane;
        var acc = vec4<f32>(0.0);
        for (var i = first; i < end; i++) {
            let e = sorted[i];
            let j = e / 4u;
            acc += wt[e] * vec4<f32>(dsamp[cs.x + j], dsamp[cs.y + j], dsamp[cs.z + j], dsamp[cs.w + j]);
        }
        for (var k = 0u; k < 4u; k++) {
            let ch = c0 + k;
            let o = min(ch, c - 1u) * hw + s;
            let total = select(acc[k], dsrc[o] + acc[k], accumulate != 0u);
            if (live && ch < c) {
                dsrc[o] = total;
            }
        }
    }
}
