//! The procedural scene: primitives generated from a seed, and the cameras.
//!
//! World frame: x right, y **down**, z away from the cameras (the OpenCV camera
//! frame of a camera at the origin looking along +z). The scene is centred near
//! the origin: a textured background wall at z = 3, a floor at y = 1.2, and
//! boxes, spheres, slanted rectangles, thin poles and near occluders in between.
//! Cameras sit on an arc of radius 6.5 around the scene centre, at z < 0.
//!
//! Scene generation uses only a 64-bit integer PRNG and f64 arithmetic rounded
//! once to f32, so one seed gives the same primitives bit for bit.

use std::sync::Arc;

use super::photo::{PhotoAtlas, PhotoCrop, PhotoOptions};
pub use super::prng::Prng;

/// Primitive kinds (the shader's `kind`).
pub const SPHERE: u32 = 0;
pub const BOX: u32 = 1;
pub const RECT: u32 = 2;
pub const CYLINDER: u32 = 3;

/// Texture patterns (the shader's `pattern`).
pub const PAT_NOISE: u32 = 0;
pub const PAT_STRIPES: u32 = 1;
pub const PAT_CHECKER: u32 = 2;
pub const PAT_BLOBS: u32 = 3;

/// Vec4s per primitive in the GPU buffer.
pub const PRIM_VEC4S: usize = 8;
/// Primitive ids are stored in 8 bits (0 = nothing).
pub const MAX_PRIMS: usize = 255;

/// One analytic primitive.
///
/// * sphere: `s[0]` = radius.
/// * box: `axes` = orthonormal local frame, `s` = half extents along them.
/// * rectangle: centre plus `axes[0]·a + axes[1]·b` with `|a| ≤ s[0]`, `|b| ≤ s[1]`; `axes[2]` = normal.
/// * cylinder: `axes[0]` = axis, `s[0]` = radius, `s[1]` = half length (capped); `axes[1..]` complete the frame.
///
/// `axes[1]` also orients the stripe pattern.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Primitive {
    pub kind: u32,
    pub centre: [f32; 3],
    pub axes: [[f32; 3]; 3],
    pub s: [f32; 3],
    pub colour_a: [f32; 3],
    pub colour_b: [f32; 3],
    pub pattern: u32,
    /// Base spatial frequency of the texture, cycles per metre.
    pub scale: f32,
    /// Photo texture (see [`super::photo`]); `None` = procedural only.
    pub photo: Option<PhotoCrop>,
}

impl Primitive {
    /// The 8 vec4 of the shader's layout.
    pub fn pack(&self) -> [[f32; 4]; PRIM_VEC4S] {
        let a = &self.axes;
        // tile offsets and sizes are below 2^24, exact in f32
        let (tile, crop) = match self.photo {
            Some(c) => (
                [c.tile.offset as f32, c.tile.width as f32, c.tile.height as f32, c.mix],
                [c.origin[0], c.origin[1], c.scale, 0.0],
            ),
            None => ([0.0; 4], [0.0; 4]),
        };
        [
            [self.centre[0], self.centre[1], self.centre[2], self.kind as f32],
            [a[0][0], a[0][1], a[0][2], self.s[0]],
            [a[1][0], a[1][1], a[1][2], self.s[1]],
            [a[2][0], a[2][1], a[2][2], self.s[2]],
            [self.colour_a[0], self.colour_a[1], self.colour_a[2], self.pattern as f32],
            [self.colour_b[0], self.colour_b[1], self.colour_b[2], self.scale],
            tile,
            crop,
        ]
    }
}

/// A pinhole camera of the synthetic rig plus the lighting of its view.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SynthCamera {
    /// World-to-camera rotation, row-major (rows = camera x, y, z axes in world coordinates).
    pub rot: [[f32; 3]; 3],
    /// Camera centre in world coordinates.
    pub centre: [f32; 3],
    /// Focal length in pixels (fx = fy).
    pub focal: f32,
    pub cx: f32,
    pub cy: f32,
    /// Unit direction towards the (directional) light, and the diffuse intensity.
    pub light: [f32; 4],
    /// Light colour and (in `.3`) the ambient level.
    pub tint: [f32; 4],
}

