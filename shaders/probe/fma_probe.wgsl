// Device probe: is fma() fused here? values = (a, b, c, result); the result is
// a * b + c with one rounding (fused) or two (a multiply, then an add).

//#bindings read_write values

@compute @workgroup_size(1)
fn main() {
    values[3] = fma(values[0], values[1], values[2]);
}
