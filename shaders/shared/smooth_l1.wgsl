// ---- PyTorch's smooth-L1 and its derivative, shared by the loss kernels ----

// smooth-L1(e) with threshold beta: 0.5 e^2 / beta below it, |e| - 0.5 beta above.
fn sl1(e: f32, beta: f32) -> f32 {
    let a = abs(e);
    return select(a - 0.5 * beta, 0.5 * a * a / beta, a < beta);
}

// d smooth-L1(e) / d e with threshold beta (PyTorch; sign(0) = 0).
fn dsl1(e: f32, beta: f32) -> f32 {
    return select(sign(e), e / beta, abs(e) < beta);
}
