//#import shared/pm_depth_loss
// The PatchMatch depth term of the whole-network loss (SPEC 7.1;
// src/train/pm_loss.rs), stage 1 of 2: invocation c adds up pixels
// [c chunk, (c + 1) chunk) of the flattened batch in order, and writes
// part[c] = the valid-pixel count, part[nchunks + c] = the sum of
// smooth-L1(D - GT) over them. reduce_rows sums the two rows.

//#bindings uniform p: P; read depth, gt, mask; read_write part

//#entry c < nchunks
    var count = 0.0;
    var sum = 0.0;
    for (var j = 0u; j < chunk; j++) {
        let q = c * chunk + j;
        let ev = depth_error(min(q, n - 1u), hw, d_off, d_bs, gt_off, gt_bs, mask_off, mask_bs);
        let on = q < n && ev.y > 0.5;
        count += select(0.0, 1.0, on);
        sum += select(0.0, sl1(ev.x, beta), on);
    }
    if (live) {
        part[c] = count;
        part[nchunks + c] = sum;
    }
}
