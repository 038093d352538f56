//! Text generators for kernel bodies that must be fully unrolled. Drivers
//! (lavapipe in particular) keep private arrays indexed in loops in memory; a
//! body written out as straight-line code with one variable per accumulator
//! keeps them in registers.

use std::fmt::Write;

/// Looks up an integer shape constant of the kernel instance being generated.
pub type Shape<'a> = &'a dyn Fn(&str) -> u32;

pub fn conv2d_body(get: Shape) -> String {
    let c = ConvUnroll::new(get);
    let mut b = String::new();
    c.write_offsets(&mut b);
    c.write_accumulators(&mut b, get("ACC") != 0);
    c.write_channel_loop(&mut b);
    c.write_stores(&mut b);
    b
}

/// The shape of one unrolled `conv2d` body: kernel, stride, baked dilation
/// (0 for a run-time one), output channels per block (in vec4s), pixels per
/// invocation, and the input columns one kernel row of the block reads.
struct ConvUnroll {
    k: u32,
    s: u32,
    d: u32,
    px: u32,
    sg: bool,
    cb4: u32,
    per_row: u32,
    cols: Vec<String>,
}

impl ConvUnroll {
    fn new(get: Shape) -> Self {
        let (k, s, d, cob) = (get("K"), get("S"), get("D"), get("COB"));
        let (px, sg) = (get("PX"), get("SG") != 0);
        // The input columns one kernel row of the block reads, and which of them
        // tap (p, kx) takes. With a baked dilation neighbouring pixels share
        // columns; D = 0 stands for a run-time dilation (DIL), one column per tap.
        let cols: Vec<String> = if d > 0 {
            let rl = (px - 1) * s + (k - 1) * d + 1;
            (0..rl).map(|j| format!("ix0 + {j}")).collect()
        } else {
            (0..px)
                .flat_map(|p| (0..k).map(move |kx| format!("ix0 + {} + {kx} * i32(DIL)", p * s)))
                .collect()
        };
        ConvUnroll {
            k,
            s,
            d,
            px,
            sg,
            cb4: cob / 4,
            per_row: k * (cob / 4),
            cols,
        }
    }

    /// The column of `cols` that tap `kx` of pixel `p` reads.
    fn col_of(&self, p: u32, kx: u32) -> u32 {
        if self.d > 0 { p * self.s + kx * self.d } else { p * self.k + kx }
    }

    /// Per column and kernel row: clamped offset and whether it is inside;
    /// with subgroups, each lane's weight index.
    fn write_offsets(&self, b: &mut String) {
        let dil = if self.d > 0 { format!("{}u", self.d) } else { "DIL".to_string() };
        writeln!(b, "    let ix0 = i32(ox0 * S) - i32(P);").unwrap();
        for (j, c) in self.cols.iter().enumerate() {
            writeln!(b, "    let xo{j} = u32(clamp({c}, 0, i32(W) - 1)) * IN_XS;").unwrap();
            writeln!(b, "    let xk{j} = {c} >= 0 && {c} < i32(W);").unwrap();
        }
        for ky in 0..self.k {
            writeln!(b, "    let iy{ky} = i32(oy * S + {ky}u * {dil}) - i32(P);").unwrap();
            writeln!(b, "    let yo{ky} = u32(clamp(iy{ky}, 0, i32(H) - 1)) * W * IN_XS;").unwrap();
            writeln!(b, "    let yk{ky} = iy{ky} >= 0 && iy{ky} < i32(H);").unwrap();
        }
        if self.sg {
            for q in 0..self.per_row.div_ceil(8) {
                writeln!(b, "    let l{q} = min({}u + sgl, {}u);", q * 8, self.per_row - 1).unwrap();
            }
        }
    }

    /// One accumulator per pixel and channel vec4: zero, or the output's
    /// current value when the kernel adds to it (`from_dst`).
    fn write_accumulators(&self, b: &mut String, from_dst: bool) {
        for p in 0..self.px {
            for g in 0..self.cb4 {
                if from_dst {
                    writeln!(b, "    var a{p}_{g} = load_out(ox0 + {p}u, oy, co0 + {}u, live);", g * 4).unwrap();
                } else {
                    writeln!(b, "    var a{p}_{g} = vec4<f32>(0.0);").unwrap();
                }
            }
        }
    }

    /// The loop over input channels, every kernel row written out.
    fn write_channel_loop(&self, b: &mut String) {
        writeln!(b, "    for (var ci = 0u; ci < NCI; ci++) {{").unwrap();
        writeln!(b, "        let cb = IN_OFF + ci * IN_CS;").unwrap();
        writeln!(b, "        let wc = (CI0 + ci) * WPC;").unwrap();
        for ky in 0..self.k {
            self.write_kernel_row(b, ky);
        }
        writeln!(b, "    }}").unwrap();
    }

    /// Kernel row `ky`: its input row, its weights, the multiply-adds.
    fn write_kernel_row(&self, b: &mut String, ky: u32) {
        let (cb4, per_row) = (self.cb4, self.per_row);
        writeln!(b, "        {{").unwrap();
        writeln!(b, "            let rb = cb + yo{ky};").unwrap();
        for j in 0..self.cols.len() {
            writeln!(
                b,
                "            let r{j} = vec4<f32>(select(0.0, src[rb + xo{j}], yk{ky} && xk{j}));"
            )
            .unwrap();
        }
        writeln!(b, "            let wr = wc + {}u;", ky * per_row).unwrap();
        for i in 0..per_row {
            if self.sg {
                if i % 8 == 0 {
                    writeln!(b, "            let q{} = wts[wr + l{}];", i / 8, i / 8).unwrap();
                }
                writeln!(b, "            let w{i} = subgroupBroadcast(q{}, {}u);", i / 8, i % 8).unwrap();
            } else {
                writeln!(b, "            let w{i} = wts[wr + {i}u];").unwrap();
            }
        }
        for kx in 0..self.k {
            for p in 0..self.px {
                for g in 0..cb4 {
                    writeln!(
                        b,
                        "            a{p}_{g} = fma(r{}, w{}, a{p}_{g});",
                        self.col_of(p, kx),
                        kx * cb4 + g
                    )
                    .unwrap();
                }
            }
        }
        writeln!(b, "        }}").unwrap();
    }

