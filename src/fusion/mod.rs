//! Depth fusion (SPEC 6): depth maps of many views into one coloured point cloud.
//!
//! For each reference view: the photometric mask (`confidence > photo`), a
//! geometric check against every source view listed in `pair.txt` (re-project,
//! sample the source depth bilinearly with a zero border, project back; consistent
//! when the pixel error is `< geo_pixel` and the relative depth error `< geo_depth`),
//! the averaged depth over the consistent views, and the back-projection of the kept
//! pixels to world space. Both steps run as WGSL kernels (`shaders/fuse_*.wgsl`);
//! [`Fuser::cpu`] runs the same arithmetic on the host.
//!
//! Memory: [`Fuser::fuse_view`] has one reference view and one source view on the
//! device at a time (plus the per-pixel accumulators), whatever the number of views.
//!
//! Non-finite depths or confidences are invalid pixels: never kept, never counted as
//! consistent, and reported in [`ViewCloud`]. (The file loader in [`load`] refuses
//! them unless asked to accept them.) Pixels with depth 0 are never consistent.

pub mod load;
pub mod matrices;
pub mod merge;
pub mod ply;
pub mod preview;
pub mod voxel_normals;

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{CommandList, Gpu, GpuTensor, KernelSpec, Shader};
use crate::io::camera::Camera;
use matrices::{CameraF64, PairMatrices, final_bytes, to_world};

/// Thresholds of the fusion. The defaults are PatchmatchNet's `eval.py` defaults
/// except `geo_views` (3, the DTU setting).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FusionParams {
    /// Photometric threshold: keep pixels with `confidence > photo`.
    pub photo: f32,
    /// Minimum number of geometrically consistent source views.
    pub geo_views: u32,
    /// Re-projection error threshold in pixels (strict).
    pub geo_pixel: f32,
    /// Relative depth error threshold (strict).
    pub geo_depth: f32,
}

impl Default for FusionParams {
    fn default() -> Self {
        FusionParams {
            photo: 0.5,
            geo_views: 3,
            geo_pixel: 1.0,
            geo_depth: 0.01,
        }
    }
}

impl FusionParams {
    pub fn validate(&self) -> Result<()> {
        let finite = [self.photo, self.geo_pixel, self.geo_depth].iter().all(|v| v.is_finite());
        if !finite || self.geo_pixel <= 0.0 || self.geo_depth <= 0.0 {
            return Err(Error::Invalid(format!(
                "fusion thresholds must be finite with geo_pixel > 0 and geo_depth > 0, got {self:?}"
            )));
        }
        Ok(())
    }
}

/// One view's depth map in memory, at the resolution its camera describes.
#[derive(Clone, Debug)]
pub struct DepthView {
    /// Shown in error messages (e.g. the depth file's path).
    pub name: String,
    /// Camera with K at the depth map's resolution.
    pub camera: Camera,
    pub width: usize,
    pub height: usize,
    /// Row-major, top row first.
    pub depth: Vec<f32>,
    /// Photometric confidence per pixel; needed only when the view is a reference.
    pub confidence: Vec<f32>,
    /// RGB per pixel (`3·width·height`); needed only when the view is a reference.
    pub colors: Vec<u8>,
}

impl DepthView {
    /// Rows `y0..y0 + n` of a reference view (depth, confidence, colours) as a view of their
    /// own: its camera's principal point moves up by `y0`.
    fn rows(&self, y0: usize, n: usize) -> DepthView {
        let (a, b) = (y0 * self.width, (y0 + n) * self.width);
        let mut camera = self.camera;
        camera.intrinsic[1][2] -= y0 as f32;
        DepthView {
            name: format!("{} (rows {y0}..{})", self.name, y0 + n),
            camera,
            width: self.width,
            height: n,
            depth: self.depth[a..b].to_vec(),
            confidence: self.confidence[a..b].to_vec(),
            colors: self.colors[3 * a..3 * b].to_vec(),
        }
    }

