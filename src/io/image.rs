//! Image loading, OpenCV-compatible bilinear resizing, network input conversion and
//! PNG output (including false-colour previews of depth / confidence maps).

use std::path::Path;

use ::image::ImageEncoder;

use crate::error::{Error, Result};
use crate::io::atomic::write_atomic;
use crate::tensor::HostTensor;

/// An 8-bit RGB image, row-major, interleaved (HWC, channel order R, G, B).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    /// A black image.
    pub fn new(width: usize, height: usize) -> Self {
        RgbImage {
            width,
            height,
            data: vec![0; width * height * 3],
        }
    }
    /// `[r, g, b]` at column `x`, row `y`, or `None` outside the image.
    pub fn pixel(&self, x: usize, y: usize) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = (y * self.width + x) * 3;
        let p = self.data.get(i..i + 3)?;
        Some([p[0], p[1], p[2]])
    }
}

/// Decode an image file (format detected from its content) to 8-bit RGB.
/// Grey or RGBA images are converted (alpha dropped); 16-bit images are reduced to 8 bits.
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    let reader = ::image::ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?;
    if reader.format().is_none() {
        return Err(Error::format(path, None, "not a recognised image format (expected PNG or JPEG)"));
    }
    let img = reader
        .decode()
        .map_err(|e| Error::format(path, None, format!("cannot decode image: {e}")))?;
    let rgb = img.to_rgb8();
    let (w, h) = rgb.dimensions();
    Ok(RgbImage {
        width: w as usize,
        height: h as usize,
        data: rgb.into_raw(),
    })
}

const COEF_BITS: u32 = 11;
const COEF_SCALE: f32 = (1 << COEF_BITS) as f32;

/// One axis of OpenCV's INTER_LINEAR set-up: per destination index the two source
/// indices and the fractional weight of the second. `clamp_weights` mirrors the
/// horizontal pass (weights set to (1, 0) at the borders); the vertical pass keeps
/// the weights and clips the row indices.
fn linear_positions(src_len: usize, dst_len: usize, clamp_weights: bool) -> Vec<(usize, usize, f32)> {
    let scale = src_len as f64 / dst_len as f64;
    let last = src_len as i64 - 1;
    (0..dst_len)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut s = f.floor() as i64;
            let mut frac = f - s as f32;
            if clamp_weights {
                if s < 0 {
                    s = 0;
                    frac = 0.0;
                }
                if s >= last {
                    s = last;
                    frac = 0.0;
                }
            }
            (s.clamp(0, last) as usize, (s + 1).clamp(0, last) as usize, frac)
        })
        .collect()
}

/// [`linear_positions`] with OpenCV's 11-bit fixed-point weights.
fn linear_taps(src_len: usize, dst_len: usize, clamp_weights: bool) -> Vec<(usize, usize, i32, i32)> {
    linear_positions(src_len, dst_len, clamp_weights)
        .into_iter()
        .map(|(i0, i1, frac)| {
            let w0 = ((1.0 - frac) * COEF_SCALE).round_ties_even() as i32;
            let w1 = (frac * COEF_SCALE).round_ties_even() as i32;
            (i0, i1, w0, w1)
        })
        .collect()
}

/// Resize like OpenCV's `cv2.resize(img, (new_w, new_h), interpolation=cv2.INTER_LINEAR)` on
/// uint8 images: half-pixel centres, borders clamped, 11-bit fixed-point weights in each
/// direction, the vertical pass rounded the way OpenCV's SIMD path does (and its scalar
/// tail), and OpenCV's switch to the 2×2 box average for an exact factor-2 reduction.
///
/// A zero-sized target gives an empty image; an empty source gives a black image.
pub fn resize_linear_cv(src: &RgbImage, new_w: usize, new_h: usize) -> RgbImage {
    let (sw, sh) = (src.width, src.height);
    if new_w == 0 || new_h == 0 {
        return RgbImage {
            width: new_w,
            height: new_h,
            data: Vec::new(),
        };
    }
    if sw == 0 || sh == 0 || src.data.len() != sw * sh * CN {
        return RgbImage::new(new_w, new_h);
    }
    if (sw, sh) == (new_w, new_h) {
        return src.clone();
    }
    if sw == 2 * new_w && sh == 2 * new_h {
        // OpenCV replaces INTER_LINEAR by its fast INTER_AREA path for an exact ×2 reduction.
        return halve_box(src);
    }
    resize_fixed_point(src, new_w, new_h)
}

