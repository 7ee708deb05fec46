//! Back-rotation resampling (nearest, bilinear, Catmull-Rom bicubic).
//!
//! Why this exists: the turntable turns the part under a fixed camera, so each
//! raw frame shows the part rotated by its rotary angle R. To make every ABTF
//! plane show the part in one pose (the pose at R = 0) the builder resamples
//! each frame along the inverse of the turntable motion.
//!
//! Convention (DESIGN.md, contract): a part point seen at pixel q at rotary 0
//! is seen at rotary R at p = c + M(R)(q − c), M(R) = [[cos R, sin R],
//! [−sin R, cos R]] in pixel coordinates (y down), c the rotation centre. ABTF
//! pixel (u, v) is back-rotated pixel q = (roi_x + u, roi_y + v), so its value
//! is the raw frame sampled at p. Pixel (i, j) is centred at (i, j).
//!
//! Speed: p is affine in (u, v): along a row it advances by the first column
//! of M(R), (cos R, −sin R), so the inner loops step it, in 32.32 fixed
//! point (integer adds, shifts and masks instead of float-to-int
//! conversions). The kernels are generic over the channel count so the
//! common 1- and 3-channel cases compile to fixed-size loops; the output is
//! produced in 64 × 64 tiles so a tile's source footprint stays in cache;
//! and in each row segment the run of positions whose taps all lie inside
//! the frame (an interval, p being affine) skips the edge clamping. Samples
//! that fall outside the frame take the nearest edge pixel (clamp to edge).
//!
//! Exactness: for R a multiple of 90° the rotation uses exact 0/±1 entries, so
//! a rotation centre on the pixel lattice or on half-pixels maps pixel centres
//! to pixel centres and every method returns the raw samples unchanged. For
//! R = 0 the plane is a plain crop, done by [`crop_copy`].

use crate::image_buf::ImageF32;
use crate::lighting::wrap_deg;
pub use crate::profile::Resample;

/// Where the pixels of one ABTF plane lie in one raw frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackRotation {
    /// Rotation centre c in raw-frame pixels.
    pub center_px: [f64; 2],
    /// Turntable angle R of the frame, degrees.
    pub rotary_deg: f64,
    /// x, y, width, height of the ROI in back-rotated pixels.
    pub roi_px: [u32; 4],
}

/// A buffer or ROI that does not fit the image it is used with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ResampleError {
    #[error("output buffer holds {got} samples, the plane needs {expected}")]
    BufferLength { expected: usize, got: usize },
    #[error("roi {roi:?} does not lie inside the {width}x{height} image")]
    RoiOutside {
        roi: [u32; 4],
        width: u32,
        height: u32,
    },
    #[error("empty image or roi")]
    Empty,
}

impl BackRotation {
    /// (cos R, sin R), exact for multiples of 90°.
    pub fn cos_sin(&self) -> (f64, f64) {
        let r = wrap_deg(self.rotary_deg);
        // Exact entries keep quarter turns lossless (see module docs).
        match r {
            0.0 => (1.0, 0.0),
            90.0 => (0.0, 1.0),
            180.0 => (-1.0, 0.0),
            270.0 => (0.0, -1.0),
            _ => {
                let (s, c) = r.to_radians().sin_cos();
                (c, s)
            }
        }
    }

    /// True when the frame needs no rotation (R ≡ 0 mod 360).
    pub fn is_identity(&self) -> bool {
        wrap_deg(self.rotary_deg) == 0.0
    }

    /// Raw-frame position p of ABTF pixel (u, v): p = c + M(R)(q − c).
    pub fn source_position(&self, u: f64, v: f64) -> [f64; 2] {
        let (cos, sin) = self.cos_sin();
        let [cx, cy] = self.center_px;
        let dx = self.roi_px[0] as f64 + u - cx;
        let dy = self.roi_px[1] as f64 + v - cy;
        [cx + cos * dx + sin * dy, cy - sin * dx + cos * dy]
    }

    /// Number of samples of the plane for `channels` channels.
    pub fn plane_len(&self, channels: u32) -> usize {
        self.roi_px[2] as usize * self.roi_px[3] as usize * channels as usize
    }
}