    fn check_depth(&self) -> Result<()> {
        let n = self.width.checked_mul(self.height).filter(|&n| n > 0);
        match n {
            Some(n) if n == self.depth.len() => Ok(()),
            _ => Err(Error::Invalid(format!(
                "{}: depth map holds {} values, expected {}x{}",
                self.name,
                self.depth.len(),
                self.width,
                self.height
            ))),
        }
    }
    fn check_reference(&self) -> Result<()> {
        self.check_depth()?;
        let n = self.width * self.height;
        if self.confidence.len() != n {
            return Err(Error::Invalid(format!(
                "{}: confidence map holds {} values, the depth map is {}x{}",
                self.name,
                self.confidence.len(),
                self.width,
                self.height
            )));
        }
        if self.colors.len() != 3 * n {
            return Err(Error::Invalid(format!(
                "{}: {} colour bytes for a {}x{} depth map (need 3 per pixel)",
                self.name,
                self.colors.len(),
                self.width,
                self.height
            )));
        }
        Ok(())
    }
}

/// The fused result of one reference view.
#[derive(Clone, Debug, Default)]
pub struct ViewCloud {
    pub width: usize,
    pub height: usize,
    /// 255 where the pixel was kept, else 0 (row-major).
    pub mask: Vec<u8>,
    /// Number of consistent source views per pixel (saturating at 255).
    pub consistent: Vec<u8>,
    /// World points of the kept pixels, row-major order.
    pub points: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    /// Non-finite values found (treated as invalid pixels).
    pub nonfinite_depth: usize,
    pub nonfinite_confidence: usize,
    pub nonfinite_source_depth: usize,
    /// Which filter removed how many pixels.
    pub stats: FilterStats,
}

/// Where a view's pixels went: each removed pixel is counted once, under the first
/// filter it fails in the order the fields are listed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FilterStats {
    pub pixels: usize,
    /// No usable depth: non-finite, zero or negative.
    pub no_depth: usize,
    /// `confidence <= photo`.
    pub low_confidence: usize,
    /// Fewer than `geo_views` geometrically consistent source views.
    pub inconsistent: usize,
    pub kept: usize,
}

/// Share of a view's pixels below which [`FilterStats::advice`] speaks up.
pub const FEW_KEPT: f64 = 0.05;

impl FilterStats {
    /// Counts the filters of `params` over a fused view (`depth`, `conf` sanitised).
    pub fn count(params: &FusionParams, depth: &[f32], conf: &[f32], mask: &[u8]) -> FilterStats {
        let mut s = FilterStats {
            pixels: depth.len(),
            ..Default::default()
        };
        for p in 0..depth.len() {
            if mask[p] != 0 {
                s.kept += 1;
            } else if depth[p].is_nan() || depth[p] <= 0.0 {
                s.no_depth += 1;
            } else if conf[p] <= params.photo {
                s.low_confidence += 1;
            } else {
                s.inconsistent += 1;
            }
        }
        s
    }

    pub fn kept_share(&self) -> f64 {
        self.kept as f64 / self.pixels.max(1) as f64
    }

    /// A warning naming the option to change when fewer than [`FEW_KEPT`] of the
    /// pixels are kept; `None` otherwise.
    pub fn advice(&self, params: &FusionParams) -> Option<String> {
        if self.kept_share() >= FEW_KEPT {
            return None;
        }
        let worst = [self.no_depth, self.low_confidence, self.inconsistent]
            .into_iter()
            .max()
            .unwrap_or(0);
        let hint = if worst == 0 {
            "the view has no pixels".to_string()
        } else if worst == self.inconsistent {
            format!(
                "most fail the geometric check: lower --geo-views (now {}) or raise --geo-pixel (now {}) / --geo-depth (now {}); \
                 check that pair.txt lists overlapping views",
                params.geo_views, params.geo_pixel, params.geo_depth
            )
        } else if worst == self.low_confidence {
            format!("most have confidence <= --photo (now {}): lower it", params.photo)
        } else {
            "most have no depth (zero, negative or non-finite): check the --depths folder and the infer run".to_string()
        };
        Some(format!("keeps {:.1} % of its pixels; {hint}", 100.0 * self.kept_share()))
    }
}