/// Channels of an [`RgbImage`] pixel.
const CN: usize = 3;

/// Row `y` of `img` (all channels).
fn image_row(img: &RgbImage, y: usize) -> &[u8] {
    &img.data[y * img.width * CN..(y + 1) * img.width * CN]
}

/// The 2×2 box average of an image of even size, rounded to nearest (OpenCV's INTER_AREA ×2).
fn halve_box(src: &RgbImage) -> RgbImage {
    let (new_w, new_h) = (src.width / 2, src.height / 2);
    let mut out = RgbImage::new(new_w, new_h);
    for y in 0..new_h {
        let (r0, r1) = (image_row(src, 2 * y), image_row(src, 2 * y + 1));
        let dst = &mut out.data[y * new_w * CN..(y + 1) * new_w * CN];
        for x in 0..new_w {
            for c in 0..CN {
                let a = 2 * x * CN + c;
                let s = r0[a] as u32 + r0[a + CN] as u32 + r1[a] as u32 + r1[a + CN] as u32;
                dst[x * CN + c] = ((s + 2) >> 2) as u8;
            }
        }
    }
    out
}

/// Horizontal pass of one source row into 32-bit fixed point (scale 2^11).
fn horizontal_pass(row: &[u8], xt: &[(usize, usize, i32, i32)], buf: &mut Vec<i32>) {
    buf.clear();
    for &(i0, i1, a0, a1) in xt {
        for c in 0..CN {
            buf.push(row[i0 * CN + c] as i32 * a0 + row[i1 * CN + c] as i32 * a1);
        }
    }
}

/// Where OpenCV's vectorised vertical pass ends in a row of `width` bytes: it covers whole
/// 16-byte blocks, then 8-byte blocks while strictly inside the row; the rest uses the
/// exact scalar formula.
fn simd_end(width: usize) -> usize {
    let mut end = 0;
    while end + 16 <= width {
        end += 16;
    }
    while end + 8 < width {
        end += 8;
    }
    end
}

/// Vertical pass: blends two horizontally filtered rows with weights `b0`, `b1` into `dst`.
fn vertical_pass(buf0: &[i32], buf1: &[i32], (b0, b1): (i32, i32), simd_end: usize, dst: &mut [u8]) {
    for (x, d) in dst.iter_mut().enumerate() {
        let (s0, s1) = (buf0[x], buf1[x]);
        let v = if x < simd_end {
            let m0 = ((s0 >> 4) * b0) >> 16;
            let m1 = ((s1 >> 4) * b1) >> 16;
            ((m0 + m1 + 2) >> 2) as i64
        } else {
            (s0 as i64 * b0 as i64 + s1 as i64 * b1 as i64 + (1 << 21)) >> 22
        };
        *d = v.clamp(0, 255) as u8;
    }
}

/// The general bilinear resize in 11-bit fixed point, each source row filtered
/// horizontally once (the two rows in use are kept).
fn resize_fixed_point(src: &RgbImage, new_w: usize, new_h: usize) -> RgbImage {
    let xt = linear_taps(src.width, new_w, true);
    let yt = linear_taps(src.height, new_h, false);
    let width = new_w * CN;
    let simd_end = simd_end(width);
    let mut out = RgbImage::new(new_w, new_h);
    let (mut buf0, mut buf1) = (Vec::with_capacity(width), Vec::with_capacity(width));
    let mut cached: (usize, usize) = (usize::MAX, usize::MAX);
    for (dy, &(y0, y1, b0, b1)) in yt.iter().enumerate() {
        if cached.0 != y0 {
            if cached.1 == y0 {
                std::mem::swap(&mut buf0, &mut buf1);
                cached.1 = usize::MAX;
            } else {
                horizontal_pass(image_row(src, y0), &xt, &mut buf0);
            }
            cached.0 = y0;
        }
        if cached.1 != y1 {
            horizontal_pass(image_row(src, y1), &xt, &mut buf1);
            cached.1 = y1;
        }
        let dst = &mut out.data[dy * width..(dy + 1) * width];
        vertical_pass(&buf0, &buf1, (b0, b1), simd_end, dst);
    }
    out
}

/// `value / 255` per byte, HWC order kept (what `np.array(img, np.float32) / 255.` gives).
pub fn to_hwc_f32(img: &RgbImage) -> Vec<f32> {
    img.data.iter().map(|&v| v as f32 / 255.0).collect()
}

