//! Text generators for kernel bodies that must be fully unrolled. Drivers
//! (lavapipe in particular) keep private arrays indexed in loops in memory; a
//! body written out as straight-line code with one variable per accumulator
//! keeps them in registers.

use std::fmt::Write;

/// Looks up an integer shape constant of the kernel instance being generated.
pub type Shape<'a> = &'a dyn Fn(&str) -> u32;

pub fn conv2d_body(get: Shape) -> String {
    let (k, s, d, cob) = (get("K"), get("S"), get("D"), get("COB"));
    let px = get("PX");
    let cb4 = cob / 4;
    let rl = (px - 1) * s + (k - 1) * d + 1;
    let mut b = String::new();
    for p in 0..px {
        for g in 0..cb4 {
            writeln!(b, "    var a{p}_{g} = vec4<f32>(0.0);").unwrap();
        }
    }
    writeln!(b, "    let ix0 = i32(ox0 * S) - i32(P);").unwrap();
    writeln!(b, "    for (var ci = 0u; ci < CIN; ci++) {{").unwrap();
    for ky in 0..k {
        writeln!(b, "        {{").unwrap();
        writeln!(b, "            let iy = i32(oy * S + {}u) - i32(P);", ky * d).unwrap();
        writeln!(b, "            if (iy >= 0 && iy < i32(H)) {{").unwrap();
        for j in 0..rl {
            writeln!(b, "                let r{j} = vec4<f32>(load_in(ci, u32(iy), ix0 + {j}));").unwrap();
        }
        writeln!(b, "                let wb = (ci * K * K + {}u) * CB4;", ky * k).unwrap();
        for kx in 0..k {
            for p in 0..px {
                for g in 0..cb4 {
                    writeln!(
                        b,
                        "                a{p}_{g} = fma(r{}, wts[wb + {}u], a{p}_{g});",
                        p * s + kx * d,
                        kx * cb4 + g
                    )
                    .unwrap();
                }
            }
        }
        writeln!(b, "            }}").unwrap();
        writeln!(b, "        }}").unwrap();
    }
    writeln!(b, "    }}").unwrap();
    for p in 0..px {
        for g in 0..cb4 {
            writeln!(b, "    store_out(ox0 + {p}u, oy, {}u, a{p}_{g}, live);", g * 4).unwrap();
        }
    }
    b
}

/// Input pixels per invocation of the transposed convolution (along x).
pub const DECONV_PX: u32 = 2;

/// The transposed-convolution body (k3, s2, p1, op1) in its sub-pixel form:
/// each invocation owns DECONV_PX input pixels (y, x0 + p) and writes their
/// output quads (2y + a, 2(x0 + p) + b), a, b in {0, 1}. Row a = 0 takes tap
/// ky = 1 from input row y; row a = 1 takes ky = 2 from row y and ky = 0 from
/// row y + 1 (the same for columns). Per ci: 2 (DECONV_PX + 1) loads, and each
/// weight vec4 loaded once serves DECONV_PX pixels.
pub fn deconv2d_body(get: Shape) -> String {
    /// (output quad index, input neighbour (dy, dx), tap (ky, kx))
    type DeconvTap = (u32, (u32, u32), (u32, u32));
    let cb4 = get("COB") / 4;
    let px = DECONV_PX;
    let mut taps: Vec<DeconvTap> = Vec::new();
    for a in 0..2u32 {
        for bb in 0..2u32 {
            let rows: &[(u32, u32)] = if a == 0 { &[(0, 1)] } else { &[(0, 2), (1, 0)] };
            let cols: &[(u32, u32)] = if bb == 0 { &[(0, 1)] } else { &[(0, 2), (1, 0)] };
            for &(dy, ky) in rows {
                for &(dx, kx) in cols {
                    taps.push((a * 2 + bb, (dy, dx), (ky, kx)));
                }
            }
        }
    }
    taps.sort_by_key(|t| t.2);
    let mut b = String::new();
    for p in 0..px {
        for q in 0..4 {
            for g in 0..cb4 {
                writeln!(b, "    var a{p}_{q}_{g} = vec4<f32>(0.0);").unwrap();
            }
        }
    }
    writeln!(b, "    let hy = y + 1u < H;").unwrap();
    for j in 0..=px {
        writeln!(b, "    let h{j} = x0 + {j}u < W;").unwrap();
        writeln!(b, "    let i0_{j} = select(IN_OFF + y * W, IN_OFF + y * W + x0 + {j}u, h{j});").unwrap();
        writeln!(b, "    let i1_{j} = select(i0_{j}, i0_{j} + W, hy);").unwrap();
    }
    writeln!(b, "    for (var ci = 0u; ci < CIN; ci++) {{").unwrap();
    writeln!(b, "        let o = ci * H * W;").unwrap();
    for j in 0..=px {
        writeln!(b, "        let v0_{j} = vec4<f32>(select(0.0, src[i0_{j} + o], h{j}));").unwrap();
        writeln!(b, "        let v1_{j} = vec4<f32>(select(0.0, src[i1_{j} + o], h{j} && hy));").unwrap();
    }
    writeln!(b, "        let wb = ci * 9u * CB4;").unwrap();
    let mut last = None;
    for (q, (dy, dx), (ky, kx)) in taps {
        for g in 0..cb4 {
            let widx = (ky * 3 + kx) * cb4 + g;
            if last != Some(widx) {
                writeln!(b, "        let w{widx} = wts[wb + {widx}u];").unwrap();
            }
            for p in 0..px {
                writeln!(b, "        a{p}_{q}_{g} = fma(v{dy}_{}, w{widx}, a{p}_{q}_{g});", p + dx).unwrap();
            }
        }
        last = Some((ky * 3 + kx) * cb4 + cb4 - 1);
    }
    writeln!(b, "    }}").unwrap();
    for p in 0..px {
        writeln!(b, "    if (live && x0 + {p}u < W) {{").unwrap();
        for q in 0..4 {
            for g in 0..cb4 {
                writeln!(
                    b,
                    "        store_out(2u * y + {}u, 2u * (x0 + {p}u) + {}u, {}u, a{p}_{q}_{g});",
                    q / 2,
                    q % 2,
                    g * 4
                )
                .unwrap();
            }
        }
        writeln!(b, "    }}").unwrap();
    }
    b
}
