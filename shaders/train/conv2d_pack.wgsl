// Packs a convolution weight, kept in its PyTorch layout [first][second][K*K]
// in the parameter buffer, into the layout conv2d_train.wgsl reads: for each
// block of 8 channels of one index (the kernel's output channels), the other
// index, then the taps, then the 8 channels (zero past the last one):
//   packed[((blk * other + o) * kk + t) * 8 + j] = w[first][second][tap]
// with (first, second) = (blk * 8 + j, o), or (o, blk * 8 + j) when the block
// runs over the second index (flags bit 0), and tap = t, or kk - 1 - t when
// the taps are flipped (flags bit 1: the backward-data of a stride-1 conv).
// Recorded before each use, so a replayed command list follows the optimizer.

struct P {
    first: u32,
    second: u32,
    kk: u32,
    w_off: u32,
    flags: u32,
}

//#bindings uniform p: P; read wsrc; read_write packed

//#entry
    let over_second = (flags & 1u) != 0u;
    let flip = (flags & 2u) != 0u;
    let nblocked = select(first, second, over_second);
    let other = select(second, first, over_second);
    let n = (nblocked + 7u) / 8u * 8u * other * kk;
    let live = linear_id(gid, nwg) < n;
    let id = clamped_id(gid, nwg, n);
    let j = id % 8u;
    let t = (id / 8u) % kk;
    let o = (id / (8u * kk)) % other;
    let ch = id / (8u * kk * other) * 8u + j;
    let tap = select(t, kk - 1u - t, flip);
    let chc = min(ch, nblocked - 1u);
    let f = select(chc, o, over_second);
    let s = select(o, chc, over_second);
    let v = select(0.0, wsrc[w_off + (f * second + s) * kk + tap], ch < nblocked);
    if (live) {
        packed[id] = v;
    }
}