/// HWC float data with `cn` channels to a `[cn, h, w]` tensor. Missing values read as 0.
pub fn hwc_to_chw(data: &[f32], w: usize, h: usize, cn: usize) -> HostTensor {
    let n = w * h;
    let mut out = vec![0f32; cn * n];
    for (i, px) in data.chunks_exact(cn.max(1)).take(n).enumerate() {
        for (c, &v) in px.iter().enumerate() {
            out[c * n + i] = v;
        }
    }
    HostTensor {
        shape: vec![cn, h, w],
        data: out,
    }
}

/// OpenCV `cv2.resize(..., interpolation=cv2.INTER_LINEAR)` on a float32 HWC image with `cn`
/// channels: float weights from the same half-pixel set-up as the uint8 path, horizontal
/// then vertical pass, and, as OpenCV does, the 2×2 box mean `((a+b)+(c+d))·0.25` for an
/// exact factor-2 reduction. (PatchmatchNet resizes the image after dividing by 255, so this
/// is the path that reproduces its network input.)
///
/// A zero-sized target gives an empty vector; a source whose length is not `w·h·cn` gives zeros.
pub fn resize_linear_cv_f32(src: &[f32], w: usize, h: usize, cn: usize, new_w: usize, new_h: usize) -> Vec<f32> {
    let out_len = new_w * new_h * cn;
    if out_len == 0 {
        return Vec::new();
    }
    if w == 0 || h == 0 || src.len() != w * h * cn {
        return vec![0.0; out_len];
    }
    if (w, h) == (new_w, new_h) {
        return src.to_vec();
    }
    let row = |y: usize| &src[y * w * cn..(y + 1) * w * cn];
    let mut out = vec![0f32; out_len];
    if w == 2 * new_w && h == 2 * new_h {
        for y in 0..new_h {
            let (r0, r1) = (row(2 * y), row(2 * y + 1));
            let dst = &mut out[y * new_w * cn..(y + 1) * new_w * cn];
            for x in 0..new_w {
                for c in 0..cn {
                    let a = 2 * x * cn + c;
                    dst[x * cn + c] = ((r0[a] + r0[a + cn]) + (r1[a] + r1[a + cn])) * 0.25;
                }
            }
        }
        return out;
    }
    let taps = |src_len: usize, dst_len: usize, clamp_weights: bool| -> Vec<(usize, usize, f32, f32)> {
        linear_positions(src_len, dst_len, clamp_weights)
            .into_iter()
            .map(|(i0, i1, frac)| (i0, i1, 1.0 - frac, frac))
            .collect()
    };
    let xt = taps(w, new_w, true);
    let yt = taps(h, new_h, false);
    let width = new_w * cn;
    let hpass = |y: usize, buf: &mut Vec<f32>| {
        let r = row(y);
        buf.clear();
        for &(i0, i1, a0, a1) in &xt {
            for c in 0..cn {
                buf.push(r[i0 * cn + c] * a0 + r[i1 * cn + c] * a1);
            }
        }
    };
    let (mut b0v, mut b1v) = (Vec::with_capacity(width), Vec::with_capacity(width));
    for (dy, &(y0, y1, b0, b1)) in yt.iter().enumerate() {
        hpass(y0, &mut b0v);
        hpass(y1, &mut b1v);
        let dst = &mut out[dy * width..(dy + 1) * width];
        for x in 0..width {
            dst[x] = b0v[x] * b0 + b1v[x] * b1;
        }
    }
    out
}

/// Network input: `[3, H, W]` float32 in `[0, 1]` (`value / 255`, RGB, no mean/std).
pub fn to_chw_f32(img: &RgbImage) -> HostTensor {
    let (w, h) = (img.width, img.height);
    let n = w * h;
    let mut data = vec![0f32; 3 * n];
    for (i, px) in img.data.chunks_exact(3).take(n).enumerate() {
        for c in 0..3 {
            data[c * n + i] = px[c] as f32 / 255.0;
        }
    }
    HostTensor {
        shape: vec![3, h, w],
        data,
    }
}

