//! Posed images without a sparse model: depth ranges and source views from the
//! cameras and a coarse photometric sweep (issue 21).
//!
//! For every view, on a grayscale copy at most [`SWEEP_DIM`] pixels wide (box-averaged):
//!
//! 1. **Overlap.** Rays through a 16×12 grid of pixels are sampled at [`SWEEP_DEPTHS`]
//!    depths uniform in inverse depth between `0.02·D` and `50·D` (`D`: the median distance
//!    between camera centres). A sample counts for view `j` when it lies in front of `j`
//!    and inside its image; the views with the largest sum of PatchmatchNet's
//!    triangulation-angle score (θ0 = 5°, [`ViewScore`]) over such samples are the sweep's
//!    sources ([`SWEEP_SOURCES`]), and the depths seen by at least one of them bound the sweep.
//! 2. **Sweep.** Every second pixel's 5×5 patch is warped, fronto-parallel, to each source at
//!    each depth of that interval (uniform in inverse depth) and scored by zero-mean
//!    normalised cross-correlation; the mean of the best two sources is the pixel's score. A
//!    pixel whose best score exceeds [`MIN_NCC`], whose patch has texture and whose best depth
//!    is not at either end of the interval gives one 3-D point.
//!    A view with no range of its own is swept twice: over the overlap, then at a finer step
//!    over 0.8× to 1.25× the first pass's range. Only points that another view's sweep confirms
//!    (projected, a point within one pixel and [`AGREE`] in depth) are kept.
//! 3. **Range.** The 1st and 99th percentiles of those depths ([`DEPTH_PERCENTILES`], as the
//!    COLMAP reader) times [`RANGE_MARGIN`].
//! 4. **Sources.** With the points of every view in place of COLMAP's sparse points, view `j`'s
//!    score for reference `i` is the angle score summed over `i`'s points that `j` sees (in
//!    front, inside the image; no occlusion test); the best [`MAX_SOURCES`] with a positive
//!    score, best first.
//!
//! The arithmetic is plain Rust on the host: a few million patch samples per view.

use std::path::Path;

use crate::error::{Error, Result};
use crate::io::colmap::MAX_SOURCES;
use crate::io::colmap::views::{DEPTH_PERCENTILES, ViewScore};
use crate::io::image::load_rgb;
use crate::io::scene::ViewEntry;

/// Largest side of the grayscale copy the sweep runs on.
pub const SWEEP_DIM: usize = 128;
/// Depth samples of the overlap step and of the sweep.
pub const SWEEP_DEPTHS: usize = 128;
/// Sources the sweep compares each view with.
pub const SWEEP_SOURCES: usize = 4;
/// Score a pixel's best depth must exceed to count (ZNCC, mean of the best two sources).
pub const MIN_NCC: f64 = 0.7;
/// Factors on the points' 1st and 99th percentiles. The far side gets more room than the
/// COLMAP reader's margin (1.1, [`crate::io::colmap::views::DEPTH_MARGIN`]): far surfaces are smaller in the image, seen by fewer
/// views and matched less often, and on the synthetic test scenes 1.1 left the farthest 2 % of
/// some views outside the range.
pub const RANGE_MARGIN: (f64, f64) = (0.9, 1.15);
/// Fewest sweep points a view needs for its own depth range.
pub const MIN_POINTS: usize = 30;

/// A view's camera in f64 at the sweep's resolution, with its grayscale image.
struct SweepView {
    r: [[f64; 3]; 3],
    t: [f64; 3],
    k: [[f64; 3]; 3],
    kinv: [[f64; 3]; 3],
    center: [f64; 3],
    w: usize,
    h: usize,
    gray: Vec<f32>,
}

