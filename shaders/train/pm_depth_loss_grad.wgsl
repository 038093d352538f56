//#import shared/pm_depth_loss
// The PatchMatch depth term (src/train/pm_loss.rs), stage 2 of 2, from the
// summed rows sums = (N, sum of smooth-L1): invocation 0 writes the term's
// mean, terms[term] = sum / N (0 where N = 0), and every pixel the gradient
// of weight * mean, dd = weight * dsmooth-L1(D - GT) / N where valid, else 0.

//#bindings uniform p: P; read depth, gt, mask, sums; read_write terms, dd

//#entry q < n
    let count = sums[0];
    let inv = select(0.0, 1.0 / count, count > 0.0);
    let ev = depth_error(q, hw, d_off, d_bs, gt_off, gt_bs, mask_off, mask_bs);
    let g = select(0.0, weight * dsl1(ev.x, beta) * inv, ev.y > 0.5);
    if (live) {
        dd[dd_off + (q / hw) * dd_bs + q % hw] = g;
    }
    if (live && q == 0u) {
        terms[term] = sums[1] * inv;
    }
}