impl SynthCamera {
    /// Translation of the world-to-camera transform, `t = −R·c`, in f64.
    pub fn translation(&self) -> [f64; 3] {
        let mut t = [0f64; 3];
        for (r, tr) in t.iter_mut().enumerate() {
            *tr = -(0..3).map(|k| self.rot[r][k] as f64 * self.centre[k] as f64).sum::<f64>();
        }
        t
    }
    /// The view uniform of the shader (6 vec4).
    pub fn uniform(&self) -> [[f32; 4]; 6] {
        let r = &self.rot;
        let c = &self.centre;
        [
            [r[0][0], r[0][1], r[0][2], self.focal],
            [r[1][0], r[1][1], r[1][2], self.cx],
            [r[2][0], r[2][1], r[2][2], self.cy],
            [c[0], c[1], c[2], 0.0],
            self.light,
            self.tint,
        ]
    }
}

/// Everything the renderer needs for one scene.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneDesc {
    pub primitives: Vec<Primitive>,
    /// The point the cameras look at (used for view selection).
    pub centre: [f32; 3],
    /// The photos the primitives' crops refer to ([`assign_crops`]).
    pub photos: Option<Arc<PhotoAtlas>>,
}

impl SceneDesc {
    /// The storage-buffer contents: 8 vec4 per primitive.
    pub fn packed(&self) -> Vec<f32> {
        self.primitives.iter().flat_map(|p| p.pack()).flatten().collect()
    }
}

type V3 = [f64; 3];

fn norm(v: V3) -> V3 {
    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / l, v[1] / l, v[2] / l]
}

fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn f32v(v: V3) -> [f32; 3] {
    [v[0] as f32, v[1] as f32, v[2] as f32]
}

/// Frame from yaw (about y), pitch (about x) and roll (about z), rows = local axes.
fn frame(yaw: f64, pitch: f64, roll: f64) -> [V3; 3] {
    let (sy, cy) = yaw.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sr, cr) = roll.sin_cos();
    // R = Ry(yaw) · Rx(pitch) · Rz(roll); local axes are its columns
    let ry = [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]];
    let rx = [[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]];
    let rz = [[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]];
    let mul = |a: [[f64; 3]; 3], b: [[f64; 3]; 3]| {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        m
    };
    let m = mul(mul(ry, rx), rz);
    [
        [m[0][0], m[1][0], m[2][0]],
        [m[0][1], m[1][1], m[2][1]],
        [m[0][2], m[1][2], m[2][2]],
    ]
}

/// An orthonormal frame whose first axis is `a`.
fn frame_from_axis(a: V3) -> [V3; 3] {
    let a = norm(a);
    let helper = if a[1].abs() < 0.9 { [0.0, 1.0, 0.0] } else { [1.0, 0.0, 0.0] };
    let b = norm(cross(a, helper));
    let c = cross(a, b);
    [a, b, c]
}

fn colour(rng: &mut Prng) -> [f32; 3] {
    // a random hue, moderately saturated, never black or white
    let h = rng.unit() * 6.0;
    let sat = rng.range(0.35, 0.85);
    let val = rng.range(0.45, 0.95);
    let f = h - h.floor();
    let (p, q, t) = (val * (1.0 - sat), val * (1.0 - sat * f), val * (1.0 - sat * (1.0 - f)));
    let rgb = match h as u32 {
        0 => [val, t, p],
        1 => [q, val, p],
        2 => [p, val, t],
        3 => [p, q, val],
        4 => [t, p, val],
        _ => [val, p, q],
    };
    f32v(rgb)
}

fn darker(c: [f32; 3], rng: &mut Prng) -> [f32; 3] {
    let k = rng.range(0.25, 0.6) as f32;
    [c[0] * k, c[1] * k, c[2] * k]
}