impl SweepView {
    fn new(v: &ViewEntry) -> Result<SweepView> {
        let img = load_rgb(&v.image_path)?;
        let f = img.width.max(img.height).div_ceil(SWEEP_DIM).max(1);
        let (w, h) = (img.width / f, img.height / f);
        if w < 8 || h < 8 {
            return Err(Error::format(
                &v.image_path,
                None,
                format!("{}x{} is too small to derive a depth range from", img.width, img.height),
            ));
        }
        let mut gray = vec![0f32; w * h];
        for (y, row) in gray.chunks_mut(w).enumerate() {
            for (x, g) in row.iter_mut().enumerate() {
                let mut s = 0f32;
                for dy in 0..f {
                    for dx in 0..f {
                        let i = 3 * ((y * f + dy) * img.width + x * f + dx);
                        let p = &img.data[i..i + 3];
                        s += 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32;
                    }
                }
                *g = s / (f * f) as f32;
            }
        }
        let c = &v.camera;
        let mut k = c.intrinsic.map(|row| row.map(|x| x as f64));
        // pixel x of the copy averages pixels f·x … f·x + f − 1 of the original
        let half = (f as f64 - 1.0) / 2.0;
        let bottom = k[2];
        for (j, b) in bottom.iter().enumerate() {
            k[0][j] = (k[0][j] - half * b) / f as f64;
            k[1][j] = (k[1][j] - half * b) / f as f64;
        }
        let kinv = invert3(&k).ok_or_else(|| Error::format(&v.cam_path, None, "intrinsic matrix is singular"))?;
        let r = [0, 1, 2].map(|i| [0, 1, 2].map(|j| c.extrinsic[i][j] as f64));
        let t = [0, 1, 2].map(|i| c.extrinsic[i][3] as f64);
        Ok(SweepView {
            r,
            t,
            k,
            kinv,
            center: c.center(),
            w,
            h,
            gray,
        })
    }

    /// World point at pixel `(u, v)` and depth `z`.
    fn unproject(&self, u: f64, v: f64, z: f64) -> [f64; 3] {
        let ray = mul3(&self.kinv, [u, v, 1.0]);
        let c = [ray[0] * z - self.t[0], ray[1] * z - self.t[1], ray[2] * z - self.t[2]];
        [0, 1, 2].map(|j| (0..3).map(|i| self.r[i][j] * c[i]).sum())
    }

    /// Pixel and depth of world point `p`, when in front of the camera.
    fn project(&self, p: [f64; 3]) -> Option<(f64, f64, f64)> {
        let c = [0, 1, 2].map(|i| (0..3).map(|j| self.r[i][j] * p[j]).sum::<f64>() + self.t[i]);
        if c[2] <= 0.0 {
            return None;
        }
        let q = mul3(&self.k, c);
        Some((q[0] / q[2], q[1] / q[2], c[2]))
    }

    fn sees(&self, p: [f64; 3]) -> bool {
        self.project(p)
            .is_some_and(|(u, v, _)| u >= 0.0 && v >= 0.0 && u <= (self.w - 1) as f64 && v <= (self.h - 1) as f64)
    }

    fn bilinear(&self, u: f64, v: f64) -> Option<f32> {
        if !(u >= 0.0 && v >= 0.0 && u < (self.w - 1) as f64 && v < (self.h - 1) as f64) {
            return None;
        }
        let (x, y) = (u.floor() as usize, v.floor() as usize);
        let (fx, fy) = ((u - x as f64) as f32, (v - y as f64) as f32);
        let g = |xx: usize, yy: usize| self.gray[yy * self.w + xx];
        let top = g(x, y) * (1.0 - fx) + g(x + 1, y) * fx;
        let bottom = g(x, y + 1) * (1.0 - fx) + g(x + 1, y + 1) * fx;
        Some(top * (1.0 - fy) + bottom * fy)
    }
}

