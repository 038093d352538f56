// Direct 2-D convolution with BatchNorm folded into weights and bias, optional ReLU.
// One invocation: PX consecutive output pixels of a row x one block of COB
// output channels. The block's weights live in a uniform buffer laid out as
// [CIN][K][K][COB/4] vec4, then scale [COB/4] and shift [COB/4] (y = acc * scale
// + shift, PyTorch's BatchNorm arithmetic), then a vec4 whose x is the block's
// first output channel (bit pattern of a u32). Input and output may be planar
// (CHW) or channel-interleaved (HWC), and may start at an element offset, so a
// channel concatenation is just two convolutions writing into one buffer. The
// input may also be a concatenation of two tensors: channels from CIN_A on
// come from `src_b` (planar), so no concatenated copy has to fit one binding.
// The body of main is generated, unrolled, by src/gpu/unroll.rs.

const CB4: u32 = COB / 4u;
const NW: u32 = CIN * K * K * CB4;

@group(0) @binding(0) var<storage, read> src: array<f32>;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<uniform> wts: array<vec4<f32>, NW + 2u * CB4 + 1u>;
@group(0) @binding(3) var<storage, read> src_b: array<f32>;

fn in_index(c: u32, y: u32, x: u32) -> u32 {
    if (IN_HWC) {
        return IN_OFF + (y * W + x) * CIN + c;
    }
    return IN_OFF + (c * H + y) * W + x;
}

// Input value at column ix (zero outside the image).
fn load_in(c: u32, y: u32, ix: i32) -> f32 {
    let x = u32(clamp(ix, 0, i32(W) - 1));
    var v: f32;
    if (CIN_A >= CIN || c < CIN_A) {
        v = src[in_index(c, y, x)];
    } else {
        v = src_b[((c - CIN_A) * H + y) * W + x];
    }
    return select(0.0, v, ix >= 0 && ix < i32(W));
}

fn out_index(c: u32, y: u32, x: u32) -> u32 {
    if (OUT_HWC) {
        return OUT_OFF + (y * OW + x) * COUT + c;
    }
    return OUT_OFF + (c * OH + y) * OW + x;
}

// Stores 4 channels (block-relative c0..c0+3) of pixel (ox, oy), if it exists.
fn store_out(ox: u32, oy: u32, c0: u32, v: vec4<f32>, live: bool) {
    let base = bitcast<u32>(wts[NW + 2u * CB4].x) + c0;
    var r = fma(v, wts[NW + c0 / 4u], wts[NW + CB4 + c0 / 4u]);
    if (RELU) {
        r = max(r, vec4<f32>(0.0));
    }
    for (var c = 0u; c < 4u; c++) {
        if (live && ox < OW && base + c < COUT) {
            dst[out_index(base + c, oy, ox)] = r[c];
        }
    }
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let live = linear_id(gid, nwg) < NXG * OH;
    let id = clamped_id(gid, nwg, NXG * OH);
    let oy = id / NXG;
    let ox0 = (id % NXG) * PX;
{{BODY}}
}