fn textured(rng: &mut Prng, kind: u32, centre: V3, axes: [V3; 3], s: V3, pattern: Option<u32>, scale: (f64, f64)) -> Primitive {
    let colour_a = colour(rng);
    let colour_b = if rng.unit() < 0.5 { darker(colour_a, rng) } else { colour(rng) };
    let pattern = pattern.unwrap_or_else(|| rng.int(0, 3));
    Primitive {
        kind,
        centre: f32v(centre),
        axes: [f32v(axes[0]), f32v(axes[1]), f32v(axes[2])],
        s: f32v(s),
        colour_a,
        colour_b,
        pattern,
        scale: rng.range(scale.0, scale.1) as f32,
        photo: None,
    }
}

/// Floor height (y is down) and wall depth of every scene.
pub const FLOOR_Y: f64 = 1.2;
pub const WALL_Z: f64 = 3.0;

/// The primitives of scene `seed`.
pub fn generate(seed: u64) -> SceneDesc {
    let mut rng = Prng::new(seed);
    let mut prims = Vec::new();
    add_backdrop(&mut rng, &mut prims);
    add_boxes(&mut rng, &mut prims);
    add_spheres(&mut rng, &mut prims);
    add_slanted_rects(&mut rng, &mut prims);
    add_poles(&mut rng, &mut prims);
    add_near_occluders(&mut rng, &mut prims);
    assert!(prims.len() <= MAX_PRIMS);
    SceneDesc {
        primitives: prims,
        centre: [0.0, -0.2, 0.5],
        photos: None,
    }
}

/// The background wall (finite: views can see past its top corners) and the floor.
fn add_backdrop(rng: &mut Prng, prims: &mut Vec<Primitive>) {
    prims.push(textured(
        rng,
        RECT,
        [0.0, -0.9, WALL_Z],
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]],
        [6.0, 2.1, 0.0],
        Some(PAT_NOISE),
        (1.2, 2.0),
    ));
    prims.push(textured(
        rng,
        RECT,
        [0.0, FLOOR_Y, 0.0],
        [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]],
        [6.0, WALL_Z, 0.0],
        Some(PAT_CHECKER),
        (1.0, 1.6),
    ));
}

/// Boxes: resting on the floor or floating, yawed, some tilted.
fn add_boxes(rng: &mut Prng, prims: &mut Vec<Primitive>) {
    for _ in 0..rng.int(4, 6) {
        let s = [rng.range(0.2, 0.6), rng.range(0.15, 0.6), rng.range(0.2, 0.5)];
        let tilt = if rng.unit() < 0.3 { rng.range(-0.5, 0.5) } else { 0.0 };
        let ax = frame(rng.range(-1.2, 1.2), tilt, 0.0);
        let floating = rng.unit() < 0.35;
        let y = if floating {
            rng.range(-1.6, 0.2)
        } else {
            FLOOR_Y - s[1] * if tilt == 0.0 { 1.0 } else { 0.8 }
        };
        let c = [rng.range(-2.2, 2.2), y, rng.range(-1.0, 2.2)];
        prims.push(textured(rng, BOX, c, ax, s, None, (2.0, 5.0)));
    }
}

/// Spheres, on the floor or floating.
fn add_spheres(rng: &mut Prng, prims: &mut Vec<Primitive>) {
    let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _ in 0..rng.int(3, 5) {
        let r = rng.range(0.18, 0.55);
        let y = if rng.unit() < 0.5 { FLOOR_Y - r } else { rng.range(-1.8, 0.6) };
        let c = [rng.range(-2.2, 2.2), y, rng.range(-1.2, 2.3)];
        prims.push(textured(rng, SPHERE, c, id, [r, 0.0, 0.0], None, (2.0, 6.0)));
    }
}