impl std::fmt::Display for FilterStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let pc = |n: usize| 100.0 * n as f64 / self.pixels.max(1) as f64;
        write!(
            f,
            "no depth {:5.1} %  confidence {:5.1} %  geometric {:5.1} %  kept {:5.1} % ({} px)",
            pc(self.no_depth),
            pc(self.low_confidence),
            pc(self.inconsistent),
            pc(self.kept),
            self.kept
        )
    }
}

/// A coloured point cloud.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    pub points: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
}

impl PointCloud {
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
    /// Moves a view's points to the end of the cloud.
    pub fn append(&mut self, v: &mut ViewCloud) {
        self.points.append(&mut v.points);
        self.colors.append(&mut v.colors);
    }
}

/// Non-finite depths become this sentinel on the way to the kernels, which treat
/// anything below `-1e37` as invalid.
pub const INVALID_DEPTH: f32 = -3.0e38;

fn sanitize_depth(d: &[f32]) -> (Vec<f32>, usize) {
    let mut bad = 0;
    let v = d
        .iter()
        .map(|&x| {
            if x.is_finite() && x > -1.0e37 {
                x
            } else {
                bad += 1;
                INVALID_DEPTH
            }
        })
        .collect();
    (v, bad)
}

fn sanitize_confidence(c: &[f32]) -> (Vec<f32>, usize) {
    let mut bad = 0;
    let v = c
        .iter()
        .map(|&x| {
            if x.is_finite() {
                x
            } else {
                bad += 1;
                -f32::MAX
            }
        })
        .collect();
    (v, bad)
}

/// Largest view the kernels take: a source's depth map (4 bytes a pixel) is one binding
/// of at most 128 MiB. A reference larger than its output binding (16 bytes a pixel) is
/// fused in bands of rows ([`Fuser::fuse_view`]).
pub const MAX_PIXELS: usize = (128 << 20) / 4;

/// Bytes per reference pixel of the largest binding of the fusion (its output).
const OUT_BYTES_PER_PX: u64 = 16;

/// A sanitised depth map in the kernels' layout: `w`x`h`, row-major.
#[derive(Clone, Copy, Debug)]
pub struct DepthGrid<'a> {
    pub depth: &'a [f32],
    pub w: usize,
    pub h: usize,
}

/// What the fusion of one reference view needs of it, sanitised.
struct ReferenceInputs<'a> {
    grid: DepthGrid<'a>,
    conf: &'a [f32],
    /// Pixel-and-depth to world ([`matrices::to_world`]).
    to_world: [[f32; 4]; 3],
}

/// Every view's depth map must match its size and fit the kernels ([`MAX_PIXELS`]);
/// the reference's confidence and colours must match too.
fn check_view_sizes(reference: &DepthView, sources: &[&DepthView]) -> Result<()> {
    reference.check_reference()?;
    for v in std::iter::once(reference).chain(sources.iter().copied()) {
        v.check_depth()?;
        if v.width * v.height > MAX_PIXELS {
            return Err(Error::Invalid(format!(
                "{}: {}x{} is larger than the {MAX_PIXELS} pixels fusion handles per view",
                v.name, v.width, v.height
            )));
        }
    }
    Ok(())
}

impl ViewCloud {
    /// Appends the result of the next band of rows of the same reference.
    fn append_band(&mut self, b: ViewCloud) {
        self.mask.extend(b.mask);
        self.consistent.extend(b.consistent);
        self.points.extend(b.points);
        self.colors.extend(b.colors);
        self.nonfinite_depth += b.nonfinite_depth;
        self.nonfinite_confidence += b.nonfinite_confidence;
        self.nonfinite_source_depth = self.nonfinite_source_depth.max(b.nonfinite_source_depth);
        let (s, t) = (&mut self.stats, b.stats);
        s.no_depth += t.no_depth;
        s.low_confidence += t.low_confidence;
        s.inconsistent += t.inconsistent;
        s.kept += t.kept;
    }

