//! Helpers of the gradient checks: precision casts, relative error and
//! central differences.

/// The elements in f64.
pub fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// The elements in f32 (rounded).
pub fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// max |a - b| / max |b| in f64.
pub fn rel64(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let d = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    d / b.iter().map(|x| x.abs()).fold(1e-300, f64::max)
}

/// Central differences of `f` with respect to every element of `x`.
pub fn central(x: &[f64], eps: f64, f: &dyn Fn(&[f64]) -> f64) -> Vec<f64> {
    let mut x = x.to_vec();
    (0..x.len())
        .map(|i| {
            let x0 = x[i];
            x[i] = x0 + eps;
            let up = f(&x);
            x[i] = x0 - eps;
            let down = f(&x);
            x[i] = x0;
            (up - down) / (2.0 * eps)
        })
        .collect()
}

/// Σ a · b.
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}