fn encode_png(path: &Path, width: usize, height: usize, pixels: &[u8], colour: ::image::ExtendedColorType, cn: usize) -> Result<Vec<u8>> {
    let (Ok(w32), Ok(h32)) = (u32::try_from(width), u32::try_from(height)) else {
        return Err(Error::format(path, None, format!("image size {width}x{height} too large for PNG")));
    };
    if width == 0 || height == 0 || width.checked_mul(height).and_then(|n| n.checked_mul(cn)) != Some(pixels.len()) {
        return Err(Error::format(
            path,
            None,
            format!(
                "cannot write PNG: {width}x{height}x{cn} needs {} bytes, got {}",
                width.saturating_mul(height).saturating_mul(cn),
                pixels.len()
            ),
        ));
    }
    let mut buf = Vec::new();
    ::image::codecs::png::PngEncoder::new(&mut buf)
        .write_image(pixels, w32, h32, colour)
        .map_err(|e| Error::format(path, None, format!("PNG encoding failed: {e}")))?;
    Ok(buf)
}

/// Write an 8-bit RGB (HWC) PNG atomically.
pub fn write_png_atomic(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<()> {
    let bytes = encode_png(path, width, height, rgb, ::image::ExtendedColorType::Rgb8, 3)?;
    write_atomic(path, &bytes)
}

/// Write an 8-bit greyscale PNG atomically (masks).
pub fn write_gray_png_atomic(path: &Path, width: usize, height: usize, gray: &[u8]) -> Result<()> {
    let bytes = encode_png(path, width, height, gray, ::image::ExtendedColorType::L8, 1)?;
    write_atomic(path, &bytes)
}

/// Anchor colours of the preview colormap (dark violet → blue → teal → green → yellow),
/// equally spaced, interpolated linearly in sRGB.
const MAP: [[f32; 3]; 9] = [
    [68.0, 1.0, 84.0],
    [71.0, 45.0, 123.0],
    [59.0, 82.0, 139.0],
    [44.0, 114.0, 142.0],
    [33.0, 145.0, 140.0],
    [40.0, 174.0, 128.0],
    [94.0, 201.0, 98.0],
    [170.0, 220.0, 50.0],
    [253.0, 231.0, 37.0],
];

fn map_colour(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0) * (MAP.len() - 1) as f32;
    let i = (t.floor() as usize).min(MAP.len() - 2);
    let f = t - i as f32;
    let (a, b) = (MAP[i], MAP[i + 1]);
    [0, 1, 2].map(|c| (a[c] + (b[c] - a[c]) * f).round().clamp(0.0, 255.0) as u8)
}

/// False-colour RGB (HWC, `w*h*3` bytes) of a scalar map: `lo` → dark violet, `hi` → yellow,
/// values outside clamped. Non-finite values (and positions beyond `values`) are black;
/// if `lo`/`hi` are not finite with `hi > lo`, every pixel is black.
pub fn colourise(values: &[f32], w: usize, h: usize, lo: f32, hi: f32) -> Vec<u8> {
    let n = w.saturating_mul(h);
    let mut out = vec![0u8; n.saturating_mul(3)];
    if !(lo.is_finite() && hi.is_finite() && hi > lo) {
        return out;
    }
    let inv = 1.0 / (hi - lo);
    for (px, &v) in out.chunks_exact_mut(3).zip(values.iter()) {
        if v.is_finite() {
            px.copy_from_slice(&map_colour((v - lo) * inv));
        }
    }
    out
}

/// Smallest and largest finite value, if any (a convenient default range for previews).
pub fn finite_range(values: &[f32]) -> Option<(f32, f32)> {
    values.iter().filter(|v| v.is_finite()).fold(None, |acc, &v| match acc {
        None => Some((v, v)),
        Some((a, b)) => Some((a.min(v), b.max(v))),
    })
}

