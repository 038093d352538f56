// ---- evaluation positions (SPEC 3.2.4), over the binding `eval_offsets` ----
// Taps (variant B) of evaluation neighbour k of pixel p: base offset grid9(k)
// dilated by ED, plus the learned offset, summed in PatchmatchNet's order.
fn eval_taps(p: u32, k: u32) -> Taps {
    let base = grid9(k) * f32(ED);
    let x = f32(p % W) + (base.y + eval_offsets[(2u * k) * HW + p]);
    let y = f32(p / W) + (base.x + eval_offsets[(2u * k + 1u) * HW + p]);
    return taps_variant_b(x, y, W, H);
}