/// Whether `roi` lies entirely inside a `width` × `height` image.
pub fn roi_inside(roi: [u32; 4], width: u32, height: u32) -> bool {
    let [x, y, w, h] = roi.map(u64::from);
    w > 0 && h > 0 && x + w <= u64::from(width) && y + h <= u64::from(height)
}

/// Copy the ROI of `src` into `out` (`roi_w × roi_h × channels`, interleaved).
/// The reference point for the cost of back-rotation: the same pixels, no
/// arithmetic.
pub fn crop_copy(src: &ImageF32, roi: [u32; 4], out: &mut [f32]) -> Result<(), ResampleError> {
    check_src(src)?;
    if !roi_inside(roi, src.width, src.height) {
        return Err(ResampleError::RoiOutside {
            roi,
            width: src.width,
            height: src.height,
        });
    }
    let ch = src.channels as usize;
    let [x0, y0, w, h] = roi.map(|a| a as usize);
    check_len(w * h * ch, out.len())?;
    let src_row = src.width as usize * ch;
    let row_len = w * ch;
    for (v, dst) in out.chunks_exact_mut(row_len).enumerate() {
        let start = (y0 + v) * src_row + x0 * ch;
        dst.copy_from_slice(&src.data[start..start + row_len]);
    }
    Ok(())
}

/// Back-rotate `src` into the ABTF plane `out` (`roi_w × roi_h × channels`,
/// interleaved, same channel count as `src`), sampling with `method`.
pub fn back_rotate(
    src: &ImageF32,
    rot: &BackRotation,
    method: Resample,
    out: &mut [f32],
) -> Result<(), ResampleError> {
    check_src(src)?;
    check_len(rot.plane_len(src.channels), out.len())?;
    if rot.roi_px[2] == 0 || rot.roi_px[3] == 0 {
        return Err(ResampleError::Empty);
    }
    if rot.is_identity() && roi_inside(rot.roi_px, src.width, src.height) {
        // p = q exactly, and every kernel reproduces samples at pixel centres.
        return crop_copy(src, rot.roi_px, out);
    }
    match src.channels {
        1 => dispatch::<1>(src, rot, method, out),
        3 => dispatch::<3>(src, rot, method, out),
        4 => dispatch::<4>(src, rot, method, out),
        _ => dispatch::<0>(src, rot, method, out),
    }
    Ok(())
}

/// Sample `src` at the (sub-pixel) position (x, y) into `out` (one pixel,
/// `channels` samples), clamping to the edge.
pub fn sample(src: &ImageF32, x: f64, y: f64, method: Resample, out: &mut [f32]) {
    let ch = src.channels as usize;
    if src.data.is_empty() || out.len() < ch {
        return;
    }
    let img = Src::new(src);
    let out = &mut out[..ch];
    match method {
        Resample::Nearest => Nearest::sample::<0>(&img, to_fx(x), to_fx(y), out, ch),
        Resample::Bilinear => Bilinear::sample::<0>(&img, to_fx(x), to_fx(y), out, ch),
        Resample::Bicubic => Bicubic::sample::<0>(&img, to_fx(x), to_fx(y), out, ch),
    }
}

fn check_src(src: &ImageF32) -> Result<(), ResampleError> {
    let len = src.pixel_count() * src.channels as usize;
    if len == 0 {
        return Err(ResampleError::Empty);
    }
    check_len(len, src.data.len())
}

fn check_len(expected: usize, got: usize) -> Result<(), ResampleError> {
    if expected == got {
        Ok(())
    } else {
        Err(ResampleError::BufferLength { expected, got })
    }
}

/// The source image seen by the kernels.
struct Src<'a> {
    data: &'a [f32],
    /// Samples per row.
    stride: usize,
    ch: usize,
    xmax: i64,
    ymax: i64,
}

impl<'a> Src<'a> {
    fn new(img: &'a ImageF32) -> Self {
        Self {
            data: &img.data,
            stride: img.width as usize * img.channels as usize,
            ch: img.channels as usize,
            xmax: img.width as i64 - 1,
            ymax: img.height as i64 - 1,
        }
    }

    /// Offset of the first sample of column `x`, clamped to the image.
    #[inline(always)]
    fn col(&self, x: i64) -> usize {
        x.clamp(0, self.xmax) as usize * self.ch
    }