/// Colourise a scalar map (see [`colourise`]) and write it as an RGB PNG atomically.
pub fn write_preview_png(path: &Path, values: &[f32], w: usize, h: usize, lo: f32, hi: f32) -> Result<()> {
    if w.checked_mul(h) != Some(values.len()) {
        return Err(Error::format(
            path,
            None,
            format!("preview: {w}x{h} map needs {} values, got {}", w.saturating_mul(h), values.len()),
        ));
    }
    write_png_atomic(path, w, h, &colourise(values, w, h, lo, hi))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: usize, h: usize) -> RgbImage {
        let mut img = RgbImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) * 3;
                img.data[i] = (x * 255 / (w - 1).max(1)) as u8;
                img.data[i + 1] = (y * 255 / (h - 1).max(1)) as u8;
                img.data[i + 2] = ((x * 37 + y * 91) % 256) as u8;
            }
        }
        img
    }

    #[test]
    fn resize_identity_constant_and_box() {
        let g = gradient(17, 9);
        assert_eq!(resize_linear_cv(&g, 17, 9), g);
        let mut c = RgbImage::new(10, 6);
        c.data.iter_mut().for_each(|v| *v = 200);
        for (w, h) in [(3, 2), (23, 13), (7, 11)] {
            let r = resize_linear_cv(&c, w, h);
            assert_eq!(r.data.len(), w * h * 3);
            assert!(r.data.iter().all(|&v| v == 200), "constant image must stay constant at {w}x{h}");
        }
        // factor-2 reduction = rounded 2x2 average
        let mut s = RgbImage::new(2, 2);
        s.data = vec![0, 0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 1];
        let r = resize_linear_cv(&s, 1, 1);
        assert_eq!(r.data, vec![1, 1, 1]); // (2+2)/4 = 1, (2+2)/4, (3+2)>>2 = 1
    }

    #[test]
    fn resize_upscale_matches_float_bilinear_within_one() {
        let g = gradient(13, 7);
        let (nw, nh) = (29, 19);
        let r = resize_linear_cv(&g, nw, nh);
        let mut maxd = 0f32;
        for y in 0..nh {
            for x in 0..nw {
                let fx = (((x as f32 + 0.5) * 13.0 / nw as f32) - 0.5).clamp(0.0, 12.0);
                let fy = (((y as f32 + 0.5) * 7.0 / nh as f32) - 0.5).clamp(0.0, 6.0);
                let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
                let (x1, y1) = ((x0 + 1).min(12), (y0 + 1).min(6));
                let (ax, ay) = (fx - x0 as f32, fy - y0 as f32);
                for c in 0..3 {
                    let p = |xx: usize, yy: usize| g.data[(yy * 13 + xx) * 3 + c] as f32;
                    let v = (1.0 - ay) * ((1.0 - ax) * p(x0, y0) + ax * p(x1, y0)) + ay * ((1.0 - ax) * p(x0, y1) + ax * p(x1, y1));
                    maxd = maxd.max((v - r.data[(y * nw + x) * 3 + c] as f32).abs());
                }
            }
        }
        println!("upscale 13x7 -> 29x19: max |fixed-point - float| = {maxd}");
        assert!(maxd <= 1.0, "{maxd}");
    }

    #[test]
    fn chw_conversion() {
        let g = gradient(4, 3);
        let t = to_chw_f32(&g);
        assert_eq!(t.shape, vec![3, 3, 4]);
        assert_eq!(t.data[5], g.data[5 * 3] as f32 / 255.0);
        assert_eq!(t.data[2 * 12 + 11], g.data[11 * 3 + 2] as f32 / 255.0);
    }

    #[test]
    fn colourise_and_png() {
        let vals = [0.0, 0.5, 1.0, f32::NAN, f32::INFINITY, 2.0];
        let c = colourise(&vals, 3, 2, 0.0, 1.0);
        assert_eq!(c.len(), 18);
        assert_eq!(&c[0..3], &[68, 1, 84]);
        assert_eq!(&c[6..9], &[253, 231, 37]);
        assert_eq!(&c[9..15], &[0; 6]);
        assert_eq!(&c[15..18], &[253, 231, 37]);
        assert!(colourise(&vals, 3, 2, 1.0, 1.0).iter().all(|&v| v == 0));
        // luminance increases monotonically along the map
        let lum = |t: f32| {
            let p = map_colour(t);
            0.2126 * p[0] as f32 + 0.7152 * p[1] as f32 + 0.0722 * p[2] as f32
        };
        for i in 0..100 {
            assert!(lum((i + 1) as f32 / 100.0) >= lum(i as f32 / 100.0) - 0.5);
        }
        assert_eq!(finite_range(&vals), Some((0.0, 2.0)));

        let dir = std::env::temp_dir().join(format!("ddlmvs_png_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("prev.png");
        write_preview_png(&p, &vals, 3, 2, 0.0, 1.0).unwrap();
        let back = load_rgb(&p).unwrap();
        assert_eq!((back.width, back.height), (3, 2));
        assert_eq!(back.data, c);
        assert!(write_preview_png(&p, &vals, 4, 2, 0.0, 1.0).is_err());
        let junk = dir.join("junk.png");
        std::fs::write(&junk, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let e = load_rgb(&junk).unwrap_err().to_string();
        println!("{e}");
        assert!(e.contains("junk.png"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