    /// Fills the mask, the consistent counts, and the points and colours of the kept
    /// pixels from the kernels' `(x, y, z, ±(n + 1))` output.
    fn collect_points(&mut self, out: &[f32], colors: &[u8]) {
        for p in 0..self.width * self.height {
            let o = &out[4 * p..4 * p + 4];
            self.consistent[p] = (o[3].abs() - 1.0).clamp(0.0, 255.0) as u8;
            if o[3] > 0.0 {
                self.mask[p] = 255;
                self.points.push([o[0], o[1], o[2]]);
                let c = &colors[3 * p..3 * p + 3];
                self.colors.push([c[0], c[1], c[2]]);
            }
        }
    }
}

enum Backend {
    Gpu(Arc<Gpu>),
    Cpu,
}

/// Fuses one reference view at a time.
pub struct Fuser {
    backend: Backend,
    pub params: FusionParams,
    /// Fuse references in bands of at most this many rows whatever fits (tests).
    pub band_rows: Option<usize>,
}

impl Fuser {
    /// Fusion in WGSL on `gpu`.
    pub fn new(gpu: Arc<Gpu>, params: FusionParams) -> Result<Fuser> {
        params.validate()?;
        Ok(Fuser {
            backend: Backend::Gpu(gpu),
            params,
            band_rows: None,
        })
    }

    /// The same fusion in plain Rust (the kernels' arithmetic, for tests).
    pub fn cpu(params: FusionParams) -> Result<Fuser> {
        params.validate()?;
        Ok(Fuser {
            backend: Backend::Cpu,
            params,
            band_rows: None,
        })
    }

    /// Fuses `reference` against `sources` (the views `pair.txt` lists for it).
    /// Sources need only `camera`, `width`, `height` and `depth`. A reference whose
    /// output would pass the device's binding limit is fused in bands of rows, each a
    /// reference of its own with the principal point moved (the same sums, the matrices
    /// rounded from other values).
    pub fn fuse_view(&self, reference: &DepthView, sources: &[&DepthView]) -> Result<ViewCloud> {
        check_view_sizes(reference, sources)?;
        let (w, h) = (reference.width, reference.height);
        let rows = match &self.backend {
            Backend::Gpu(gpu) => ((gpu.max_binding_bytes() / (OUT_BYTES_PER_PX * w as u64)) as usize).max(1),
            Backend::Cpu => h,
        };
        let rows = self.band_rows.map_or(rows, |b| b.clamp(1, rows));
        if rows >= h {
            return self.fuse_whole(reference, sources);
        }
        let mut all = ViewCloud {
            width: w,
            height: h,
            ..Default::default()
        };
        for y0 in (0..h).step_by(rows) {
            let band = reference.rows(y0, rows.min(h - y0));
            all.append_band(self.fuse_whole(&band, sources)?);
        }
        all.stats.pixels = w * h;
        Ok(all)
    }

    /// [`Fuser::fuse_view`] of a reference that fits the kernels at once.
    fn fuse_whole(&self, reference: &DepthView, sources: &[&DepthView]) -> Result<ViewCloud> {
        let (w, h) = (reference.width, reference.height);
        let rc = CameraF64::new(&reference.camera, &reference.name)?;
        let (depth, nonfinite_depth) = sanitize_depth(&reference.depth);
        let (conf, nonfinite_confidence) = sanitize_confidence(&reference.confidence);
        let mut pairs = Vec::with_capacity(sources.len());
        for s in sources {
            pairs.push(PairMatrices::new(&rc, &CameraF64::new(&s.camera, &s.name)?));
        }
        let inputs = ReferenceInputs {
            grid: DepthGrid { depth: &depth, w, h },
            conf: &conf,
            to_world: to_world(&rc),
        };
        let (out, nonfinite_source_depth) = match &self.backend {
            Backend::Gpu(gpu) => self.fuse_gpu(gpu, &inputs, &pairs, sources)?,
            Backend::Cpu => self.fuse_cpu(&inputs, &pairs, sources),
        };
        let mut vc = ViewCloud {
            width: w,
            height: h,
            mask: vec![0; w * h],
            consistent: vec![0; w * h],
            nonfinite_depth,
            nonfinite_confidence,
            nonfinite_source_depth,
            ..Default::default()
        };
        vc.collect_points(&out, &reference.colors);
        vc.stats = FilterStats::count(&self.params, &depth, &conf, &vc.mask);
        Ok(vc)
    }