/// Slanted rectangles (strongly inclined to the viewing direction).
fn add_slanted_rects(rng: &mut Prng, prims: &mut Vec<Primitive>) {
    for _ in 0..rng.int(2, 3) {
        let ax = frame(rng.range(-1.1, 1.1), rng.range(-0.9, 0.9), rng.range(-0.6, 0.6));
        let c = [rng.range(-2.0, 2.0), rng.range(-1.5, 0.5), rng.range(-0.5, 2.3)];
        let s = [rng.range(0.3, 0.8), rng.range(0.25, 0.6), 0.0];
        prims.push(textured(rng, RECT, c, ax, s, None, (2.0, 5.0)));
    }
}

/// Thin poles: floor to ceiling-ish, a few tilted.
fn add_poles(rng: &mut Prng, prims: &mut Vec<Primitive>) {
    for _ in 0..rng.int(3, 6) {
        let axis = norm([rng.range(-0.15, 0.15), -1.0, rng.range(-0.15, 0.15)]);
        let top_y = -2.8;
        let half = (FLOOR_Y - top_y) * 0.5 / axis[1].abs();
        let c = [rng.range(-2.4, 2.4), (FLOOR_Y + top_y) * 0.5, rng.range(-1.5, 2.5)];
        let fr = frame_from_axis(axis);
        let r = rng.range(0.025, 0.07);
        prims.push(textured(rng, CYLINDER, c, fr, [r, half, 0.0], Some(PAT_STRIPES), (3.0, 7.0)));
    }
}

/// Near occluders: thin horizontal bars and a small panel close to the cameras.
fn add_near_occluders(rng: &mut Prng, prims: &mut Vec<Primitive>) {
    for _ in 0..rng.int(1, 2) {
        let axis = norm([1.0, rng.range(-0.25, 0.25), rng.range(-0.2, 0.2)]);
        let c = [rng.range(-0.8, 0.8), rng.range(-1.2, 0.4), rng.range(-2.6, -1.8)];
        let fr = frame_from_axis(axis);
        let s = [rng.range(0.03, 0.06), rng.range(0.8, 1.6), 0.0];
        prims.push(textured(rng, CYLINDER, c, fr, s, Some(PAT_STRIPES), (4.0, 8.0)));
    }
    let ax = frame(rng.range(-0.4, 0.4), rng.range(-0.3, 0.3), rng.range(-0.3, 0.3));
    let c = [rng.range(-1.6, 1.6), rng.range(-1.0, 0.3), rng.range(-2.4, -1.6)];
    let s = [rng.range(0.15, 0.3), rng.range(0.15, 0.35), 0.0];
    prims.push(textured(rng, RECT, c, ax, s, None, (3.0, 6.0)));
}

/// Cameras on a horizontal arc of radius 6.5 around the scene centre, neighbours
/// `step` apart (at most 8°, the whole arc at most 48°), alternating slightly in
/// height, all looking at the centre. fx = fy so that the horizontal field of
/// view is 52°; principal point at the image centre ((W−1)/2, (H−1)/2).
pub fn cameras(desc: &SceneDesc, views: usize, width: usize, height: usize, lighting_changes: bool, seed: u64) -> Vec<SynthCamera> {
    let c = desc.centre.map(|v| v as f64);
    let step = if views > 1 { (48.0f64 / (views - 1) as f64).min(8.0) } else { 0.0 };
    let focal = (width as f64 * 0.5) / 26f64.to_radians().tan();
    let mut light_rng = Prng::new(seed ^ 0x11_9417);
    let base_light = norm([-0.45, -0.8, -0.55]);
    (0..views)
        .map(|i| {
            let phi = ((i as f64) - (views - 1) as f64 * 0.5) * step;
            let phi = phi.to_radians();
            let lift = if i % 2 == 0 { -0.25 } else { 0.15 };
            let pos = [c[0] + 6.5 * phi.sin(), c[1] - 0.9 + lift, c[2] - 6.5 * phi.cos()];
            let f = norm([c[0] - pos[0], c[1] - pos[1], c[2] - pos[2]]);
            let r = norm(cross([0.0, 1.0, 0.0], f));
            let d = cross(f, r);
            let (light, tint) = if lighting_changes {
                let r: Vec<f64> = (0..9).map(|_| light_rng.unit()).collect();
                let l = norm([
                    base_light[0] + 0.7 * r[0] - 0.35,
                    base_light[1] + 0.4 * r[1] - 0.2,
                    base_light[2] + 0.6 * r[2] - 0.3,
                ]);
                let k = 0.75 + 0.45 * r[3];
                let tint = [k * (0.9 + 0.2 * r[4]), k * (0.9 + 0.2 * r[5]), k * (0.9 + 0.2 * r[6])];
                (
                    [l[0], l[1], l[2], 0.55 + 0.25 * r[7]],
                    [tint[0], tint[1], tint[2], 0.25 + 0.2 * r[8]],
                )
            } else {
                ([base_light[0], base_light[1], base_light[2], 0.7], [1.0, 1.0, 1.0, 0.35])
            };
            SynthCamera {
                rot: [f32v(r), f32v(d), f32v(f)],
                centre: f32v(pos),
                focal: focal as f32,
                cx: ((width as f64 - 1.0) * 0.5) as f32,
                cy: ((height as f64 - 1.0) * 0.5) as f32,
                light: [light[0] as f32, light[1] as f32, light[2] as f32, light[3] as f32],
                tint: [tint[0] as f32, tint[1] as f32, tint[2] as f32, tint[3] as f32],
            }
        })
        .collect()
}