    /// Offset of the first sample of row `y`, clamped to the image.
    #[inline(always)]
    fn row(&self, y: i64) -> usize {
        y.clamp(0, self.ymax) as usize * self.stride
    }
}

/// Sample positions in 32.32 fixed point. Stepping along a row is then an
/// exact integer add, and floor and fraction are a shift and a mask instead
/// of float-to-int conversions (which dominate a float version). 2⁻³² px of
/// resolution is far below any effect on the result; quarter-turn and
/// identity positions (integers and half-integers) are exact.
type Fx = i64;
const FX_ONE: f64 = (1u64 << 32) as f64;
const FX_HALF: Fx = 1 << 31;

/// A position in pixels to fixed point (saturating far outside any image).
fn to_fx(x: f64) -> Fx {
    (x * FX_ONE).round() as Fx
}

/// floor(x) and the fraction x − floor(x) (24 bits, exact in f32).
#[inline(always)]
fn split(x: Fx) -> (i64, f32) {
    (
        x >> 32,
        ((x as u32) >> 8) as f32 * (1.0 / (1u32 << 24) as f32),
    )
}

/// Catmull-Rom weights for the taps at −1, 0, 1, 2 around a fraction t ∈ [0, 1):
/// the cubic convolution kernel with a = −1/2 (Keys 1981). They sum to 1 and
/// give (0, 1, 0, 0) at t = 0.
#[inline(always)]
fn catmull_rom(t: f32) -> [f32; 4] {
    let t2 = t * t;
    let t3 = t2 * t;
    [
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    ]
}

/// One resampling kernel. `C` is the channel count known at compile time,
/// or 0 for "use `ch`". `sample` clamps every tap to the image; `sample_inside`
/// may assume all taps inside, which holds for positions in
/// [`LO`, `xmax − HI`] × [`LO`, `ymax − HI`] (`xmax = width − 1`).
trait Kernel {
    /// Smallest position whose taps are all inside.
    const LO: f64;
    /// Largest position whose taps are all inside is `max − HI`.
    const HI: f64;
    fn sample<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize);
    fn sample_inside<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize);
}

struct Nearest;
struct Bilinear;
struct Bicubic;

impl Kernel for Nearest {
    // Rounding: positions in [−0.5, max + 0.5) pick a pixel inside.
    const LO: f64 = 0.0;
    const HI: f64 = -0.5;

    #[inline(always)]
    fn sample<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize) {
        let ch = if C == 0 { ch } else { C };
        // Round half up, so a position exactly between two pixels is deterministic.
        let a = img.row((y + FX_HALF) >> 32) + img.col((x + FX_HALF) >> 32);
        out[..ch].copy_from_slice(&img.data[a..a + ch]);
    }

    #[inline(always)]
    fn sample_inside<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize) {
        let ch = if C == 0 { ch } else { C };
        let a = ((y + FX_HALF) >> 32) as usize * img.stride + ((x + FX_HALF) >> 32) as usize * ch;
        out[..ch].copy_from_slice(&img.data[a..a + ch]);
    }
}

#[inline(always)]
fn lerp4<const C: usize>(d: &[f32], a: [usize; 4], tx: f32, ty: f32, out: &mut [f32], ch: usize) {
    let (p00, p01) = (&d[a[0]..a[0] + ch], &d[a[1]..a[1] + ch]);
    let (p10, p11) = (&d[a[2]..a[2] + ch], &d[a[3]..a[3] + ch]);
    for k in 0..ch {
        let top = p00[k] + tx * (p01[k] - p00[k]);
        let bottom = p10[k] + tx * (p11[k] - p10[k]);
        out[k] = top + ty * (bottom - top);
    }
}

impl Kernel for Bilinear {
    const LO: f64 = 0.0;
    const HI: f64 = 1.0;

