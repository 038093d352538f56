// ---- folded per-pixel MLP G -> 16 -> 8 -> 1 over the binding `mlpw` ----
fn mlp_eval(x: array<f32, G>) -> f32 {
    let o = mlp_offsets(G);
    var h1: array<f32, 16>;
    for (var i = 0u; i < 16u; i++) {
        var a = mlpw[o.x + i];
        for (var j = 0u; j < G; j++) {
            a = fma(mlpw[i * G + j], x[j], a);
        }
        h1[i] = max(a, 0.0);
    }
    var res = mlpw[o.w + 8u];
    for (var i = 0u; i < 8u; i++) {
        var a = mlpw[o.z + i];
        for (var j = 0u; j < 16u; j++) {
            a = fma(mlpw[o.y + i * 16u + j], h1[j], a);
        }
        res = fma(mlpw[o.w + i], max(a, 0.0), res);
    }
    return res;
}
