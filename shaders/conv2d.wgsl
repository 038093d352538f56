// Direct 2-D convolution with BatchNorm folded into weights and bias, optional ReLU.
// One invocation: PX consecutive output pixels of a row x one block of COB output
// channels. The block's weights live in a uniform buffer laid out as
// [CIN][K][K][COB/4] vec4, then bias [COB/4], then a vec4 whose x is the block's
// first output channel (bit pattern of a u32). Input and output may be planar
// (CHW) or channel-interleaved (HWC), and may start at an element offset, so a
// channel concatenation is just two convolutions writing into one buffer.

const PX: u32 = 4u;
const CB4: u32 = COB / 4u;
const NW: u32 = CIN * K * K * CB4;
const RL: u32 = (PX - 1u) * S + (K - 1u) * D + 1u;
const NXG: u32 = (OW + PX - 1u) / PX;

@group(0) @binding(0) var<storage, read> src: array<f32>;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<uniform> wts: array<vec4<f32>, NW + CB4 + 1u>;

fn in_index(c: u32, y: u32, x: u32) -> u32 {
    if (IN_HWC) {
        return IN_OFF + (y * W + x) * CIN + c;
    }
    return IN_OFF + (c * H + y) * W + x;
}

fn out_index(c: u32, y: u32, x: u32) -> u32 {
    if (OUT_HWC) {
        return OUT_OFF + (y * OW + x) * COUT + c;
    }
    return OUT_OFF + (c * OH + y) * OW + x;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = linear_id(gid, nwg);
    if (id >= NXG * OH) {
        return;
    }
    let oy = id / NXG;
    let ox0 = (id % NXG) * PX;
    var acc: array<array<vec4<f32>, CB4>, PX>;
    for (var g = 0u; g < CB4; g++) {
        let b = wts[NW + g];
        for (var p = 0u; p < PX; p++) {
            acc[p][g] = b;
        }
    }
    let ix0 = i32(ox0 * S) - i32(P);
    for (var ci = 0u; ci < CIN; ci++) {
        for (var ky = 0u; ky < K; ky++) {
            let iy = i32(oy * S + ky * D) - i32(P);
            if (iy < 0 || iy >= i32(H)) {
                continue;
            }
            var row: array<f32, RL>;
            for (var j = 0u; j < RL; j++) {
                let ix = ix0 + i32(j);
                let v = src[in_index(ci, u32(iy), u32(clamp(ix, 0, i32(W) - 1)))];
                row[j] = select(0.0, v, ix >= 0 && ix < i32(W));
            }
            for (var kx = 0u; kx < K; kx++) {
                let wb = ((ci * K + ky) * K + kx) * CB4;
                for (var p = 0u; p < PX; p++) {
                    let v = vec4<f32>(row[p * S + kx * D]);
                    for (var g = 0u; g < CB4; g++) {
                        acc[p][g] = fma(v, wts[wb + g], acc[p][g]);
                    }
                }
            }
        }
    }
    let cbase = bitcast<u32>(wts[NW + CB4].x);
    for (var p = 0u; p < PX; p++) {
        let ox = ox0 + p;
        if (ox >= OW) {
            continue;
        }
        for (var g = 0u; g < CB4; g++) {
            for (var c = 0u; c < 4u; c++) {
                let co = cbase + g * 4u + c;
                if (co < COUT) {
                    var val = acc[p][g][c];
                    if (RELU) {
                        val = max(val, 0.0);
                    }
                    dst[out_index(co, oy, ox)] = val;
                }
            }
        }
    }
}