    #[inline(always)]
    fn sample<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize) {
        let ch = if C == 0 { ch } else { C };
        let (ix, tx) = split(x);
        let (iy, ty) = split(y);
        let (c0, c1) = (img.col(ix), img.col(ix + 1));
        let (r0, r1) = (img.row(iy), img.row(iy + 1));
        lerp4::<C>(
            img.data,
            [r0 + c0, r0 + c1, r1 + c0, r1 + c1],
            tx,
            ty,
            out,
            ch,
        );
    }

    #[inline(always)]
    fn sample_inside<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize) {
        let ch = if C == 0 { ch } else { C };
        let (ix, tx) = split(x);
        let (iy, ty) = split(y);
        // Inside, the two taps of a row are adjacent: one slice per row.
        let a = iy as usize * img.stride + ix as usize * ch;
        let top = &img.data[a..a + 2 * ch];
        let bottom = &img.data[a + img.stride..a + img.stride + 2 * ch];
        for k in 0..ch {
            let t = top[k] + tx * (top[ch + k] - top[k]);
            let b = bottom[k] + tx * (bottom[ch + k] - bottom[k]);
            out[k] = t + ty * (b - t);
        }
    }
}

/// Σ_j wy_j Σ_i wx_i · pixel(cols[i], rows[j]), summed in the same order for
/// every channel count (so the fixed-channel paths equal the generic one).
#[inline(always)]
fn cubic16(
    d: &[f32],
    rows: [usize; 4],
    cols: [usize; 4],
    wx: [f32; 4],
    wy: [f32; 4],
    out: &mut [f32],
    ch: usize,
) {
    if ch <= 4 {
        let mut acc = [0.0f32; 4];
        for (&r, &wyj) in rows.iter().zip(&wy) {
            let mut line = [0.0f32; 4];
            for (&c, &wxi) in cols.iter().zip(&wx) {
                let p = &d[r + c..r + c + ch];
                for k in 0..ch {
                    line[k] += wxi * p[k];
                }
            }
            for k in 0..ch {
                acc[k] += wyj * line[k];
            }
        }
        out[..ch].copy_from_slice(&acc[..ch]);
    } else {
        for (k, o) in out[..ch].iter_mut().enumerate() {
            let mut acc = 0.0f32;
            for (&r, &wyj) in rows.iter().zip(&wy) {
                let mut line = 0.0f32;
                for (&c, &wxi) in cols.iter().zip(&wx) {
                    line += wxi * d[r + c + k];
                }
                acc += wyj * line;
            }
            *o = acc;
        }
    }
}

impl Kernel for Bicubic {
    const LO: f64 = 1.0;
    const HI: f64 = 2.0;

    #[inline(always)]
    fn sample<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize) {
        let ch = if C == 0 { ch } else { C };
        let (ix, tx) = split(x);
        let (iy, ty) = split(y);
        let cols = [-1, 0, 1, 2].map(|o| img.col(ix + o));
        let rows = [-1, 0, 1, 2].map(|o| img.row(iy + o));
        cubic16(
            img.data,
            rows,
            cols,
            catmull_rom(tx),
            catmull_rom(ty),
            out,
            ch,
        );
    }

    #[inline(always)]
    fn sample_inside<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize) {
        let ch = if C == 0 { ch } else { C };
        let (ix, tx) = split(x);
        let (iy, ty) = split(y);
        let (wx, wy) = (catmull_rom(tx), catmull_rom(ty));
        // Inside, the four taps of a row are adjacent: one slice per row.
        let first = (iy as usize - 1) * img.stride + (ix as usize - 1) * ch;
        if ch <= 4 {
            let mut acc = [0.0f32; 4];
            for (j, &wyj) in wy.iter().enumerate() {
                let start = first + j * img.stride;
                let p = &img.data[start..start + 4 * ch];
                let mut line = [0.0f32; 4];
                for (i, &wxi) in wx.iter().enumerate() {
                    for k in 0..ch {
                        line[k] += wxi * p[i * ch + k];
                    }
                }
                for k in 0..ch {
                    acc[k] += wyj * line[k];
                }
            }
            out[..ch].copy_from_slice(&acc[..ch]);
        } else {
            let c = (ix as usize - 1) * ch;
            let r = (iy as usize - 1) * img.stride;
            let cols = [c, c + ch, c + 2 * ch, c + 3 * ch];
            let rows = [r, r + img.stride, r + 2 * img.stride, r + 3 * img.stride];
            cubic16(img.data, rows, cols, wx, wy, out, ch);
        }
    }
}

