//! Text generators for kernel bodies that must be fully unrolled. Drivers
//! (lavapipe in particular) keep private arrays indexed in loops in memory; a
//! body written out as straight-line code with one variable per accumulator
//! keeps them in registers.

use std::fmt::Write;

use super::registry::ConstValue;

fn get(consts: &[(&str, ConstValue)], k: &str) -> u32 {
    match consts.iter().find(|(n, _)| *n == k).map(|(_, v)| *v) {
        Some(ConstValue::U32(v)) => v,
        Some(ConstValue::Bool(b)) => b as u32,
        _ => panic!("constant {k} missing"),
    }
}

/// The convolution body: accumulators `a{p}_{g}` for PX pixels x CB4 vec4
/// channel groups, the ci loop kept, ky / kx / pixel / group loops unrolled.
pub fn conv2d_body(consts: &[(&str, ConstValue)]) -> String {
    let (k, s, d, cob) = (get(consts, "K"), get(consts, "S"), get(consts, "D"), get(consts, "COB"));
    let px = 4u32;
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
                    writeln!(b, "                a{p}_{g} = fma(r{}, wts[wb + {}u], a{p}_{g});", p * s + kx * d, kx * cb4 + g).unwrap();
                }
            }
        }
        writeln!(b, "            }}").unwrap();
        writeln!(b, "        }}").unwrap();
    }
    writeln!(b, "    }}").unwrap();
    for p in 0..px {
        for g in 0..cb4 {
            writeln!(b, "    store_out(ox0 + {p}u, oy, {}u, a{p}_{g});", g * 4).unwrap();
        }
    }
    b
}

