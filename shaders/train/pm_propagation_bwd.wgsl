//#import shared/sample_b
// Adaptive propagation, training backward (SPEC 3.3 b; src/nn/patchmatch_train.rs).
// Forward: the NS perturbed hypotheses `pre` (constants: the original perturbs
// a detached depth) and P propagated ones, Dp_j = sample_B(pre[NS/2], X_j),
// sorted ascending by a stable insertion sort (pm_hypotheses.wgsl). The sort
// is a permutation: the propagated hypothesis j lands at rank
//   #{i : v_i < v_j} + #{i < NS + j : v_i == v_j},
// and takes the gradient dhyp[rank] of that sorted slot. Its position
// gradient gives the offsets' one:
//   dO[2j], dO[2j+1] = dhyp[rank_j] * d sample_B(pre[NS/2], X_j) / d(X, Y).
// One invocation per pixel; NS + P <= 32.

struct P {
    w: u32,
    h: u32,
    ns: u32,
    np: u32,
    pd: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// pre: [NS, HW]
// offsets: [2P, HW]
// dhyp: [NS + P, HW], sorted order
// doff: [2P, HW]
//#bindings uniform p: P; read pre, offsets, dhyp; read_write doff

//#entry
    let hw = w * h;
    let nh = ns + np;
    let live = linear_id(gid, nwg) < hw;
    let px = clamped_id(gid, nwg, hw);
    let mid = (ns / 2u) * hw;
    var v: array<f32, 32>;
    for (var i = 0u; i < ns; i++) {
        v[i] = pre[i * hw + px];
    }
    var sb: array<SampleB, 16>;
    for (var j = 0u; j < np; j++) {
        let pos = prop_position(offsets[2u * j * hw + px], offsets[(2u * j + 1u) * hw + px], px, j, w, pd);
        sb[j] = sample_b(pos.x, pos.y, w, h);
        var s = 0.0;
        for (var q = 0u; q < 4u; q++) {
            if (sb[j].t.wt[q] != 0.0) {
                s += sb[j].t.wt[q] * pre[mid + sb[j].t.idx[q]];
            }
        }
        v[ns + j] = s;
    }
    for (var j = 0u; j < np; j++) {
        let o = ns + j;
        var rank = 0u;
        for (var i = 0u; i < nh; i++) {
            rank += select(0u, 1u, v[i] < v[o] || (i < o && v[i] == v[o]));
        }
        let b = sb[j];
        let t = b.t;
        let vals = vec4<f32>(pre[mid + t.idx[0]], pre[mid + t.idx[1]], pre[mid + t.idx[2]], pre[mid + t.idx[3]]);
        let gpos = position_grad(b, vals) * dhyp[rank * hw + px];
        if (live) {
            doff[2u * j * hw + px] = gpos.x;
            doff[(2u * j + 1u) * hw + px] = gpos.y;
        }
    }
}
