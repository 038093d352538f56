// Transposed 2-D convolution, kernel 3, stride 2, padding 1, output padding 1
// (output exactly 2H x 2W), BatchNorm folded, optional ReLU. Planar CHW.
// out[o, Y, X] = sum over taps with Y = 2*yi - 1 + ky, X = 2*xi - 1 + kx.
// Weight block layout as in conv2d: [CIN][3][3][COB/4] vec4, scale, shift,
// base channel. Channel counts and sizes are run-time values; with SG the
// lanes of a subgroup share the weight loads (see conv2d.wgsl). One
// invocation per PX input pixels writes their 2x2 output quads; the body is
// generated unrolled (src/gpu/unroll.rs, deconv2d_body).

const CB4: u32 = COB / 4u;

//#bindings read src; read_write dst; read wts: array<vec4<f32>>

fn store_out(oy: u32, ox: u32, c0: u32, v: vec4<f32>) {
    let nw = CIN * 9u * CB4;
    let cbase = bitcast<u32>(wts[nw + 2u * CB4].x) + c0;
    var r = fma(v, wts[nw + c0 / 4u], wts[nw + CB4 + c0 / 4u]);
    if ((FLAGS & 1u) != 0u) {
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
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>{{SG_ARG}}) {
    let live = linear_id(gid, nwg) < H * XG;
    let id = clamped_id(gid, nwg, H * XG);
    let y = div_rt(id, XG);
    let x0 = (id - y * XG) * PX;
{{BODY}}
}