fn dispatch<const C: usize>(src: &ImageF32, rot: &BackRotation, method: Resample, out: &mut [f32]) {
    match method {
        Resample::Nearest => rows::<C, Nearest>(src, rot, out),
        Resample::Bilinear => rows::<C, Bilinear>(src, rot, out),
        Resample::Bicubic => rows::<C, Bicubic>(src, rot, out),
    }
}

/// Output tile edge: a tile's source footprint (a rotated square of about
/// this size) stays in cache while its rows are produced.
const TILE: usize = 64;
/// Safety margin (px) between the interior range and the edge, far above
/// the rounding error of the affine positions.
const INSIDE_MARGIN: f64 = 1e-3;

/// The integer range of t in [0, n) where lo ≤ a + b·t ≤ hi.
fn affine_range(a: f64, b: f64, lo: f64, hi: f64, n: usize) -> (usize, usize) {
    if lo > hi {
        return (0, 0);
    }
    if b.abs() < 1e-12 {
        return if (lo..=hi).contains(&a) {
            (0, n)
        } else {
            (0, 0)
        };
    }
    let (t0, t1) = {
        let (p, q) = ((lo - a) / b, (hi - a) / b);
        if p <= q { (p, q) } else { (q, p) }
    };
    let start = t0.ceil().clamp(0.0, n as f64) as usize;
    let end = (t1.floor() + 1.0).clamp(0.0, n as f64) as usize;
    (start, end.max(start))
}

