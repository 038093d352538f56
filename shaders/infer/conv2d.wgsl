// Direct 2-D convolution, BatchNorm kept as (scale, shift) after the sum
// (PyTorch's arithmetic), optional ReLU (src/nn/conv.rs).
//
// Baked: the geometry (K, S and D, the dilation; D = 0: the run-time value
// DIL), the block (PX output pixels of a row x COB
// output channels per invocation) and the weight mode SG. Everything else is a
// run-time value: channel counts, image sizes, padding, plane offsets and
// strides, flags. One pipeline therefore serves every layer of one geometry.
//
// Element (c, y, x) of the input is at IN_OFF + c * IN_CS + (y * W + x) * IN_XS
// (planar CHW: CS = H * W, XS = 1; interleaved HWC: CS = 1, XS = channels), the
// output likewise. The invocation sums input channels CI0 .. CI0 + NCI of the
// layer (weights of channel CI0 + i, input plane i): a channel concatenation
// of two tensors is two dispatches, the first storing raw sums (FLAGS bit 2),
// the second (baked ACC) starting from them: the same additions in the same
// order as one dispatch. FLAGS bit 0: ReLU.
//
// `wts` holds one block of weights: [CIN][K][K][COB/4] vec4, then scale
// [COB/4], shift [COB/4], then a vec4 whose x is the block's first output
// channel (bit pattern of a u32).
//
// SG: per input channel and kernel row the lanes of a subgroup load the
// K * COB/4 weight vec4s between them and broadcast each to all lanes. On
// lavapipe every storage load is a per-lane gather, so lanes that all load the
// same weight pay for it eight times; shared this way each pays an eighth.
// Needs subgroups of at least 8 invocations. Without SG each lane loads its
// own weights.
//
// The body of main is generated, unrolled, by src/gpu/unroll.rs.

const CB4: u32 = COB / 4u;
// Weight vec4s per input channel, and per kernel row.
const WPC: u32 = K * K * CB4;
const WPR: u32 = K * CB4;

//#bindings read src; read_write dst; read wts: array<vec4<f32>>

fn out_index(c: u32, y: u32, x: u32) -> u32 {
    return OUT_OFF + c * OUT_CS + (y * OW + x) * OUT_XS;
}

// The stored value of 4 channels (c .. c + 3) of pixel (x, y), zero where
// there is none (the start of the second part of a concatenation).
fn load_out(x: u32, y: u32, c: u32, live: bool) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    for (var i = 0u; i < 4u; i++) {
        let ok = live && x < OW && c + i < COUT;
        let idx = select(OUT_OFF, out_index(c + i, y, x), ok);
        v[i] = select(0.0, dst[idx], ok);
    }
    return v;
}

// Stores 4 channels (c .. c + 3) of pixel (x, y), if it exists.
fn store_out(x: u32, y: u32, c: u32, v: vec4<f32>, scale: vec4<f32>, shift: vec4<f32>, live: bool) {
    var r = v;
    if ((FLAGS & 4u) == 0u) {
        r = fma(v, scale, shift);
        if ((FLAGS & 1u) != 0u) {
            r = max(r, vec4<f32>(0.0));
        }
    }
    for (var i = 0u; i < 4u; i++) {
        if (live && x < OW && c + i < COUT) {
            dst[out_index(c + i, y, x)] = r[i];
        }
    }
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>{{SG_ARG}}) {
    let live = linear_id(gid, nwg) < NXG * OH;
    let id = clamped_id(gid, nwg, NXG * OH);
    let oy = div_rt(id, NXG);
    let ox0 = (id - oy * NXG) * PX;
    let nw = CIN * WPC;
    let co0 = bitcast<u32>(wts[nw + 2u * CB4].x);
{{BODY}}
}