    /// The kernels' `(x, y, z, ±(n + 1))` per pixel and the number of non-finite source
    /// depths, on the device: one source view there at a time.
    fn fuse_gpu(&self, gpu: &Gpu, r: &ReferenceInputs, pairs: &[PairMatrices], sources: &[&DepthView]) -> Result<(Vec<f32>, usize)> {
        let DepthGrid { w, h, .. } = r.grid;
        let dref = gpu.upload(&[h * w], r.grid.depth);
        let cref = gpu.upload(&[h * w], r.conf);
        let acc = gpu.tensor(&[2, h, w]);
        let mut src: Option<GpuTensor> = None;
        let mut uniforms = Vec::with_capacity(sources.len() + 1);
        let mut nonfinite_source_depth = 0;
        for (i, (s, pm)) in sources.iter().zip(pairs).enumerate() {
            let (sd, bad) = sanitize_depth(&s.depth);
            nonfinite_source_depth += bad;
            let t = match src.take() {
                Some(t) if t.shape == [s.height, s.width] => t,
                _ => gpu.tensor(&[s.height, s.width]),
            };
            // Queue writes land before the next submission and after the previous
            // one, so one source buffer serves every pair in turn.
            gpu.write(&t, &sd);
            let u = gpu.uniform(&pm.bytes(self.params.geo_pixel, self.params.geo_depth));
            let spec = KernelSpec::new(Shader::FuseReproject)
                .plane(h, w)
                .u("SH", s.height)
                .u("SW", s.width)
                .b("FIRST", i == 0);
            let mut list = CommandList::new();
            let bindings = vec![(&u).into(), (&dref.buffer).into(), (&t.buffer).into(), (&acc.buffer).into()];
            list.push_kernel(gpu, spec, bindings, h * w, 0);
            gpu.submit(&list)?;
            uniforms.push(u);
            src = Some(t);
        }
        let out = gpu.tensor(&[h * w, 4]);
        let u = gpu.uniform(&final_bytes(&r.to_world, self.params.photo, self.params.geo_views));
        let spec = KernelSpec::new(Shader::FuseFinal).plane(h, w).b("HAS_ACC", !sources.is_empty());
        let mut list = CommandList::new();
        let bindings = vec![
            (&u).into(),
            (&dref.buffer).into(),
            (&cref.buffer).into(),
            (&acc.buffer).into(),
            (&out.buffer).into(),
        ];
        list.push_kernel(gpu, spec, bindings, h * w, 0);
        gpu.submit(&list)?;
        let v = gpu.read(&out)?;
        drop(uniforms);
        Ok((v, nonfinite_source_depth))
    }

    /// [`Fuser::fuse_gpu`]'s result computed on the host.
    fn fuse_cpu(&self, r: &ReferenceInputs, pairs: &[PairMatrices], sources: &[&DepthView]) -> (Vec<f32>, usize) {
        let (acc, bad) = accumulate_cpu(&self.params, pairs, r.grid, sources);
        let out = cpu::finalize(&r.to_world, &self.params, r.grid, r.conf, (!sources.is_empty()).then_some(&acc[..]));
        (out, bad)
    }

