//! A plain CPU ray-caster of the same scene: shaders/synth/synth_render.wgsl written
//! again in Rust f32, operation for operation. Used to test the GPU kernel
//! (GPU drivers may fuse multiply-adds, so agreement is to rounding, not bits).

use super::photo::{PhotoAtlas, PhotoCrop};
use super::world::{BOX, CYLINDER, Primitive, RECT, SPHERE, SceneDesc, SynthCamera};

const BIG: f32 = 1e30;
const TMIN: f32 = 1e-3;

type V = [f32; 3];

fn add(a: V, b: V) -> V {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: V, b: V) -> V {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn mul(a: V, k: f32) -> V {
    [a[0] * k, a[1] * k, a[2] * k]
}
fn neg(a: V) -> V {
    [-a[0], -a[1], -a[2]]
}
fn dot3(a: V, b: V) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn lerp1(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}
fn guard(x: f32) -> f32 {
    if x.abs() < 1e-12 { if x < 0.0 { -1e-12 } else { 1e-12 } } else { x }
}

/// `(t, normal)` of the nearest hit with `t > TMIN`; `t = 1e30` when missed.
pub fn intersect(p: &Primitive, o: V, d: V) -> (f32, V) {
    let oc = sub(o, p.centre);
    match p.kind {
        SPHERE => hit_sphere(p, oc, d),
        BOX => hit_box(p, oc, d),
        RECT => hit_rect(p, oc, d),
        CYLINDER => hit_cylinder(p, oc, d),
        _ => MISS,
    }
}

/// What [`intersect`] returns for a miss.
const MISS: (f32, V) = (BIG, [0.0; 3]);

/// Sphere of radius `s[0]`; `oc` is the ray origin relative to the centre.
fn hit_sphere(p: &Primitive, oc: V, d: V) -> (f32, V) {
    let r = p.s[0];
    let aa = dot3(d, d);
    let tc = -dot3(oc, d) / aa;
    let pc = add(oc, mul(d, tc));
    let h2 = r * r - dot3(pc, pc);
    if h2 >= 0.0 {
        let s = (h2 / aa).sqrt();
        let mut t = tc - s;
        if t <= TMIN {
            t = tc + s;
        }
        if t > TMIN {
            let n = add(oc, mul(d, t));
            return (t, [n[0] / r, n[1] / r, n[2] / r]);
        }
    }
    MISS
}

/// Box of half-sizes `s` along `axes` (slab test).
fn hit_box(p: &Primitive, oc: V, d: V) -> (f32, V) {
    let [a0, a1, a2] = p.axes;
    let ol = [dot3(oc, a0), dot3(oc, a1), dot3(oc, a2)];
    let dl = [guard(dot3(d, a0)), guard(dot3(d, a1)), guard(dot3(d, a2))];
    let h = p.s;
    let mut tn = [0f32; 3];
    let mut tf = [0f32; 3];
    for k in 0..3 {
        let t1 = (-h[k] - ol[k]) / dl[k];
        let t2 = (h[k] - ol[k]) / dl[k];
        tn[k] = t1.min(t2);
        tf[k] = t1.max(t2);
    }
    let mut tnear = tn[0];
    let mut axis = 0;
    if tn[1] > tnear {
        tnear = tn[1];
        axis = 1;
    }
    if tn[2] > tnear {
        tnear = tn[2];
        axis = 2;
    }
    let tfar = tf[0].min(tf[1].min(tf[2]));
    if tnear <= tfar && tnear > TMIN {
        let n = p.axes[axis];
        return (tnear, if dl[axis] > 0.0 { neg(n) } else { n });
    }
    MISS
}

/// Rectangle of half-sizes `s[0]`, `s[1]` along `axes[0]`, `axes[1]`, normal `axes[2]`.
fn hit_rect(p: &Primitive, oc: V, d: V) -> (f32, V) {
    let [a0, a1, n] = p.axes;
    let den = dot3(d, n);
    if den.abs() > 1e-12 {
        let t = -dot3(oc, n) / den;
        if t > TMIN {
            let q = add(oc, mul(d, t));
            if dot3(q, a0).abs() <= p.s[0] && dot3(q, a1).abs() <= p.s[1] {
                return (t, n);
            }
        }
    }
    MISS
}

/// Capped cylinder of radius `s[0]` and half-length `s[1]` along `axes[0]`.
fn hit_cylinder(p: &Primitive, oc: V, d: V) -> (f32, V) {
    let mut res = MISS;
    let ax = p.axes[0];
    let r = p.s[0];
    let hl = p.s[1];
    let da = dot3(d, ax);
    let oa = dot3(oc, ax);
    let dp = sub(d, mul(ax, da));
    let op = sub(oc, mul(ax, oa));
    let aa = dot3(dp, dp);
    if aa > 1e-12 {
        let tc = -dot3(op, dp) / aa;
        let pc = add(op, mul(dp, tc));
        let h2 = r * r - dot3(pc, pc);
        if h2 >= 0.0 {
            let t = tc - (h2 / aa).sqrt();
            let along = oa + da * t;
            if t > TMIN && along.abs() <= hl {
                let n = add(op, mul(dp, t));
                res = (t, [n[0] / r, n[1] / r, n[2] / r]);
            }
        }
    }
    if da.abs() > 1e-12 {
        for k in 0..2 {
            let side = if k == 1 { hl } else { -hl };
            let t = (side - oa) / da;
            let q = add(op, mul(dp, t));
            if t > TMIN && t < res.0 && dot3(q, q) <= r * r {
                res = (t, if k == 1 { ax } else { neg(ax) });
            }
        }
    }
    res
}

fn pcg(v: u32) -> u32 {
    let s = v.wrapping_mul(747796405).wrapping_add(2891336453);
    let w = ((s >> ((s >> 28) + 4)) ^ s).wrapping_mul(277803737);
    (w >> 22) ^ w
}

fn lattice(x: i32, y: i32, z: i32, salt: u32) -> f32 {
    let h = pcg(((x as u32).wrapping_mul(73856093)) ^ ((y as u32).wrapping_mul(19349663)) ^ ((z as u32).wrapping_mul(83492791)) ^ salt);
    (h >> 8) as f32 / 16777216.0
}

fn fade(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// Trilinear value noise in [0, 1).
pub fn noise(p: V, salt: u32) -> f32 {
    let fl = [p[0].floor(), p[1].floor(), p[2].floor()];
    let f = sub(p, fl);
    let (ix, iy, iz) = (fl[0] as i32, fl[1] as i32, fl[2] as i32);
    let (u, v, w) = (fade(f[0]), fade(f[1]), fade(f[2]));
    let x00 = lerp1(lattice(ix, iy, iz, salt), lattice(ix + 1, iy, iz, salt), u);
    let x10 = lerp1(lattice(ix, iy + 1, iz, salt), lattice(ix + 1, iy + 1, iz, salt), u);
    let x01 = lerp1(lattice(ix, iy, iz + 1, salt), lattice(ix + 1, iy, iz + 1, salt), u);
    let x11 = lerp1(lattice(ix, iy + 1, iz + 1, salt), lattice(ix + 1, iy + 1, iz + 1, salt), u);
    lerp1(lerp1(x00, x10, v), lerp1(x01, x11, v), w)
}

fn fract1(x: f32) -> f32 {
    x - x.floor()
}

/// Mirrored repeat of `x` into `[0, n − 1]`.
fn mirror(x: f32, n: f32) -> f32 {
    let period = 2.0 * (n - 1.0);
    let mut t = x - (x / period).floor() * period;
    if t > n - 1.0 {
        t = period - t;
    }
    t
}

fn texel(atlas: &PhotoAtlas, off: usize, w: usize, x: usize, y: usize) -> V {
    let v = atlas.pixels[off + y * w + x];
    [v & 255, (v >> 8) & 255, (v >> 16) & 255].map(|c| c as f32 / 255.0)
}

fn lerp3(a: V, b: V, t: f32) -> V {
    add(a, mul(sub(b, a), t))
}

/// Photo colour of `pr` at `q` (relative to its centre) with normal `n` (the shader's `photo`).
pub fn photo(atlas: &PhotoAtlas, pr: &Primitive, c: &PhotoCrop, q: V, n: V) -> V {
    let [a0, a1, a2] = pr.axes;
    let l = [dot3(n, a0).abs(), dot3(n, a1).abs(), dot3(n, a2).abs()];
    let uv = if l[0] >= l[1] && l[0] >= l[2] {
        [dot3(q, a1), dot3(q, a2)]
    } else if l[1] >= l[2] {
        [dot3(q, a0), dot3(q, a2)]
    } else {
        [dot3(q, a0), dot3(q, a1)]
    };
    let (tw, th) = (c.tile.width as f32, c.tile.height as f32);
    let x = mirror(c.origin[0] + uv[0] * c.scale, tw);
    let y = mirror(c.origin[1] + uv[1] * c.scale, th);
    let (off, w, h) = (c.tile.offset, c.tile.width, c.tile.height);
    let x0 = (x.floor() as usize).min(w - 1);
    let y0 = (y.floor() as usize).min(h - 1);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let top = lerp3(texel(atlas, off, w, x0, y0), texel(atlas, off, w, x1, y0), fx);
    let bottom = lerp3(texel(atlas, off, w, x0, y1), texel(atlas, off, w, x1, y1), fx);
    lerp3(top, bottom, fy)
}

/// Albedo of primitive `i` at world point `p` with normal `n`; `atlas` holds the photos of its crop.
pub fn albedo(i: u32, pr: &Primitive, p: V, n: V, atlas: Option<&PhotoAtlas>) -> V {
    let q = sub(p, pr.centre);
    let sc = pr.scale;
    let salt = pcg(i + 17);
    let n1 = noise(mul(q, sc), salt);
    let n2 = noise(mul(q, sc * 2.7), salt ^ 0x51);
    let n3 = noise(mul(q, sc * 7.3), salt ^ 0xa2);
    let n4 = noise(mul(q, sc * 17.9), salt ^ 0xf3);
    let fbm = 0.45 * n1 + 0.3 * n2 + 0.17 * n3 + 0.08 * n4;
    let mut t = fbm;
    let mut shade = 0.8 + 0.4 * n3;
    match pr.pattern {
        1 => {
            let s = dot3(q, pr.axes[1]) * (sc * 2.0) + 0.8 * n1;
            t = if fract1(s) < 0.5 { 0.85 } else { 0.15 };
            shade = 0.7 + 0.6 * fbm;
        }
        2 => {
            let g = mul(q, sc * 1.5);
            let parity = ((g[0].floor() as i32)
                .wrapping_add(g[1].floor() as i32)
                .wrapping_add(g[2].floor() as i32))
                & 1;
            t = if parity == 1 { 0.9 } else { 0.1 };
            shade = 0.65 + 0.7 * fbm;
        }
        3 => {
            t = ((fbm - 0.42) * 6.0).clamp(0.0, 1.0);
            shade = 0.75 + 0.5 * n4;
        }
        _ => {}
    }
    let procedural = lerp3(pr.colour_a, pr.colour_b, t);
    let procedural = mul(procedural, shade);
    match (pr.photo, atlas) {
        (Some(c), Some(atlas)) if c.mix > 0.0 => lerp3(procedural, photo(atlas, pr, &c, q, n), c.mix),
        _ => procedural,
    }
}

fn to_u8(x: f32) -> u8 {
    (x.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// One pixel: `(rgb, primitive id + 1 or 0, depth or 0)`.
pub fn shade_pixel(desc: &SceneDesc, cam: &SynthCamera, x: usize, y: usize) -> ([u8; 3], u8, f32) {
    let dx = (x as f32 - cam.cx) / cam.focal;
    let dy = (y as f32 - cam.cy) / cam.focal;
    let r = &cam.rot;
    let d = [0, 1, 2].map(|k| r[0][k] * dx + r[1][k] * dy + r[2][k]);
    let o = cam.centre;
    let mut best = (BIG, [0f32; 3]);
    let mut hit = 0u32;
    for (i, p) in desc.primitives.iter().enumerate() {
        let h = intersect(p, o, d);
        if h.0 < best.0 {
            best = h;
            hit = i as u32 + 1;
        }
    }
    if hit == 0 {
        return ([0; 3], 0, 0.0);
    }
    let t = best.0;
    let p = add(o, mul(d, t));
    let mut n = best.1;
    if dot3(n, d) > 0.0 {
        n = neg(n);
    }
    let l = [cam.light[0], cam.light[1], cam.light[2]];
    let mut lambert = dot3(n, l).max(0.0);
    if lambert > 0.0 {
        let so = add(p, mul(n, 2e-3));
        if desc.primitives.iter().any(|q| intersect(q, so, l).0 < BIG) {
            lambert = 0.0;
        }
    }
    let a = albedo(hit - 1, &desc.primitives[hit as usize - 1], p, n, desc.photos.as_deref());
    let k = cam.tint[3] + cam.light[3] * lambert;
    let c = [0, 1, 2].map(|i| to_u8(a[i] * cam.tint[i] * k));
    (c, hit as u8, t)
}

/// A whole view on the CPU: `(rgb HWC, primitive ids, depth)`.
pub fn render_view_cpu(desc: &SceneDesc, cam: &SynthCamera, width: usize, height: usize) -> (Vec<u8>, Vec<u8>, Vec<f32>) {
    let n = width * height;
    let (mut rgb, mut ids, mut depth) = (vec![0u8; n * 3], vec![0u8; n], vec![0f32; n]);
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            let (c, id, t) = shade_pixel(desc, cam, x, y);
            rgb[i * 3..i * 3 + 3].copy_from_slice(&c);
            ids[i] = id;
            depth[i] = t;
        }
    }
    (rgb, ids, depth)
}