fn mul3(m: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

fn invert3(m: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let c = |r: usize, k: usize| {
        let (r1, r2, k1, k2) = ((r + 1) % 3, (r + 2) % 3, (k + 1) % 3, (k + 2) % 3);
        m[r1][k1] * m[r2][k2] - m[r1][k2] * m[r2][k1]
    };
    let det = m[0][0] * c(0, 0) + m[0][1] * c(0, 1) + m[0][2] * c(0, 2);
    (det.abs() > 1e-300 && det.is_finite()).then(|| [0, 1, 2].map(|i| [0, 1, 2].map(|j| c(j, i) / det)))
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

/// `n` depths uniform in inverse depth from `lo` to `hi` (near first).
fn inverse_depths(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|k| 1.0 / (1.0 / lo + (1.0 / hi - 1.0 / lo) * k as f64 / (n - 1) as f64))
        .collect()
}

/// What the derivation found for one view.
#[derive(Clone, Debug, PartialEq)]
pub struct Derived {
    pub id: u32,
    /// `(depth_min, depth_max)` from the sweep (None when too few points matched).
    pub range: Option<(f64, f64)>,
    /// Sweep points the range rests on.
    pub points: usize,
    /// Source views, best first, with their scores.
    pub sources: Vec<(u32, f64)>,
}

/// Step 1: the sweep's sources and depth interval of view `i`.
fn overlap(i: usize, views: &[SweepView], scale: f64) -> (Vec<usize>, f64, f64) {
    let (vi, score) = (&views[i], ViewScore::default());
    let depths = inverse_depths(0.02 * scale, 50.0 * scale, SWEEP_DEPTHS);
    let mut sums = vec![0f64; views.len()];
    let grid = |n: usize, len: usize| (0..n).map(move |k| (k as f64 + 0.5) * (len - 1) as f64 / n as f64);
    let mut samples = Vec::new();
    for v in grid(12, vi.h) {
        for u in grid(16, vi.w) {
            for &z in &depths {
                samples.push((z, vi.unproject(u, v, z)));
            }
        }
    }
    for (j, vj) in views.iter().enumerate() {
        if j != i {
            sums[j] = samples
                .iter()
                .filter(|(_, p)| vj.sees(*p))
                .map(|(_, p)| score.point(p, &vi.center, &vj.center))
                .sum();
        }
    }
    let mut order: Vec<usize> = (0..views.len()).filter(|&j| j != i && sums[j] > 0.0).collect();
    order.sort_by(|&a, &b| sums[b].total_cmp(&sums[a]).then(a.cmp(&b)));
    order.truncate(SWEEP_SOURCES);
    let seen = samples
        .iter()
        .filter(|(_, p)| order.iter().any(|&j| views[j].sees(*p)))
        .map(|(z, _)| *z);
    let (lo, hi) = seen.fold((f64::INFINITY, 0f64), |(l, h), z| (l.min(z), h.max(z)));
    (order, lo, hi)
}

/// Zero-mean NCC of two patches.
fn zncc(a: &[f32], b: &[f32]) -> Option<f64> {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f32>() as f64 / n, b.iter().sum::<f32>() as f64 / n);
    let (mut sab, mut saa, mut sbb) = (0f64, 0f64, 0f64);
    for (x, y) in a.iter().zip(b) {
        let (dx, dy) = (*x as f64 - ma, *y as f64 - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    (saa > 1e-6 && sbb > 1e-6).then(|| sab / (saa * sbb).sqrt())
}

/// Patch radius and the smallest standard deviation (grey levels) of a patch worth matching.
const PATCH: isize = 2;
const MIN_STD: f64 = 2.0;

/// The map from view `i`'s pixels at depth `z` to view `j`'s: homogeneous pixel
/// `z · M·q + m` for `q = (u, v, 1)`.
fn pixel_map(vi: &SweepView, vj: &SweepView) -> ([[f64; 3]; 3], [f64; 3]) {
    // X_j = R_j R_iᵀ (z K_i⁻¹ q − t_i) + t_j
    let rel = [0, 1, 2].map(|a| [0, 1, 2].map(|b| (0..3).map(|k| vj.r[a][k] * vi.r[b][k]).sum::<f64>()));
    let a = [0, 1, 2].map(|r| [0, 1, 2].map(|c| (0..3).map(|k| rel[r][k] * vi.kinv[k][c]).sum::<f64>()));
    let m_cam = [0, 1, 2].map(|r| vj.t[r] - (0..3).map(|k| rel[r][k] * vi.t[k]).sum::<f64>());
    let m = [0, 1, 2].map(|r| [0, 1, 2].map(|c| (0..3).map(|k| vj.k[r][k] * a[k][c]).sum::<f64>()));
    (m, mul3(&vj.k, m_cam))
}

/// One matched pixel of the sweep.
#[derive(Clone, Copy, Debug)]
struct SweepPoint {
    x: usize,
    y: usize,
    z: f64,
    world: [f64; 3],
}

/// Relative depth difference under which two views' sweep points agree.
pub const AGREE: f64 = 0.02;

/// Step 2b: the points of each view that another view's sweep confirms: projected into one of
/// the view's sweep sources, a point of that view within one pixel has a depth within [`AGREE`].
fn confirmed(points: &[Vec<SweepPoint>], views: &[SweepView], sources: &[Vec<usize>]) -> Vec<Vec<SweepPoint>> {
    let grids: Vec<Vec<f64>> = points
        .iter()
        .zip(views)
        .map(|(pts, v)| {
            let mut g = vec![0f64; v.w * v.h];
            for p in pts {
                g[p.y * v.w + p.x] = p.z;
            }
            g
        })
        .collect();
    let agrees = |j: usize, p: &SweepPoint| {
        let vj = &views[j];
        let Some((u, v, z)) = vj.project(p.world) else { return false };
        let (u, v) = (u.round() as isize, v.round() as isize);
        (-1..=1).any(|dy| {
            (-1..=1).any(|dx| {
                let (x, y) = (u + dx, v + dy);
                x >= 0
                    && y >= 0
                    && (x as usize) < vj.w
                    && (y as usize) < vj.h
                    && ((grids[j][y as usize * vj.w + x as usize] - z).abs() < AGREE * z)
            })
        })
    };
    points
        .iter()
        .zip(sources)
        .map(|(pts, srcs)| pts.iter().filter(|p| srcs.iter().any(|&j| agrees(j, p))).copied().collect())
        .collect()
}

const TAPS: usize = ((2 * PATCH + 1) * (2 * PATCH + 1)) as usize;

/// Step 2: the sweep points (depth, world point) of view `i`.
fn sweep(i: usize, views: &[SweepView], sources: &[usize], lo: f64, hi: f64) -> Vec<SweepPoint> {
    let vi = &views[i];
    let depths = inverse_depths(lo, hi, SWEEP_DEPTHS);
    let maps: Vec<_> = sources.iter().map(|&j| pixel_map(vi, &views[j])).collect();
    let offsets: Vec<(isize, isize)> = (-PATCH..=PATCH).flat_map(|dy| (-PATCH..=PATCH).map(move |dx| (dx, dy))).collect();
    let mut out = Vec::new();
    let p = PATCH as usize;
    let mut rays = vec![[[0f64; 3]; TAPS]; sources.len()];
    let (mut patch, mut warped) = ([0f32; TAPS], [0f32; TAPS]);
    for y in (p..vi.h - p).step_by(2) {
        for x in (p..vi.w - p).step_by(2) {
            for (t, (dx, dy)) in offsets.iter().enumerate() {
                patch[t] = vi.gray[(y as isize + dy) as usize * vi.w + (x as isize + dx) as usize];
            }
            let mean = patch.iter().sum::<f32>() as f64 / TAPS as f64;
            let var = patch.iter().map(|&g| (g as f64 - mean).powi(2)).sum::<f64>() / TAPS as f64;
            if var.sqrt() < MIN_STD {
                continue;
            }
            for (s, (m, _)) in maps.iter().enumerate() {
                for (t, (dx, dy)) in offsets.iter().enumerate() {
                    rays[s][t] = mul3(m, [(x as isize + dx) as f64, (y as isize + dy) as f64, 1.0]);
                }
            }
            let mut best = (f64::NEG_INFINITY, 0usize);
            for (k, &z) in depths.iter().enumerate() {
                let (mut top, mut second, mut n) = (f64::NEG_INFINITY, f64::NEG_INFINITY, 0);
                for (s, (_, off)) in maps.iter().enumerate() {
                    let mut inside = true;
                    for t in 0..TAPS {
                        let q = [0, 1, 2].map(|c| z * rays[s][t][c] + off[c]);
                        match (q[2] > 0.0).then(|| views[sources[s]].bilinear(q[0] / q[2], q[1] / q[2])).flatten() {
                            Some(g) => warped[t] = g,
                            None => {
                                inside = false;
                                break;
                            }
                        }
                    }
                    if let Some(c) = inside.then(|| zncc(&patch, &warped)).flatten() {
                        n += 1;
                        if c > top {
                            (top, second) = (c, top);
                        } else if c > second {
                            second = c;
                        }
                    }
                }
                // two sources must see the patch (one when the view has only one)
                let score = match n {
                    _ if n < sources.len().min(2) => continue,
                    1 => top,
                    _ => 0.5 * (top + second),
                };
                if score > best.0 {
                    best = (score, k);
                }
            }
            if best.0 > MIN_NCC && best.1 > 0 && best.1 + 1 < depths.len() {
                let z = depths[best.1];
                out.push(SweepPoint {
                    x,
                    y,
                    z,
                    world: vi.unproject(x as f64, y as f64, z),
                });
            }
        }
    }
    out
}

/// Steps 1 and 2 for view `i`: its sweep points and the sweep's sources.
fn view_points(i: usize, camera: &crate::io::camera::Camera, sv: &[SweepView], scale: f64) -> (Vec<SweepPoint>, Vec<usize>) {
    let (sources, mut lo, mut hi) = overlap(i, sv, scale);
    if camera.has_depth_range() {
        (lo, hi) = (camera.depth_min as f64, camera.depth_max as f64);
    }
    if sources.is_empty() || lo.partial_cmp(&hi) != Some(std::cmp::Ordering::Less) {
        return (Vec::new(), sources);
    }
    let mut pts = sweep(i, sv, &sources, lo, hi);
    if !camera.has_depth_range() && pts.len() >= MIN_POINTS {
        // second pass at a finer step, inside the first pass's range with room either side
        let (a, b) = quantile_range(&pts);
        pts = sweep(i, sv, &sources, (a * 0.8).max(lo), (b * 1.25).min(hi));
    }
    (pts, sources)
}

/// The [`DEPTH_PERCENTILES`] of the points' depths.
fn quantile_range(pts: &[SweepPoint]) -> (f64, f64) {
    let mut zs: Vec<f64> = pts.iter().map(|p| p.z).collect();
    zs.sort_by(f64::total_cmp);
    let at = |q: f64| zs[((zs.len() as f64 * q) as usize).min(zs.len() - 1)];
    (at(DEPTH_PERCENTILES.0), at(DEPTH_PERCENTILES.1))
}

/// Derives depth ranges and source views for `views` from their cameras and images
/// (module docs). A view whose camera has a depth range keeps it; the
/// sweep then runs inside it. `progress(done, n)` is called after each view's sweep.
pub fn derive(views: &[ViewEntry], progress: impl Fn(usize, usize) + Sync) -> Result<Vec<Derived>> {
    if views.len() < 2 {
        return Err(Error::Invalid(format!(
            "{} posed view(s): deriving depth ranges and source views needs at least 2",
            views.len()
        )));
    }
    let sv = views.iter().map(SweepView::new).collect::<Result<Vec<_>>>()?;
    let scale = baseline_scale(views, &sv)?;
    let (raw, sweep_sources) = sweep_views(views, &sv, scale, progress);
    let points = confirmed(&raw, &sv, &sweep_sources);
    let out = views
        .iter()
        .zip(&points)
        .enumerate()
        .map(|(i, (v, pts))| {
            let range = (pts.len() >= MIN_POINTS).then(|| {
                let (a, b) = quantile_range(pts);
                (a * RANGE_MARGIN.0, b * RANGE_MARGIN.1)
            });
            Derived {
                id: v.id,
                range,
                points: pts.len(),
                sources: ranked_sources(i, &points, &sv, views),
            }
        })
        .collect();
    Ok(out)
}

/// The median distance between two camera centres; an error when it is 0 (no baseline).
fn baseline_scale(views: &[ViewEntry], sv: &[SweepView]) -> Result<f64> {
    let mut d: Vec<f64> = Vec::new();
    for (a, va) in sv.iter().enumerate() {
        for vb in &sv[a + 1..] {
            d.push(dist(va.center, vb.center));
        }
    }
    d.sort_by(f64::total_cmp);
    let scale = d[d.len() / 2];
    if !(scale > 0.0 && scale.is_finite()) {
        return Err(Error::Invalid(format!(
            "the cameras of {} share one centre: depth ranges cannot be derived without a baseline; \
             give DEPTH_MIN DEPTH_MAX in each cam.txt",
            views[0].cam_path.display()
        )));
    }
    Ok(scale)
}

/// Each view's sweep points and sweep sources ([`view_points`]), one view per task on
/// every core; each view's result depends on nothing else, so the order of the threads
/// does not change a bit of it.
fn sweep_views(
    views: &[ViewEntry],
    sv: &[SweepView],
    scale: f64,
    progress: impl Fn(usize, usize) + Sync,
) -> (Vec<Vec<SweepPoint>>, Vec<Vec<usize>>) {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let done = std::sync::Mutex::new((vec![None; views.len()], 0usize));
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(views.len());
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if i >= views.len() {
                        break;
                    }
                    let r = view_points(i, &views[i].camera, sv, scale);
                    let mut d = done.lock().unwrap_or_else(|e| e.into_inner());
                    d.0[i] = Some(r);
                    d.1 += 1;
                    progress(d.1, views.len());
                }
            });
        }
    });
    done.into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .0
        .into_iter()
        .map(|r| r.unwrap_or_default())
        .unzip()
}

