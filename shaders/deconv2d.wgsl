// Transposed 2-D convolution, kernel 3, stride 2, padding 1, output padding 1
// (output exactly 2H x 2W), BatchNorm folded, optional ReLU. Planar CHW.
// out[o, Y, X] = sum over taps with Y = 2*yi - 1 + ky, X = 2*xi - 1 + kx.
// Weight block layout as in conv2d: [CIN][3][3][COB/4] vec4, scale, shift, base channel.
// One invocation per PX input pixels writes their 2x2 output quads; the body is
// generated unrolled (src/gpu/unroll.rs, deconv2d_body).

const CB4: u32 = COB / 4u;
const NW: u32 = CIN * 9u * CB4;
// Input pixels per invocation along x, and invocations per row.
const PX: u32 = {{PX}}u;

@group(0) @binding(0) var<storage, read> src: array<f32>;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<uniform> wts: array<vec4<f32>, NW + 2u * CB4 + 1u>;

fn store_out(oy: u32, ox: u32, c0: u32, v: vec4<f32>) {
    let cbase = bitcast<u32>(wts[NW + 2u * CB4].x) + c0;
    var r = fma(v, wts[NW + c0 / 4u], wts[NW + CB4 + c0 / 4u]);
    if (RELU) {
        r = max(r, vec4<f32>(0.0));
    }
    for (var c = 0u; c < 4u; c++) {
        let co = cbase + c;
        if (co < COUT) {
            dst[OUT_OFF + (co * OH + oy) * OW + ox] = r[c];
        }
    }
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let live = linear_id(gid, nwg) < H * XG;
    let id = clamped_id(gid, nwg, H * XG);
    let y = id / XG;
    let x0 = (id % XG) * PX;
{{BODY}}
}
