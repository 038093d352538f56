// Ray-casts one view of a procedural scene (src/synth). One invocation per pixel.
// Constants: W, H (image size), NPRIM (number of primitives).
//
// Primitive i occupies 8 vec4 in `prims` (layout in src/synth/world.rs):
//   [0] centre.xyz, kind (0 sphere, 1 box, 2 rectangle, 3 cylinder)
//   [1] axis0.xyz, s0     [2] axis1.xyz, s1     [3] axis2.xyz, s2
//   [4] colour A.rgb, pattern    [5] colour B.rgb, pattern scale
//   [6] photo tile offset, width, height (pixels of `atlas`), photo mix (0 = procedural only)
//   [7] crop origin x, y (photo pixels), scale (photo pixels per metre), unused
// `atlas` holds the photos, one word per pixel: r | g << 8 | b << 16 (src/synth/photo.rs).
// Output: out[p] = r | g << 8 | b << 16 | (primitive + 1) << 24 (0 = nothing hit),
//         out[W*H + p] = bits of the depth along the camera z axis (0.0 where nothing is hit).
// The CPU twin in src/synth/cpu.rs follows this file operation for operation.

struct View {
    r0: vec4<f32>,      // row 0 of the world-to-camera rotation, .w = focal length
    r1: vec4<f32>,      // row 1, .w = cx
    r2: vec4<f32>,      // row 2, .w = cy
    centre: vec4<f32>,  // camera centre in world coordinates
    light: vec4<f32>,   // unit direction towards the light, .w = diffuse intensity
    tint: vec4<f32>,    // light colour, .w = ambient level
}

//#bindings uniform view: View; read prims: array<vec4<f32>>, atlas: array<u32>; read_write out: array<u32>

const BIG: f32 = 1e30;
const TMIN: f32 = 1e-3;

fn lerp1(a: f32, b: f32, t: f32) -> f32 {
    return a + (b - a) * t;
}

fn lerp3(a: vec3<f32>, b: vec3<f32>, t: f32) -> vec3<f32> {
    return a + (b - a) * t;
}

fn dot3(a: vec3<f32>, b: vec3<f32>) -> f32 {
    return a.x * b.x + a.y * b.y + a.z * b.z;
}

fn guard(x: f32) -> f32 {
    if (abs(x) < 1e-12) {
        return select(1e-12, -1e-12, x < 0.0);
    }
    return x;
}

// (t, normal) of the nearest intersection with t > TMIN, t = BIG when missed.
fn intersect(i: u32, o: vec3<f32>, d: vec3<f32>) -> vec4<f32> {
    let b = i * 8u;
    let p0 = prims[b];
    let a0 = prims[b + 1u];
    let a1 = prims[b + 2u];
    let a2 = prims[b + 3u];
    let c = p0.xyz;
    let kind = u32(p0.w);
    let oc = o - c;
    var res = vec4<f32>(BIG, 0.0, 0.0, 0.0);
    if (kind == 0u) {
        // closest approach first, then the half chord: no cancellation between large terms
        let r = a0.w;
        let aa = dot3(d, d);
        let tc = -dot3(oc, d) / aa;
        let pc = oc + d * tc;
        let h2 = r * r - dot3(pc, pc);
        if (h2 >= 0.0) {
            let s = sqrt(h2 / aa);
            var t = tc - s;
            if (t <= TMIN) {
                t = tc + s;
            }
            if (t > TMIN) {
                let n = (oc + d * t) / r;
                res = vec4<f32>(t, n);
            }
        }
    } else if (kind == 1u) {
        let ol = vec3<f32>(dot3(oc, a0.xyz), dot3(oc, a1.xyz), dot3(oc, a2.xyz));
        let dl = vec3<f32>(guard(dot3(d, a0.xyz)), guard(dot3(d, a1.xyz)), guard(dot3(d, a2.xyz)));
        let h = vec3<f32>(a0.w, a1.w, a2.w);
        let t1 = (-h - ol) / dl;
        let t2 = (h - ol) / dl;
        let tn = min(t1, t2);
        let tf = max(t1, t2);
        var tnear = tn.x;
        var axis = 0u;
        if (tn.y > tnear) {
            tnear = tn.y;
            axis = 1u;
        }
        if (tn.z > tnear) {
            tnear = tn.z;
            axis = 2u;
        }
        let tfar = min(tf.x, min(tf.y, tf.z));
        if (tnear <= tfar && tnear > TMIN) {
            var n = a0.xyz;
            var dc = dl.x;
            if (axis == 1u) {
                n = a1.xyz;
                dc = dl.y;
            } else if (axis == 2u) {
                n = a2.xyz;
                dc = dl.z;
            }
            n = select(n, -n, dc > 0.0);
            res = vec4<f32>(tnear, n);
        }
    } else if (kind == 2u) {
        let n = a2.xyz;
        let den = dot3(d, n);
        if (abs(den) > 1e-12) {
            let t = -dot3(oc, n) / den;
            if (t > TMIN) {
                let q = oc + d * t;
                if (abs(dot3(q, a0.xyz)) <= a0.w && abs(dot3(q, a1.xyz)) <= a1.w) {
                    res = vec4<f32>(t, n);
                }
            }
        }
    } else {
        let ax = a0.xyz;
        let r = a0.w;
        let hl = a1.w;
        let da = dot3(d, ax);
        let oa = dot3(oc, ax);
        let dp = d - ax * da;
        let op = oc - ax * oa;
        let aa = dot3(dp, dp);
        if (aa > 1e-12) {
            let tc = -dot3(op, dp) / aa;
            let pc = op + dp * tc;
            let h2 = r * r - dot3(pc, pc);
            if (h2 >= 0.0) {
                let t = tc - sqrt(h2 / aa);
                let along = oa + da * t;
                if (t > TMIN && abs(along) <= hl) {
                    res = vec4<f32>(t, (op + dp * t) / r);
                }
            }
        }
        if (abs(da) > 1e-12) {
            for (var k = 0u; k < 2u; k++) {
                let side = select(-hl, hl, k == 1u);
                let t = (side - oa) / da;
                let q = op + dp * t;
                if (t > TMIN && t < res.x && dot3(q, q) <= r * r) {
                    res = vec4<f32>(t, select(-ax, ax, k == 1u));
                }
            }
        }
    }
    return res;
}