    /// Scale and shift per channel vec4, then the stores.
    fn write_stores(&self, b: &mut String) {
        for g in 0..self.cb4 {
            writeln!(b, "    let sc{g} = wts[nw + {g}u];").unwrap();
            writeln!(b, "    let sh{g} = wts[nw + CB4 + {g}u];").unwrap();
        }
        for p in 0..self.px {
            for g in 0..self.cb4 {
                writeln!(b, "    store_out(ox0 + {p}u, oy, co0 + {}u, a{p}_{g}, sc{g}, sh{g}, live);", g * 4).unwrap();
            }
        }
    }
}

/// Flag bits of the convolution kernel (its `FLAGS` run-time value).
pub const FLAG_RELU: u32 = 1;
/// Store raw sums: no scale, shift or ReLU (the first part of a concatenation).
pub const FLAG_RAW: u32 = 4;

/// The transposed-convolution body (k3, s2, p1, op1) in its sub-pixel form:
/// each invocation owns DECONV_PX input pixels (y, x0 + p) and writes their
/// output quads (2y + a, 2(x0 + p) + b), a, b in {0, 1}. Row a = 0 takes tap
/// ky = 1 from input row y; row a = 1 takes ky = 2 from row y and ky = 0 from
/// row y + 1 (the same for columns). Per ci: 2 (DECONV_PX + 1) loads, and each
/// weight vec4 loaded once serves DECONV_PX pixels.
pub fn deconv2d_body(get: Shape) -> String {
    let cb4 = get("COB") / 4;
    let (px, sg) = (get("PX"), get("SG") != 0);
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
    write_deconv_channel_loop(&mut b, cb4, px, sg);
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

/// (output quad index, input neighbour (dy, dx), tap (ky, kx))
type DeconvTap = (u32, (u32, u32), (u32, u32));

/// Every (quad, neighbour, tap) of the sub-pixel form, in tap order.
fn deconv_taps() -> Vec<DeconvTap> {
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
    taps
}

/// The loop over input channels of the transposed body: loads, weights
/// (each loaded once), multiply-adds.
fn write_deconv_channel_loop(b: &mut String, cb4: u32, px: u32, sg: bool) {
    let per_ci = 9 * cb4;
    writeln!(b, "    for (var ci = 0u; ci < CIN; ci++) {{").unwrap();
    writeln!(b, "        let o = ci * H * W;").unwrap();
    for j in 0..=px {
        writeln!(b, "        let v0_{j} = vec4<f32>(select(0.0, src[i0_{j} + o], h{j}));").unwrap();
        writeln!(b, "        let v1_{j} = vec4<f32>(select(0.0, src[i1_{j} + o], h{j} && hy));").unwrap();
    }
    writeln!(b, "        let wb = ci * 9u * CB4;").unwrap();
    if sg {
        for q in 0..per_ci.div_ceil(8) {
            writeln!(b, "        let q{q} = wts[wb + min({}u + sgl, {}u)];", q * 8, per_ci - 1).unwrap();
        }
    }
    let mut last = None;
    for (q, (dy, dx), (ky, kx)) in deconv_taps() {
        for g in 0..cb4 {
            let widx = (ky * 3 + kx) * cb4 + g;
            if last != Some(widx) {
                if sg {
                    writeln!(b, "        let w{widx} = subgroupBroadcast(q{}, {}u);", widx / 8, widx % 8).unwrap();
                } else {
                    writeln!(b, "        let w{widx} = wts[wb + {widx}u];").unwrap();
                }
            }
            for p in 0..px {
                writeln!(b, "        a{p}_{q}_{g} = fma(v{dy}_{}, w{widx}, a{p}_{q}_{g});", p + dx).unwrap();
            }
        }
        last = Some((ky * 3 + kx) * cb4 + cb4 - 1);
    }
    writeln!(b, "    }}").unwrap();
}

/// conv2d_train's weight loading: `load_wk_any(wi, lane, wk)` fills the
/// K*K weight pairs of one input channel. With SG the lanes of a subgroup
/// load them between them (lane l the pairs' vec4s l, l + 8, ...) and
/// broadcast each; without, every lane loads them all (`load_wk`).
pub fn conv_train_weights_sg(get: Shape) -> String {
    let n = 2 * get("K") * get("K");
    let mut b = String::new();
    writeln!(b, "fn load_wk_any(wi: u32, lane: u32, wk: ptr<function, Wk>) {{").unwrap();
    if get("SG") == 0 {
        writeln!(b, "    load_wk(wi, wk);").unwrap();
    } else {
        for q in 0..n.div_ceil(8) {
            writeln!(b, "    let q{q} = wp[wi + min({}u + lane, {}u)];", q * 8, n - 1).unwrap();
        }
        for j in 0..n {
            writeln!(b, "    (*wk)[{j}] = subgroupBroadcast(q{}, {}u);", j / 8, j % 8).unwrap();
        }
    }
    writeln!(b, "}}").unwrap();
    b
}