/// Radius of a sphere enclosing the primitive.
fn bound_radius(p: &Primitive) -> f32 {
    let s = p.s;
    match p.kind {
        SPHERE => s[0],
        BOX => (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt(),
        RECT => (s[0] * s[0] + s[1] * s[1]).sqrt(),
        CYLINDER => (s[0] * s[0] + s[1] * s[1]).sqrt(),
        _ => 0.0,
    }
}

/// Earlier primitives that overlap `i` in depth: bounds overlap in x, y (the cameras look along +z),
/// centres at least 5 cm apart in z.
fn depth_overlaps(prims: &[Primitive], i: usize) -> Vec<usize> {
    let a = &prims[i];
    (0..i)
        .filter(|&j| {
            let b = &prims[j];
            let (dx, dy, dz) = (a.centre[0] - b.centre[0], a.centre[1] - b.centre[1], a.centre[2] - b.centre[2]);
            (dx * dx + dy * dy).sqrt() < bound_radius(a) + bound_radius(b) && dz.abs() > 0.05
        })
        .collect()
}

/// Gives every primitive of `desc` a photo crop, drawn from its own stream of `seed`
/// (the geometry is that of [`super::world::generate`] either way).
pub fn assign_crops(desc: &mut SceneDesc, atlas: &PhotoAtlas, opts: &PhotoOptions, seed: u64) {
    let mut rng = Prng::new(seed ^ 0x9407_0c0f_fee5);
    for i in 0..desc.primitives.len() {
        let share = rng.unit() < opts.shared_crop as f64;
        let candidates = depth_overlaps(&desc.primitives, i);
        let crop = if share && !candidates.is_empty() {
            let j = candidates[rng.int(0, candidates.len() as u32 - 1) as usize];
            let mut c = desc.primitives[j].photo.expect("earlier primitives have crops");
            // shift the origin by the centres' offset across the image plane, so that a surface facing
            // the cameras continues the crop of the one it overlaps where they meet
            let (a, b) = (desc.primitives[i].centre, desc.primitives[j].centre);
            c.origin = [c.origin[0] + c.scale * (a[0] - b[0]), c.origin[1] + c.scale * (a[1] - b[1])];
            c
        } else {
            let tile = atlas.tiles[rng.int(0, atlas.tiles.len() as u32 - 1) as usize];
            PhotoCrop {
                tile,
                origin: [rng.range(0.0, tile.width as f64) as f32, rng.range(0.0, tile.height as f64) as f32],
                scale: rng.range(40.0, 160.0) as f32,
                mix: opts.mix,
            }
        };
        desc.primitives[i].photo = Some(crop);
    }
}