fn pcg(v: u32) -> u32 {
    let s = v * 747796405u + 2891336453u;
    let w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

fn lattice(x: i32, y: i32, z: i32, salt: u32) -> f32 {
    let h = pcg((bitcast<u32>(x) * 73856093u) ^ (bitcast<u32>(y) * 19349663u) ^ (bitcast<u32>(z) * 83492791u) ^ salt);
    return f32(h >> 8u) / 16777216.0;
}

fn fade(t: f32) -> f32 {
    return t * t * (3.0 - 2.0 * t);
}

// Trilinear value noise in [0, 1).
fn noise(p: vec3<f32>, salt: u32) -> f32 {
    let fl = floor(p);
    let f = p - fl;
    let ix = i32(fl.x);
    let iy = i32(fl.y);
    let iz = i32(fl.z);
    let u = fade(f.x);
    let v = fade(f.y);
    let w = fade(f.z);
    let x00 = lerp1(lattice(ix, iy, iz, salt), lattice(ix + 1, iy, iz, salt), u);
    let x10 = lerp1(lattice(ix, iy + 1, iz, salt), lattice(ix + 1, iy + 1, iz, salt), u);
    let x01 = lerp1(lattice(ix, iy, iz + 1, salt), lattice(ix + 1, iy, iz + 1, salt), u);
    let x11 = lerp1(lattice(ix, iy + 1, iz + 1, salt), lattice(ix + 1, iy + 1, iz + 1, salt), u);
    return lerp1(lerp1(x00, x10, v), lerp1(x01, x11, v), w);
}

fn fract1(x: f32) -> f32 {
    return x - floor(x);
}

// Mirrored repeat of x into [0, n - 1].
fn mirror(x: f32, n: f32) -> f32 {
    let period = 2.0 * (n - 1.0);
    var t = x - floor(x / period) * period;
    if (t > n - 1.0) {
        t = period - t;
    }
    return t;
}

fn texel(off: u32, w: u32, x: u32, y: u32) -> vec3<f32> {
    let v = atlas[off + y * w + x];
    return vec3<f32>(f32(v & 255u), f32((v >> 8u) & 255u), f32((v >> 16u) & 255u)) / 255.0;
}

// Photo colour of primitive i at q (relative to its centre) with normal n: surface coordinates along the
// two local axes closest to the surface plane, through the primitive's crop, bilinear.
fn photo(i: u32, q: vec3<f32>, n: vec3<f32>) -> vec3<f32> {
    let b = i * 8u;
    let a0 = prims[b + 1u].xyz;
    let a1 = prims[b + 2u].xyz;
    let a2 = prims[b + 3u].xyz;
    let tile = prims[b + 6u];
    let crop = prims[b + 7u];
    let l = vec3<f32>(abs(dot3(n, a0)), abs(dot3(n, a1)), abs(dot3(n, a2)));
    var uv = vec2<f32>(dot3(q, a0), dot3(q, a1));
    if (l.x >= l.y && l.x >= l.z) {
        uv = vec2<f32>(dot3(q, a1), dot3(q, a2));
    } else if (l.y >= l.z) {
        uv = vec2<f32>(dot3(q, a0), dot3(q, a2));
    }
    let x = mirror(crop.x + uv.x * crop.z, tile.y);
    let y = mirror(crop.y + uv.y * crop.z, tile.z);
    let off = u32(tile.x);
    let w = u32(tile.y);
    let x0 = min(u32(floor(x)), w - 1u);
    let y0 = min(u32(floor(y)), u32(tile.z) - 1u);
    let x1 = min(x0 + 1u, w - 1u);
    let y1 = min(y0 + 1u, u32(tile.z) - 1u);
    let fx = x - f32(x0);
    let fy = y - f32(y0);
    let top = lerp3(texel(off, w, x0, y0), texel(off, w, x1, y0), fx);
    let bottom = lerp3(texel(off, w, x0, y1), texel(off, w, x1, y1), fx);
    return lerp3(top, bottom, fy);
}

// Albedo of primitive i at the world point p with normal n (solid or surface-mapped texture, so views agree).
fn albedo(i: u32, p: vec3<f32>, n: vec3<f32>) -> vec3<f32> {
    let b = i * 8u;
    let q = p - prims[b].xyz;
    let ca = prims[b + 4u];
    let cb = prims[b + 5u];
    let pattern = u32(ca.w);
    let sc = cb.w;
    let salt = pcg(i + 17u);
    let n1 = noise(q * sc, salt);
    let n2 = noise(q * (sc * 2.7), salt ^ 0x51u);
    let n3 = noise(q * (sc * 7.3), salt ^ 0xa2u);
    let n4 = noise(q * (sc * 17.9), salt ^ 0xf3u);
    let fbm = 0.45 * n1 + 0.3 * n2 + 0.17 * n3 + 0.08 * n4;
    var t = fbm;
    var shade = 0.8 + 0.4 * n3;
    if (pattern == 1u) {
        let s = dot3(q, prims[b + 2u].xyz) * (sc * 2.0) + 0.8 * n1;
        t = select(0.15, 0.85, fract1(s) < 0.5);
        shade = 0.7 + 0.6 * fbm;
    } else if (pattern == 2u) {
        let g = q * (sc * 1.5);
        let parity = (i32(floor(g.x)) + i32(floor(g.y)) + i32(floor(g.z))) & 1;
        t = select(0.1, 0.9, parity == 1);
        shade = 0.65 + 0.7 * fbm;
    } else if (pattern == 3u) {
        t = clamp((fbm - 0.42) * 6.0, 0.0, 1.0);
        shade = 0.75 + 0.5 * n4;
    }
    let procedural = lerp3(ca.xyz, cb.xyz, t) * shade;
    let pmix = prims[b + 6u].w;
    if (pmix > 0.0) {
        return lerp3(procedural, photo(i, q, n), pmix);
    }
    return procedural;
}

fn to_u8(x: f32) -> u32 {
    return u32(clamp(x, 0.0, 1.0) * 255.0 + 0.5);
}

//#entry
    // no early return past the last pixel (see clamped_id in common.wgsl);
    // the surplus invocations redo the last pixel and store nothing
    let live = linear_id(gid, nwg) < W * H;
    let id = clamped_id(gid, nwg, W * H);
    let px = f32(id % W);
    let py = f32(id / W);
    let dx = (px - view.r1.w) / view.r0.w;
    let dy = (py - view.r2.w) / view.r0.w;
    // world direction R^T (dx, dy, 1): its camera z component is 1, so t is the depth
    let d = view.r0.xyz * dx + view.r1.xyz * dy + view.r2.xyz;
    let o = view.centre.xyz;
    var best = vec4<f32>(BIG, 0.0, 0.0, 0.0);
    var hit = 0u;
    for (var i = 0u; i < NPRIM; i++) {
        let h = intersect(i, o, d);
        if (h.x < best.x) {
            best = h;
            hit = i + 1u;
        }
    }
    if (hit == 0u) {
        if (live) {
            out[id] = 0u;
            out[W * H + id] = 0u;
        }
        return;
    }
    let t = best.x;
    let p = o + d * t;
    var n = best.yzw;
    n = select(n, -n, dot3(n, d) > 0.0);
    let l = view.light.xyz;
    var lambert = max(dot3(n, l), 0.0);
    if (lambert > 0.0) {
        let so = p + n * 2e-3;
        for (var i = 0u; i < NPRIM; i++) {
            if (intersect(i, so, l).x < BIG) {
                lambert = 0.0;
                break;
            }
        }
    }
    let c = albedo(hit - 1u, p, n) * view.tint.xyz * (view.tint.w + view.light.w * lambert);
    if (live) {
        out[id] = to_u8(c.x) | (to_u8(c.y) << 8u) | (to_u8(c.z) << 16u) | (hit << 24u);
        out[W * H + id] = bitcast<u32>(t);
    }
}
