// Transposed 2-D convolution, kernel 3, stride 2, padding 1, output padding 1
// (output exactly 2H x 2W), BatchNorm folded, optional ReLU. Planar CHW.
// out[o, Y, X] = sum over taps with Y = 2*yi - 1 + ky, X = 2*xi - 1 + kx.
// Weight block layout as in conv2d: [CIN][3][3][COB/4] vec4, scale, shift, base channel.

const CB4: u32 = COB / 4u;
const NW: u32 = CIN * 9u * CB4;
const OH: u32 = 2u * H;
const OW: u32 = 2u * W;

@group(0) @binding(0) var<storage, read> src: array<f32>;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<uniform> wts: array<vec4<f32>, NW + 2u * CB4 + 1u>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = linear_id(gid, nwg);
    if (id >= OH * OW) {
        return;
    }
    let oy = i32(id / OW);
    let ox = i32(id % OW);
    var acc: array<vec4<f32>, CB4>;
    for (var g = 0u; g < CB4; g++) {
        acc[g] = vec4<f32>(0.0);
    }
    for (var ky = 0u; ky < 3u; ky++) {
        let ty = oy + 1 - i32(ky);
        if (ty < 0 || (ty & 1) != 0 || ty / 2 >= i32(H)) {
            continue;
        }
        let yi = u32(ty / 2);
        for (var kx = 0u; kx < 3u; kx++) {
            let tx = ox + 1 - i32(kx);
            if (tx < 0 || (tx & 1) != 0 || tx / 2 >= i32(W)) {
                continue;
            }
            let xi = u32(tx / 2);
            for (var ci = 0u; ci < CIN; ci++) {
                let v = vec4<f32>(src[IN_OFF + (ci * H + yi) * W + xi]);
                let wb = ((ci * 3u + ky) * 3u + kx) * CB4;
                for (var g = 0u; g < CB4; g++) {
                    acc[g] = fma(v, wts[wb + g], acc[g]);
                }
            }
        }
    }
    let cbase = bitcast<u32>(wts[NW + 2u * CB4].x);
    for (var g = 0u; g < CB4; g++) {
        let y = fma(acc[g], wts[NW + g], wts[NW + CB4 + g]);
        for (var c = 0u; c < 4u; c++) {
            let co = cbase + g * 4u + c;
            if (co < COUT) {
                var val = y[c];
                if (RELU) {
                    val = max(val, 0.0);
                }
                dst[OUT_OFF + (co * OH + u32(oy)) * OW + u32(ox)] = val;
            }
        }
    }
}