/// The tiled row loop: p(u, v) = p(0, v) + u·(cos R, −sin R). In each row
/// segment the positions whose taps all fall inside the image (an interval,
/// since p is affine in u) skip the edge clamping.
#[inline(always)]
fn rows<const C: usize, K: Kernel>(src: &ImageF32, rot: &BackRotation, out: &mut [f32]) {
    let img = Src::new(src);
    let ch = if C == 0 { img.ch } else { C };
    let (cos, sin) = rot.cos_sin();
    let (step_x, step_y) = (to_fx(cos), to_fx(-sin));
    let (width, height) = (rot.roi_px[2] as usize, rot.roi_px[3] as usize);
    let (xlo, xhi) = (
        K::LO + INSIDE_MARGIN,
        img.xmax as f64 - K::HI - INSIDE_MARGIN,
    );
    let (ylo, yhi) = (
        K::LO + INSIDE_MARGIN,
        img.ymax as f64 - K::HI - INSIDE_MARGIN,
    );
    for v0 in (0..height).step_by(TILE) {
        for u0 in (0..width).step_by(TILE) {
            let n = TILE.min(width - u0);
            for v in v0..(v0 + TILE).min(height) {
                let [x0, y0] = rot.source_position(u0 as f64, v as f64);
                let (xa, xb) = affine_range(x0, cos, xlo, xhi, n);
                let (ya, yb) = affine_range(y0, -sin, ylo, yhi, n);
                let a = xa.max(ya);
                let b = xb.min(yb).max(a);
                let start = (v * width + u0) * ch;
                let seg = &mut out[start..start + n * ch];
                let (head, rest) = seg.split_at_mut(a * ch);
                let (mid, tail) = rest.split_at_mut((b - a) * ch);
                let (fx0, fy0) = (to_fx(x0), to_fx(y0));
                let at = |i: usize| (fx0 + i as Fx * step_x, fy0 + i as Fx * step_y);
                for (i, px) in head.chunks_exact_mut(ch).enumerate() {
                    let (x, y) = at(i);
                    K::sample::<C>(&img, x, y, px, ch);
                }
                for (i, px) in mid.chunks_exact_mut(ch).enumerate() {
                    let (x, y) = at(a + i);
                    K::sample_inside::<C>(&img, x, y, px, ch);
                }
                for (i, px) in tail.chunks_exact_mut(ch).enumerate() {
                    let (x, y) = at(b + i);
                    K::sample::<C>(&img, x, y, px, ch);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const METHODS: [Resample; 3] = [Resample::Nearest, Resample::Bilinear, Resample::Bicubic];

    /// A smooth test image: values are an affine function of (x, y) per channel.
    fn ramp(w: u32, h: u32, ch: u32) -> ImageF32 {
        let mut img = ImageF32::new(w, h, ch);
        for y in 0..h {
            for x in 0..w {
                let i = img.index(x, y);
                for k in 0..ch as usize {
                    img.data[i + k] = 0.01 * x as f32 + 0.02 * y as f32 + k as f32;
                }
            }
        }
        img
    }

    #[test]
    fn identity_is_exact_crop_for_every_method() {
        let img = ramp(9, 7, 3);
        let rot = BackRotation {
            center_px: [4.0, 3.0],
            rotary_deg: 360.0,
            roi_px: [2, 1, 5, 4],
        };
        for m in METHODS {
            let mut out = vec![0.0; rot.plane_len(3)];
            back_rotate(&img, &rot, m, &mut out).unwrap();
            for v in 0..4 {
                for u in 0..5 {
                    let got = &out[(v * 5 + u) * 3..][..3];
                    let want = img.pixel(2 + u as u32, 1 + v as u32);
                    assert_eq!(got, want, "{m:?} pixel ({u}, {v})");
                }
            }
        }
    }

    #[test]
    fn quarter_turns_are_lossless_permutations() {
        // Centre on half pixels (even size): quarter turns map centres to centres.
        let img = ramp(8, 8, 1);
        for r in [90.0, 180.0, 270.0, -90.0] {
            let rot = BackRotation {
                center_px: [3.5, 3.5],
                rotary_deg: r,
                roi_px: [0, 0, 8, 8],
            };
            for m in METHODS {
                let mut out = vec![0.0; 64];
                back_rotate(&img, &rot, m, &mut out).unwrap();
                for v in 0..8u32 {
                    for u in 0..8u32 {
                        let [x, y] = rot.source_position(u as f64, v as f64);
                        let want = img.pixel(x as u32, y as u32)[0];
                        let got = out[(v * 8 + u) as usize];
                        assert_eq!(got, want, "R={r} {m:?} pixel ({u}, {v})");
                    }
                }
            }
        }
    }

    #[test]
    fn rotation_is_counter_clockwise_on_screen() {
        // A point right of the centre at rotary 0 is seen above it at 90°.
        let rot = BackRotation {
            center_px: [10.0, 10.0],
            rotary_deg: 90.0,
            roi_px: [0, 0, 21, 21],
        };
        let [x, y] = rot.source_position(15.0, 10.0);
        assert!(
            (x - 10.0).abs() < 1e-12 && (y - 5.0).abs() < 1e-12,
            "got ({x}, {y})"
        );
    }

    #[test]
    fn bilinear_and_bicubic_reproduce_affine_ramps() {
        // Both kernels reproduce linear functions exactly (away from clamping).
        let img = ramp(40, 40, 3);
        let rot = BackRotation {
            center_px: [19.3, 20.1],
            rotary_deg: 33.0,
            roi_px: [12, 12, 16, 16],
        };
        for m in [Resample::Bilinear, Resample::Bicubic] {
            let mut out = vec![0.0; rot.plane_len(3)];
            back_rotate(&img, &rot, m, &mut out).unwrap();
            for v in 0..16 {
                for u in 0..16 {
                    let [x, y] = rot.source_position(u as f64, v as f64);
                    for k in 0..3 {
                        let want = (0.01 * x + 0.02 * y + k as f64) as f32;
                        let got = out[(v * 16 + u) * 3 + k];
                        assert!(
                            (got - want).abs() < 1e-4,
                            "{m:?} pixel ({u}, {v}) channel {k}: expected {want}, got {got}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn generic_channel_path_matches_fixed_paths() {
        // Two channels go through the dynamic path; compare with channel-wise
        // one-channel results.
        let img2 = {
            let mut im = ImageF32::new(13, 11, 2);
            for (i, s) in im.data.iter_mut().enumerate() {
                *s = ((i * 37) % 101) as f32 / 101.0;
            }
            im
        };
        let plane = |k: usize| ImageF32 {
            width: 13,
            height: 11,
            channels: 1,
            data: img2.data.iter().skip(k).step_by(2).copied().collect(),
        };
        let rot = BackRotation {
            center_px: [6.2, 5.1],
            rotary_deg: 17.0,
            roi_px: [1, 1, 10, 9],
        };
        for m in METHODS {
            let mut out2 = vec![0.0; rot.plane_len(2)];
            back_rotate(&img2, &rot, m, &mut out2).unwrap();
            for k in 0..2 {
                let mut out1 = vec![0.0; rot.plane_len(1)];
                back_rotate(&plane(k), &rot, m, &mut out1).unwrap();
                for (i, &a) in out1.iter().enumerate() {
                    let b = out2[i * 2 + k];
                    assert!(
                        (a - b).abs() < 1e-6,
                        "{m:?} sample {i} channel {k}: {a} vs {b}"
                    );
                }
            }
        }
    }

    #[test]
    fn interior_fast_path_matches_clamped_sampling() {
        // ROIs that cross the image edge at many angles: every plane pixel,
        // fast path or not, matches the clamped single-point sample.
        for ch in [1u32, 2, 3] {
            let mut img = ImageF32::new(23, 19, ch);
            for (i, v) in img.data.iter_mut().enumerate() {
                *v = ((i * 7919) % 1009) as f32 / 1009.0;
            }
            for r in [0.5, 10.0, 45.0, 90.0, 123.0, 180.0, 250.0, 300.0] {
                let rot = BackRotation {
                    center_px: [11.3, 9.0],
                    rotary_deg: r,
                    roi_px: [0, 0, 23, 19],
                };
                for m in METHODS {
                    let mut out = vec![0.0; rot.plane_len(ch)];
                    back_rotate(&img, &rot, m, &mut out).unwrap();
                    let mut one = vec![0.0; ch as usize];
                    for v in 0..19 {
                        for u in 0..23 {
                            let [x, y] = rot.source_position(u as f64, v as f64);
                            sample(&img, x, y, m, &mut one);
                            let got = &out[(v * 23 + u) * ch as usize..][..ch as usize];
                            // Equal up to the fixed-point rounding of the
                            // stepped position (2⁻³² px).
                            let close = got.iter().zip(&one).all(|(a, b)| (a - b).abs() <= 1e-6);
                            assert!(
                                close,
                                "{m:?} R {r} ch {ch} pixel ({u}, {v}): {got:?} vs {one:?}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn split_is_floor() {
        for x in [-2.5, -1.0, -0.25, 0.0, 0.75, 1.0, 3.999, 1e6 + 0.5] {
            let (i, t) = split(to_fx(x));
            assert_eq!(i as f64, x.floor(), "x = {x}");
            assert!((f64::from(t) - (x - x.floor())).abs() < 1e-6, "x = {x}");
        }
    }

    #[test]
    fn outside_samples_clamp_to_edge() {
        let img = ramp(4, 4, 1);
        for m in METHODS {
            let mut out = [0.0];
            sample(&img, -5.0, -7.0, m, &mut out);
            assert_eq!(out[0], img.pixel(0, 0)[0], "{m:?}");
            sample(&img, 10.0, 1.0, m, &mut out);
            assert!(
                (out[0] - img.pixel(3, 1)[0]).abs() < 1e-6,
                "{m:?}: {}",
                out[0]
            );
        }
    }

    #[test]
    fn catmull_rom_weights_sum_to_one() {
        for i in 0..=100 {
            let t = i as f32 / 100.0;
            let s: f32 = catmull_rom(t).iter().sum();
            assert!((s - 1.0).abs() < 1e-6, "t={t}: sum {s}");
        }
        assert_eq!(catmull_rom(0.0), [0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn bad_buffers_are_errors() {
        let img = ramp(4, 4, 1);
        let rot = BackRotation {
            center_px: [1.5, 1.5],
            rotary_deg: 10.0,
            roi_px: [0, 0, 4, 4],
        };
        let mut short = vec![0.0; 15];
        assert!(matches!(
            back_rotate(&img, &rot, Resample::Bilinear, &mut short),
            Err(ResampleError::BufferLength {
                expected: 16,
                got: 15
            })
        ));
        let mut out = vec![0.0; 25];
        assert!(matches!(
            crop_copy(&img, [0, 0, 5, 5], &mut out),
            Err(ResampleError::RoiOutside { .. })
        ));
    }
}