/// View `i`'s source views, best first: each other view that sees some of `i`'s
/// confirmed points, scored by [`ViewScore`] (at most [`MAX_SOURCES`]).
fn ranked_sources(i: usize, points: &[Vec<SweepPoint>], sv: &[SweepView], views: &[ViewEntry]) -> Vec<(u32, f64)> {
    let score = ViewScore::default();
    let mut s: Vec<(u32, f64)> = (0..sv.len())
        .filter(|&j| j != i)
        .map(|j| {
            let sum = points[i]
                .iter()
                .filter(|p| sv[j].sees(p.world))
                .map(|p| score.point(&p.world, &sv[i].center, &sv[j].center))
                .sum::<f64>();
            (views[j].id, sum)
        })
        .filter(|(_, s)| *s > 0.0)
        .collect();
    s.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    s.truncate(MAX_SOURCES);
    s
}

/// Applies [`derive`]'s ranges to the views whose cameras lack one; errors name the view
/// and the way out.
pub fn apply_ranges(views: &mut [ViewEntry], derived: &[Derived], notes: &mut Vec<String>, what: &Path) -> Result<()> {
    for (v, d) in views.iter_mut().zip(derived) {
        if v.camera.has_depth_range() {
            continue;
        }
        let Some((lo, hi)) = d.range else {
            return Err(Error::format(
                &v.cam_path,
                None,
                format!(
                    "view {} ({}): the coarse sweep matched {} pixels (needs {MIN_POINTS}), so its depth range \
                     cannot be derived; give it one (DEPTH_MIN DEPTH_MAX in cam.txt, or depth_range in {})",
                    v.id,
                    v.image_path.display(),
                    d.points,
                    what.display()
                ),
            ));
        };
        v.camera.depth_min = lo as f32;
        v.camera.depth_max = hi as f32;
        notes.push(format!(
            "view {}: depth range {lo:.4}..{hi:.4} derived from the cameras and a coarse sweep ({} points)",
            v.id, d.points
        ));
    }
    Ok(())
}