    /// Fuses every reference view of `pairs` (in order) whose depth map `views`
    /// yields, concatenating the points. `views(id)` is called for references and
    /// sources alike; the caller decides what to keep in memory. References with no
    /// sources are skipped, as PatchmatchNet does. `on_view` sees each view's result
    /// (its points already moved into the cloud).
    pub fn fuse_all<V, F, G>(&self, pairs: &[(u32, Vec<u32>)], mut views: F, mut on_view: G) -> Result<PointCloud>
    where
        V: std::ops::Deref<Target = DepthView>,
        F: FnMut(u32) -> Result<V>,
        G: FnMut(u32, &ViewCloud) -> Result<()>,
    {
        let mut cloud = PointCloud::default();
        for (r, srcs) in pairs {
            if srcs.is_empty() {
                continue;
            }
            let reference = views(*r)?;
            // The host holds this reference's sources (bounded by pair.txt, not by the
            // scene); the device gets one of them at a time.
            let mut held = Vec::with_capacity(srcs.len());
            for s in srcs {
                held.push(views(*s)?);
            }
            let refs: Vec<&DepthView> = held.iter().map(|v| &**v).collect();
            let mut vc = self.fuse_view(&reference, &refs)?;
            cloud.append(&mut vc);
            on_view(*r, &vc)?;
        }
        Ok(cloud)
    }
}

/// The geometric check of every source on the host ([`cpu::reproject`] in turn): the
/// per-pixel accumulators `[count; sum]` and the number of non-finite source depths.
fn accumulate_cpu(params: &FusionParams, pairs: &[PairMatrices], reference: DepthGrid, sources: &[&DepthView]) -> (Vec<f32>, usize) {
    let (mut acc, mut bad) = (vec![0f32; 2 * reference.w * reference.h], 0);
    for (i, (s, pm)) in sources.iter().zip(pairs).enumerate() {
        let (sd, b) = sanitize_depth(&s.depth);
        bad += b;
        let source = DepthGrid {
            depth: &sd,
            w: s.width,
            h: s.height,
        };
        cpu::reproject(pm, params, reference, source, i == 0, &mut acc);
    }
    (acc, bad)
}

/// The reference's depth averaged with the depths of the source views that agree with it
/// (the geometric check of the fusion with `params`; pixels no source confirms keep their
/// own depth), on the host. Normals fitted to this map share the other views' evidence, so
/// two views' normals of one surface agree far more often than those of single-view depths.
pub fn consensus_depth(reference: &DepthView, sources: &[&DepthView], params: &FusionParams) -> Result<Vec<f32>> {
    reference.check_depth()?;
    let (w, h) = (reference.width, reference.height);
    let rc = CameraF64::new(&reference.camera, &reference.name)?;
    let (depth, _) = sanitize_depth(&reference.depth);
    let pairs = sources
        .iter()
        .map(|s| {
            s.check_depth()?;
            Ok(PairMatrices::new(&rc, &CameraF64::new(&s.camera, &s.name)?))
        })
        .collect::<Result<Vec<_>>>()?;
    let (acc, _) = accumulate_cpu(params, &pairs, DepthGrid { depth: &depth, w, h }, sources);
    let hw = w * h;
    Ok((0..hw)
        .map(|p| {
            let d = reference.depth[p];
            if sources.is_empty() || !d.is_finite() || d <= 0.0 {
                d
            } else {
                (acc[hw + p] + d) / (acc[p] + 1.0)
            }
        })
        .collect())
}

/// The kernels' arithmetic in plain Rust, on sanitised inputs.
pub mod cpu {
    use super::matrices::PairMatrices;
    use super::{DepthGrid, FusionParams};

    const INVALID_BELOW: f32 = -1.0e37;

    fn dot3(r: &[f32; 4], q: [f32; 3]) -> f32 {
        r[0] * q[0] + r[1] * q[1] + r[2] * q[2]
    }

