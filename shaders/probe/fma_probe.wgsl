// Device probe: is fma() fused here? values = (a, b, c, result); the result is
// a * b + c with one rounding (fused) or two (a multiply, then an add).

@group(0) @binding(0) var<storage, read_write> values: array<f32>;

@compute @workgroup_size(1)
fn main() {
    values[3] = fma(values[0], values[1], values[2]);
}