    /// OpenCV `remap` bilinear with a constant-0 border; `None` when an inside tap is invalid.
    pub fn sample(src: &[f32], sw: usize, sh: usize, u: f32, v: f32) -> Option<f32> {
        if !(u > -1.0 && u < sw as f32 && v > -1.0 && v < sh as f32) {
            return Some(0.0);
        }
        let (x0, y0) = (u.floor(), v.floor());
        let (fx, fy) = (u - x0, v - y0);
        let (ix, iy) = (x0 as i64, y0 as i64);
        let mut s = 0f32;
        let mut bad = false;
        for k in 0..4 {
            let (xi, yi) = (ix + (k & 1), iy + (k >> 1));
            if xi >= 0 && xi < sw as i64 && yi >= 0 && yi < sh as i64 {
                let val = src[yi as usize * sw + xi as usize];
                bad |= val < INVALID_BELOW;
                let wx = if k & 1 == 1 { fx } else { 1.0 - fx };
                let wy = if k >> 1 == 1 { fy } else { 1.0 - fy };
                s += wx * wy * val;
            }
        }
        (!bad).then_some(s)
    }

    /// `fuse_reproject.wgsl`: adds one source view to the `[2, h, w]` accumulators.
    pub fn reproject(pm: &PairMatrices, params: &FusionParams, reference: DepthGrid, source: DepthGrid, first: bool, acc: &mut [f32]) {
        let DepthGrid { depth, w, h } = reference;
        let DepthGrid { depth: src, w: sw, h: sh } = source;
        let (geo_pixel, geo_depth) = (params.geo_pixel, params.geo_depth);
        let hw = w * h;
        for p in 0..hw {
            let (mut n, mut sum) = if first { (0.0, 0.0) } else { (acc[p], acc[hw + p]) };
            let d = depth[p];
            if d != 0.0 && d > INVALID_BELOW {
                let (x, y) = ((p % w) as f32, (p / w) as f32);
                let q = [x, y, 1.0];
                let t = &pm.to_src;
                let pj = [0, 1, 2].map(|i| d * dot3(&t[i], q) + t[i][3]);
                if pj[2] != 0.0 {
                    let (u, v) = (pj[0] / pj[2], pj[1] / pj[2]);
                    if let Some(s) = sample(src, sw, sh, u, v) {
                        let r = [u, v, 1.0];
                        let dre = s * dot3(&pm.back_z, r) + pm.back_z[3];
                        let f = &pm.to_ref;
                        let k = [0, 1, 2].map(|i| s * dot3(&f[i], r) + f[i][3]);
                        if k[2] != 0.0 {
                            let (dx, dy) = (k[0] / k[2] - x, k[1] / k[2] - y);
                            let dist = (dx * dx + dy * dy).sqrt();
                            let rel_ok = d < 0.0 || (dre - d).abs() / d.abs() < geo_depth;
                            if dist < geo_pixel && rel_ok {
                                n += 1.0;
                                sum += dre;
                            }
                        }
                    }
                }
            }
            acc[p] = n;
            acc[hw + p] = sum;
        }
    }

    /// `fuse_final.wgsl`: `(x, y, z, ±(n + 1))` per pixel, positive where kept.
    pub fn finalize(to_world: &[[f32; 4]; 3], params: &FusionParams, reference: DepthGrid, conf: &[f32], acc: Option<&[f32]>) -> Vec<f32> {
        let DepthGrid { depth, w, h } = reference;
        let (photo, geo_views) = (params.photo, params.geo_views);
        let hw = w * h;
        let mut out = vec![0f32; 4 * hw];
        for p in 0..hw {
            let d = depth[p];
            let (n, sum) = acc.map(|a| (a[p], a[hw + p])).unwrap_or((0.0, 0.0));
            let keep = d > INVALID_BELOW && conf[p] > photo && n >= geo_views as f32;
            let avg = (sum + d) / (n + 1.0);
            let q = [(p % w) as f32, (p / w) as f32, 1.0];
            let o = &mut out[4 * p..4 * p + 4];
            if keep {
                for i in 0..3 {
                    o[i] = avg * dot3(&to_world[i], q) + to_world[i][3];
                }
            }
            o[3] = if keep { n + 1.0 } else { -(n + 1.0) };
        }
        out
    }
}
