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
//! conversions). The output is produced in 64 × 64 tiles so a tile's source
//! footprint stays in cache, and in each row segment the run of positions
//! whose taps all lie inside the frame (an interval, p being affine) skips
//! the edge clamping. That interior run is where the time goes. With AVX2
//! (detected at run time) it is done 8 output pixels at a time: gathers for
//! one channel, one 128-bit load per tap and pixel for 3 and 4, and for 3 and
//! 4 channels a prefetch of the taps a few rows ahead, because the diagonal
//! walk through a large frame defeats the hardware prefetchers. Without
//! AVX2, one-channel bilinear goes in chunks the compiler vectorises and the
//! rest pixel by pixel. Every path computes each sample with the operations,
//! in the order, of the one-pixel kernels (no fused multiply-add), so the
//! plane does not depend on the CPU. Samples that fall outside the frame take
//! the nearest edge pixel (clamp to edge).
//!
//! Cost (issue 2, `benches/build.rs`, one core): the taps themselves bound
//! it. One-channel bilinear needs 4 scattered loads per pixel against a
//! copy's one streamed load; its 4 gathers per 8 pixels alone cost about 4×
//! a copy of the same pixels on the benchmark machine, so bilinear stays near
//! 10× `crop_copy` for one channel at 256² (3–3.5× for 3 channels at 704²).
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
        self.position_with(cos, sin, u, v)
    }

    /// [`Self::source_position`] with (cos R, sin R) already evaluated.
    fn position_with(&self, cos: f64, sin: f64, u: f64, v: f64) -> [f64; 2] {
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
    back_rotate_with(src, rot, method, out, Isa::best())
}

/// [`back_rotate`] with the interior loops of `isa`.
fn back_rotate_with(
    src: &ImageF32,
    rot: &BackRotation,
    method: Resample,
    out: &mut [f32],
    isa: Isa,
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
        1 => dispatch::<1>(src, rot, method, out, isa),
        3 => dispatch::<3>(src, rot, method, out, isa),
        4 => dispatch::<4>(src, rot, method, out, isa),
        _ => dispatch::<0>(src, rot, method, out, isa),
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

/// Which instructions run the interior spans. `Avx2` is only ever built by
/// [`Isa::best`] (or a test) after the CPU was found to have AVX2.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Isa {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

impl Isa {
    /// The fastest set this CPU runs. `is_x86_feature_detected!` caches its
    /// answer, so this is a load and a test after the first call.
    fn best() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            return Isa::Avx2;
        }
        Isa::Portable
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
pub(crate) fn catmull_rom(t: f32) -> [f32; 4] {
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
    /// The method this kernel implements.
    const METHOD: Resample;
    /// Smallest position whose taps are all inside.
    const LO: f64;
    /// Largest position whose taps are all inside is `max − HI`.
    const HI: f64;
    /// The taps of a position lie in columns `origin(x) + TAP_LO ..=
    /// origin(x) + TAP_HI`, and likewise for rows.
    const TAP_LO: i64;
    const TAP_HI: i64;
    /// The origin pixel coordinate of a position (floor, or round for
    /// nearest); monotone in the position.
    fn origin(p: Fx) -> i64;
    fn sample<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize);
    fn sample_inside<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize);
}

struct Nearest;
struct Bilinear;
struct Bicubic;

impl Kernel for Nearest {
    const METHOD: Resample = Resample::Nearest;
    // Rounding: positions in [−0.5, max + 0.5) pick a pixel inside.
    const LO: f64 = 0.0;
    const HI: f64 = -0.5;
    const TAP_LO: i64 = 0;
    const TAP_HI: i64 = 0;

    #[inline(always)]
    fn origin(p: Fx) -> i64 {
        // Round half up, so a position exactly between two pixels is deterministic.
        p.wrapping_add(FX_HALF) >> 32
    }

    #[inline(always)]
    fn sample<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize) {
        let ch = if C == 0 { ch } else { C };
        let a = img.row(Self::origin(y)) + img.col(Self::origin(x));
        out[..ch].copy_from_slice(&img.data[a..a + ch]);
    }

    #[inline(always)]
    fn sample_inside<const C: usize>(img: &Src<'_>, x: Fx, y: Fx, out: &mut [f32], ch: usize) {
        let ch = if C == 0 { ch } else { C };
        let a = Self::origin(y) as usize * img.stride + Self::origin(x) as usize * ch;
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
    const METHOD: Resample = Resample::Bilinear;
    const LO: f64 = 0.0;
    const HI: f64 = 1.0;
    const TAP_LO: i64 = 0;
    const TAP_HI: i64 = 1;

    #[inline(always)]
    fn origin(p: Fx) -> i64 {
        p >> 32
    }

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
    const METHOD: Resample = Resample::Bicubic;
    const LO: f64 = 1.0;
    const HI: f64 = 2.0;
    const TAP_LO: i64 = -1;
    const TAP_HI: i64 = 2;

    #[inline(always)]
    fn origin(p: Fx) -> i64 {
        p >> 32
    }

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

fn dispatch<const C: usize>(
    src: &ImageF32,
    rot: &BackRotation,
    method: Resample,
    out: &mut [f32],
    isa: Isa,
) {
    match method {
        Resample::Nearest => rows::<C, Nearest>(src, rot, out, isa),
        Resample::Bilinear => rows::<C, Bilinear>(src, rot, out, isa),
        Resample::Bicubic => rows::<C, Bicubic>(src, rot, out, isa),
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

/// Consecutive sample positions along a row: pixel i of the span is at
/// (x + i·sx, y + i·sy), 32.32 fixed point.
#[derive(Debug, Clone, Copy)]
struct Span {
    x: Fx,
    y: Fx,
    sx: Fx,
    sy: Fx,
    /// Number of pixels.
    n: usize,
}

impl Span {
    /// Position of pixel `i`. Wrapping: absurd centres saturate in
    /// [`to_fx`], and then the positions are nonsense (clamped to the edge)
    /// rather than a panic.
    #[inline(always)]
    fn at(&self, i: usize) -> (Fx, Fx) {
        let i = i as Fx;
        (
            self.x.wrapping_add(i.wrapping_mul(self.sx)),
            self.y.wrapping_add(i.wrapping_mul(self.sy)),
        )
    }

    /// The sub-span of pixels `a..b`.
    fn sub(&self, a: usize, b: usize) -> Span {
        let (x, y) = self.at(a);
        Span {
            x,
            y,
            n: b - a,
            ..*self
        }
    }
}

/// Inclusive column and row ranges `([c0, c1], [r0, r1])` of all taps of
/// the pixels `s..e` (e > s) of `sp`. Exact: the fixed-point positions are
/// affine in the pixel index, so their origins are monotone and the extremes
/// lie at the two ends.
#[inline(always)]
fn taps_range<K: Kernel>(sp: &Span, s: usize, e: usize) -> ([i64; 2], [i64; 2]) {
    let (x0, y0) = sp.at(s);
    let (x1, y1) = sp.at(e - 1);
    let (ox0, ox1) = (K::origin(x0), K::origin(x1));
    let (oy0, oy1) = (K::origin(y0), K::origin(y1));
    (
        [ox0.min(ox1) + K::TAP_LO, ox0.max(ox1) + K::TAP_HI],
        [oy0.min(oy1) + K::TAP_LO, oy0.max(oy1) + K::TAP_HI],
    )
}

impl Src<'_> {
    /// Whether the tap ranges of [`taps_range`] lie inside the image.
    #[inline(always)]
    fn holds(&self, (cols, rows): ([i64; 2], [i64; 2])) -> bool {
        cols[0] >= 0 && cols[1] <= self.xmax && rows[0] >= 0 && rows[1] <= self.ymax
    }
}

/// The interior loops chosen for one call, with what they precompute.
#[allow(
    clippy::large_enum_variant,
    reason = "one per call, on the stack; boxing would allocate per plane"
)]
#[derive(Clone, Copy)]
enum Accel {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2(avx2::Steps),
}

impl Accel {
    fn new(isa: Isa, sx: Fx, sy: Fx) -> Self {
        match isa {
            Isa::Portable => Accel::Portable,
            // SAFETY: `Isa::Avx2` exists only where AVX2 was detected.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => Accel::Avx2(unsafe { avx2::Steps::new(sx, sy) }),
        }
    }
}

/// Sample the interior span `sp` (every tap inside the image, as computed by
/// [`rows`]) into `out` (`sp.n` pixels): the chunked loops take what they
/// can, the one-pixel kernel the rest.
#[inline(always)]
fn interior<const C: usize, K: Kernel>(
    img: &Src<'_>,
    sp: Span,
    out: &mut [f32],
    ch: usize,
    accel: &Accel,
) {
    let done = if matches!(C, 1 | 3 | 4) {
        match accel {
            Accel::Portable => portable::span::<C, K>(img, sp, out),
            // SAFETY: `Accel::Avx2` is only built for a CPU with AVX2.
            #[cfg(target_arch = "x86_64")]
            Accel::Avx2(steps) => unsafe { avx2::span::<C, K>(img, sp, out, steps) },
        }
    } else {
        0
    };
    for (i, px) in out.chunks_exact_mut(ch).enumerate().skip(done) {
        let (x, y) = sp.at(i);
        K::sample_inside::<C>(img, x, y, px, ch);
    }
}

/// The positions of one row of the plane and which of its pixels have all
/// taps inside the image.
#[derive(Debug, Clone, Copy)]
struct Row {
    span: Span,
    inside: (usize, usize),
}

/// The positions of row v of the plane, as the kernels step them.
fn row_span(rot: &BackRotation, (cos, sin): (f64, f64), v: usize, width: usize) -> Span {
    let [x0, y0] = rot.position_with(cos, sin, 0.0, v as f64);
    Span {
        x: to_fx(x0),
        y: to_fx(y0),
        sx: to_fx(cos),
        sy: to_fx(-sin),
        n: width,
    }
}

/// The tiled row loop: p(u, v) = p(0, v) + u·(cos R, −sin R). In each row
/// segment the positions whose taps all fall inside the image (an interval,
/// since p is affine in u) skip the edge clamping. Row starts and interior
/// ranges are computed once per row for the whole width; stepping from u = 0
/// in fixed point drifts by at most u·2⁻³³ px (2·10⁻⁶ px at u = 16k), far
/// below the interior margin and any visible effect.
#[inline(always)]
fn rows<const C: usize, K: Kernel>(src: &ImageF32, rot: &BackRotation, out: &mut [f32], isa: Isa) {
    let img = Src::new(src);
    let ch = if C == 0 { img.ch } else { C };
    let (cos, sin) = rot.cos_sin();
    let accel = Accel::new(isa, to_fx(cos), to_fx(-sin));
    let (width, height) = (rot.roi_px[2] as usize, rot.roi_px[3] as usize);
    let (xlo, xhi) = (
        K::LO + INSIDE_MARGIN,
        img.xmax as f64 - K::HI - INSIDE_MARGIN,
    );
    let (ylo, yhi) = (
        K::LO + INSIDE_MARGIN,
        img.ymax as f64 - K::HI - INSIDE_MARGIN,
    );
    let empty = Row {
        span: row_span(rot, (cos, sin), 0, width),
        inside: (0, 0),
    };
    let mut band = [empty; TILE];
    for v0 in (0..height).step_by(TILE) {
        let v1 = (v0 + TILE).min(height);
        for (r, v) in band.iter_mut().zip(v0..v1) {
            let [x0, y0] = rot.position_with(cos, sin, 0.0, v as f64);
            let (xa, xb) = affine_range(x0, cos, xlo, xhi, width);
            let (ya, yb) = affine_range(y0, -sin, ylo, yhi, width);
            let a = xa.max(ya);
            *r = Row {
                span: row_span(rot, (cos, sin), v, width),
                inside: (a, xb.min(yb).max(a)),
            };
        }
        for u0 in (0..width).step_by(TILE) {
            let n = TILE.min(width - u0);
            for (r, v) in band.iter().zip(v0..v1) {
                let sp = r.span.sub(u0, u0 + n);
                let a = r.inside.0.clamp(u0, u0 + n) - u0;
                let b = r.inside.1.clamp(u0, u0 + n) - u0;
                let start = (v * width + u0) * ch;
                let seg = &mut out[start..start + n * ch];
                let (head, rest) = seg.split_at_mut(a * ch);
                let (mid, tail) = rest.split_at_mut((b - a) * ch);
                for (i, px) in head.chunks_exact_mut(ch).enumerate() {
                    let (x, y) = sp.at(i);
                    K::sample::<C>(&img, x, y, px, ch);
                }
                interior::<C, K>(&img, sp.sub(a, b), mid, ch, &accel);
                for (i, px) in tail.chunks_exact_mut(ch).enumerate() {
                    let (x, y) = sp.at(b + i);
                    K::sample::<C>(&img, x, y, px, ch);
                }
            }
        }
    }
}

/// The interior spans without target-specific instructions. One-channel
/// bilinear goes in chunks of 8 pixels: first their offsets and fractions,
/// then the taps, then the arithmetic, each a loop over the 8 lanes that the
/// compiler can vectorise (about 10% faster than the one-pixel loop). For 3
/// and 4 channels the one-pixel kernel's loop over the channels already
/// vectorises, and the chunked form measured slower; nearest and bicubic
/// keep their one-pixel loop too.
mod portable {
    use super::{Bilinear, Kernel, Resample, Span, Src, split, taps_range};

    /// Lanes per chunk.
    const L: usize = 8;

    /// Pixels of `out` done, from the start (the caller does the rest).
    #[inline(always)]
    pub(super) fn span<const C: usize, K: Kernel>(
        img: &Src<'_>,
        sp: Span,
        out: &mut [f32],
    ) -> usize {
        match K::METHOD {
            Resample::Bilinear if C == 1 => bilinear_mono(img, sp, out),
            _ => 0,
        }
    }

    #[inline(always)]
    fn bilinear_mono(img: &Src<'_>, sp: Span, out: &mut [f32]) -> usize {
        let m = sp.n / L * L;
        // Every tap of the chunks inside the image, checked exactly on the
        // fixed-point positions themselves (not only by the float interior
        // range): this is what makes the unchecked reads below sound.
        if m == 0 || img.ch != 1 || !img.holds(taps_range::<Bilinear>(&sp, 0, m)) {
            return 0;
        }
        let (d, s) = (img.data, img.stride);
        for (j, dst) in out.chunks_exact_mut(L).take(m / L).enumerate() {
            let mut off = [0usize; L];
            let mut tx = [0f32; L];
            let mut ty = [0f32; L];
            for l in 0..L {
                let (x, y) = sp.at(j * L + l);
                let (ix, fx) = split(x);
                let (iy, fy) = split(y);
                off[l] = iy as usize * s + ix as usize;
                tx[l] = fx;
                ty[l] = fy;
            }
            let mut p = [[0f32; L]; 4];
            for l in 0..L {
                let o = off[l];
                // SAFETY: the taps (ix..=ix + 1, iy..=iy + 1) of every
                // position of the chunk lie inside the image (checked above),
                // so o + s + 1 ≤ ymax·s + xmax < len.
                unsafe {
                    p[0][l] = *d.get_unchecked(o);
                    p[1][l] = *d.get_unchecked(o + 1);
                    p[2][l] = *d.get_unchecked(o + s);
                    p[3][l] = *d.get_unchecked(o + s + 1);
                }
            }
            for (l, v) in dst.iter_mut().enumerate() {
                // The operations and order of `Bilinear::sample_inside`.
                let t = p[0][l] + tx[l] * (p[1][l] - p[0][l]);
                let b = p[2][l] + tx[l] * (p[3][l] - p[2][l]);
                *v = t + ty[l] * (b - t);
            }
        }
        m
    }
}

/// The interior spans with AVX2, 8 output pixels per chunk. Lanes hold the
/// exact 32.32 positions of the scalar path as two 32-bit words, so floors,
/// fractions and every sample come out bit for bit as in the one-pixel
/// kernels. One channel gathers its taps (bilinear: the two taps of a row
/// as one 64-bit element); 3 and 4 channels load each tap pixel as one
/// 128-bit vector, two pixels per 256-bit register. Before reading anything
/// a span checks, on the fixed-point positions themselves, that every read
/// lies inside the image.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Bicubic, Bilinear, Fx, Kernel, Nearest, Resample, Span, Src, taps_range};
    use std::arch::x86_64::*;

    /// One coordinate of the lane positions: the ramp l·step (l = 0..8) and
    /// the advance by 8 steps, each as low words and high words + 1 (the
    /// form [`add_fx`] takes).
    #[derive(Clone, Copy)]
    struct Axis {
        ramp_lo: __m256i,
        ramp_hi1: __m256i,
        adv_lo: __m256i,
        adv_hi1: __m256i,
    }

    /// Per-call constants of the lane positions.
    #[derive(Clone, Copy)]
    pub(super) struct Steps {
        x: Axis,
        y: Axis,
        /// Frame displacement (columns, rows) of AHEAD plane rows, rounded:
        /// a plane row is one step along (sin R, cos R) = (−sy, sx).
        ahead: (isize, isize),
    }

    impl Steps {
        /// # Safety
        /// The CPU has AVX2.
        #[target_feature(enable = "avx2")]
        pub(super) unsafe fn new(sx: Fx, sy: Fx) -> Self {
            let d = AHEAD as f64 / super::FX_ONE;
            Steps {
                x: axis(sx),
                y: axis(sy),
                ahead: (
                    (-(sy as f64) * d).round() as isize,
                    (sx as f64 * d).round() as isize,
                ),
            }
        }
    }

    #[target_feature(enable = "avx2")]
    fn axis(step: Fx) -> Axis {
        let ramp: [Fx; 8] = std::array::from_fn(|l| (l as Fx).wrapping_mul(step));
        let lo = ramp.map(|r| r as u32 as i32);
        let hi1 = ramp.map(|r| ((r >> 32) as i32).wrapping_add(1));
        let adv = step.wrapping_mul(8);
        Axis {
            ramp_lo: load8(&lo),
            ramp_hi1: load8(&hi1),
            adv_lo: _mm256_set1_epi32(adv as u32 as i32),
            adv_hi1: _mm256_set1_epi32(((adv >> 32) as i32).wrapping_add(1)),
        }
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn load8(a: &[i32; 8]) -> __m256i {
        // SAFETY: reads the 32 bytes of `a`.
        unsafe { _mm256_loadu_si256(a.as_ptr().cast()) }
    }

    /// Eight 32.32 positions: low words (unsigned) and high words (the
    /// floor, wrapping; only differences of in-image values are used).
    #[derive(Clone, Copy)]
    struct Lanes {
        lo: __m256i,
        hi: __m256i,
    }

    /// a + b with b as (low words, high words + 1). The low words add
    /// modulo 2³² and carried iff their sum is below b's low word
    /// (unsigned), i.e. iff min(sum, b_lo) ≠ b_lo; that compare is −1 where
    /// nothing carried, which takes the + 1 back.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn add_fx(a_lo: __m256i, a_hi: __m256i, b_lo: __m256i, b_hi1: __m256i) -> Lanes {
        let lo = _mm256_add_epi32(a_lo, b_lo);
        let no_carry = _mm256_cmpeq_epi32(_mm256_min_epu32(lo, b_lo), b_lo);
        let hi = _mm256_add_epi32(_mm256_add_epi32(a_hi, b_hi1), no_carry);
        Lanes { lo, hi }
    }

    /// The positions start + l·step, l = 0..8.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn lanes(start: Fx, a: &Axis) -> Lanes {
        let lo = _mm256_set1_epi32(start as u32 as i32);
        let hi = _mm256_set1_epi32((start >> 32) as i32);
        add_fx(lo, hi, a.ramp_lo, a.ramp_hi1)
    }

    /// The same lanes 8 pixels further on.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn advance(p: Lanes, a: &Axis) -> Lanes {
        add_fx(p.lo, p.hi, a.adv_lo, a.adv_hi1)
    }

    /// The fraction of `split`: the top 24 bits of the low word.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn frac(p: Lanes) -> __m256 {
        let top = _mm256_cvtepi32_ps(_mm256_srli_epi32::<8>(p.lo));
        _mm256_mul_ps(top, _mm256_set1_ps(1.0 / (1u32 << 24) as f32))
    }

    /// The origin of `Nearest` ((p + ½) >> 32): the high word, plus one
    /// where the low word is at least ½ (its sign bit).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn round(p: Lanes) -> __m256i {
        _mm256_sub_epi32(p.hi, _mm256_srai_epi32::<31>(p.lo))
    }

    /// `catmull_rom` on 8 lanes, the same operations in the same order.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn catmull_rom8(t: __m256) -> [__m256; 4] {
        let c = _mm256_set1_ps;
        let (t2, h) = (_mm256_mul_ps(t, t), c(0.5));
        let t3 = _mm256_mul_ps(t2, t);
        let neg_t3 = _mm256_xor_ps(t3, c(-0.0));
        [
            _mm256_mul_ps(
                h,
                _mm256_sub_ps(_mm256_add_ps(neg_t3, _mm256_mul_ps(c(2.0), t2)), t),
            ),
            _mm256_mul_ps(
                h,
                _mm256_add_ps(
                    _mm256_sub_ps(_mm256_mul_ps(c(3.0), t3), _mm256_mul_ps(c(5.0), t2)),
                    c(2.0),
                ),
            ),
            _mm256_mul_ps(
                h,
                _mm256_add_ps(
                    _mm256_add_ps(_mm256_mul_ps(c(-3.0), t3), _mm256_mul_ps(c(4.0), t2)),
                    t,
                ),
            ),
            _mm256_mul_ps(h, _mm256_sub_ps(t3, t2)),
        ]
    }

    /// What the chunks of one span read: `base` is the first sample of the
    /// top tap row `r0`; all offsets from it are below `rows · stride`,
    /// which fits in an i32.
    struct Frame {
        base: *const f32,
        /// The smallest origin row (r0 − TAP_LO), for relative rows.
        origin_row0: __m256i,
        stride: __m256i,
        stride_px: usize,
        /// Three channels read one sample past each tap pixel (128-bit
        /// loads); that can leave the image only at its very last pixel.
        risky: bool,
        /// Offset, in samples, of the same tap AHEAD plane rows further on.
        ahead: isize,
    }

    impl Frame {
        /// Offsets from `base` of the first tap (origin + TAP_LO in both
        /// axes) of each lane.
        #[inline]
        #[target_feature(enable = "avx2")]
        fn offsets<const C: usize, K: Kernel>(&self, col: __m256i, row: __m256i) -> __m256i {
            let rel = _mm256_sub_epi32(row, self.origin_row0);
            let r = _mm256_mullo_epi32(rel, self.stride);
            let col = if K::TAP_LO == 0 {
                col
            } else {
                _mm256_add_epi32(col, _mm256_set1_epi32(K::TAP_LO as i32))
            };
            let c = match C {
                1 => col,
                3 => _mm256_add_epi32(col, _mm256_slli_epi32::<1>(col)),
                4 => _mm256_slli_epi32::<2>(col),
                _ => _mm256_mullo_epi32(col, _mm256_set1_epi32(C as i32)),
            };
            _mm256_add_epi32(r, c)
        }
    }

    /// Plane rows between a chunk and the one whose taps it prefetches.
    const AHEAD: usize = 4;

    /// Ask for the cache lines of the first taps of the pixels AHEAD plane
    /// rows further on: the walk through the frame is diagonal, which the
    /// hardware prefetchers do not follow, and on frames larger than the
    /// cache waiting for each new line in turn dominates multi-channel
    /// planes. A hint only: it never faults and may point anywhere.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn prefetch_ahead(fr: &Frame, idx: &[usize; 8]) {
        for &i in idx {
            let p = fr.base.wrapping_add(i).wrapping_offset(fr.ahead);
            _mm_prefetch::<_MM_HINT_T0>(p.cast());
        }
    }

    /// Whether 128-bit loads at the tap pixels of `range` read past the end
    /// of a 3-channel image (the sample after the last tap pixel).
    fn overreads(img: &Src<'_>, (cols, rows): ([i64; 2], [i64; 2])) -> bool {
        rows[1] as usize * img.stride + (cols[1] as usize + 1) * 3 >= img.data.len()
    }

    /// The frame of `sp`, or None where a tap would leave the image (never,
    /// for spans from `rows`) or the offsets would not fit an i32.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn frame<const C: usize, K: Kernel>(img: &Src<'_>, sp: &Span, st: &Steps) -> Option<Frame> {
        let range = taps_range::<K>(sp, 0, sp.n);
        if !img.holds(range) {
            return None;
        }
        let (_, [r0, r1]) = range;
        let rows = (r1 - r0 + 1) as usize;
        if rows.checked_mul(img.stride)? > i32::MAX as usize {
            return None;
        }
        Some(Frame {
            // SAFETY: 0 ≤ r0 ≤ ymax, so the row starts inside the data.
            base: unsafe { img.data.as_ptr().add(r0 as usize * img.stride) },
            origin_row0: _mm256_set1_epi32((r0 - K::TAP_LO) as i32),
            stride: _mm256_set1_epi32(img.stride as i32),
            stride_px: img.stride,
            risky: C == 3 && overreads(img, range),
            ahead: st.ahead.1 * img.stride as isize + st.ahead.0 * C as isize,
        })
    }

    /// Sample the interior span `sp` into `out`; returns how many pixels,
    /// from the start, are done (all of them unless the span is shorter than
    /// a chunk, has an unsupported channel count, or comes near the last
    /// pixel of a 3-channel image). Chunks are consecutive from pixel 0, and
    /// a last chunk ends at `sp.n`, overlapping its predecessor where `sp.n`
    /// is not a multiple of 8 (it writes the same values again).
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn span<const C: usize, K: Kernel>(
        img: &Src<'_>,
        sp: Span,
        out: &mut [f32],
        st: &Steps,
    ) -> usize {
        if !matches!(C, 1 | 3 | 4) || sp.n < 8 || out.len() < sp.n * C {
            return 0;
        }
        let Some(fr) = frame::<C, K>(img, &sp, st) else {
            return 0;
        };
        let full = sp.n / 8;
        let chunks = full + usize::from(!sp.n.is_multiple_of(8));
        let (mut px, mut py) = (lanes(sp.x, &st.x), lanes(sp.y, &st.y));
        let mut done = 0;
        for j in 0..chunks {
            let s = if j < full { 8 * j } else { sp.n - 8 };
            if j == full {
                let (x, y) = sp.at(s);
                (px, py) = (lanes(x, &st.x), lanes(y, &st.y));
            }
            if fr.risky && overreads(img, taps_range::<K>(&sp, s, s + 8)) {
                return done;
            }
            let last = s + 8 == sp.n;
            // SAFETY: s + 8 ≤ sp.n and out holds sp.n·C samples; the chunk
            // functions write pixels s..s + 8 and, for 3 channels and not
            // `last`, the first sample of pixel s + 8 (< sp.n). Their reads
            // are inside the image: `frame` checked every tap of the span,
            // and the extra sample of 3 channels was checked just above.
            unsafe {
                let o = out.as_mut_ptr().add(s * C);
                match K::METHOD {
                    Resample::Nearest => nearest::<C>(&fr, px, py, o, last),
                    Resample::Bilinear => bilinear::<C>(&fr, px, py, o, last),
                    Resample::Bicubic => bicubic::<C>(&fr, px, py, o, last),
                }
            }
            done = s + 8;
            (px, py) = (advance(px, &st.x), advance(py, &st.y));
        }
        done
    }

    /// Store the pixel in lanes 0..C of `v` at `o`: all 4 lanes (for 3
    /// channels the 4th lands on the next pixel's first sample, which is
    /// written after), or exactly 3 where `last`.
    ///
    /// # Safety
    /// `o` is valid for 4 samples, or for C where `last`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn store_px<const C: usize>(o: *mut f32, v: __m128, last: bool) {
        // SAFETY: the caller's.
        unsafe {
            if C == 3 && last {
                _mm_maskstore_ps(o, _mm_setr_epi32(-1, -1, -1, 0), v);
            } else {
                _mm_storeu_ps(o, v);
            }
        }
    }

    /// Store two pixels, lanes 0..C and 4..4 + C of `v`, at `o`.
    ///
    /// # Safety
    /// As [`store_px`], for 2·C samples (+ 1 for 3 channels unless `last`).
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn store_pair<const C: usize>(o: *mut f32, v: __m256, last: bool) {
        // SAFETY: the caller's.
        unsafe {
            if C == 4 {
                _mm256_storeu_ps(o, v);
            } else {
                _mm_storeu_ps(o, _mm256_castps256_ps128(v));
                store_px::<C>(o.add(C), _mm256_extractf128_ps::<1>(v), last);
            }
        }
    }

    /// Lane offsets as an array, for per-pixel loads.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn to_array(v: __m256i) -> [usize; 8] {
        let mut a = [0i32; 8];
        // SAFETY: writes the 32 bytes of `a`.
        unsafe { _mm256_storeu_si256(a.as_mut_ptr().cast(), v) };
        // Offsets are non-negative (relative rows and columns are).
        a.map(|o| o as usize)
    }

    /// Lanes (q, q, q, q, q + 1, …) of `v`: the values of pixels q and q + 1,
    /// each across one 128-bit half.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn pair_lanes(v: __m256, q: i32) -> __m256 {
        let (a, b) = (2 * q, 2 * q + 1);
        _mm256_permutevar8x32_ps(v, _mm256_setr_epi32(a, a, a, a, b, b, b, b))
    }

    /// # Safety
    /// As for the calls in [`span`].
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn nearest<const C: usize>(fr: &Frame, px: Lanes, py: Lanes, o: *mut f32, last: bool) {
        let off = fr.offsets::<C, Nearest>(round(px), round(py));
        // SAFETY: reads at tap pixels inside the image (the caller's), writes
        // as documented in `span`.
        unsafe {
            if C == 1 {
                _mm256_storeu_ps(o, _mm256_i32gather_ps::<4>(fr.base, off));
            } else {
                let idx = to_array(off);
                prefetch_ahead(fr, &idx);
                for (l, &i) in idx.iter().enumerate() {
                    let v = _mm_loadu_ps(fr.base.add(i));
                    store_px::<C>(o.add(l * C), v, last && l == 7);
                }
            }
        }
    }

    /// # Safety
    /// As for the calls in [`span`].
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn bilinear<const C: usize>(fr: &Frame, px: Lanes, py: Lanes, o: *mut f32, last: bool) {
        let off = fr.offsets::<C, Bilinear>(px.hi, py.hi);
        let (tx, ty) = (frac(px), frac(py));
        // The operations and order of `Bilinear::sample_inside`.
        let lerp = |a: __m256, b: __m256, t: __m256| {
            _mm256_add_ps(a, _mm256_mul_ps(t, _mm256_sub_ps(b, a)))
        };
        // SAFETY: reads at tap pixels inside the image (the caller's), writes
        // as documented in `span`.
        unsafe {
            if C == 1 {
                // The two taps of a row are adjacent: one 64-bit element.
                // Lanes are gathered in the order 0 1 4 5 | 2 3 6 7, so the
                // even/odd shuffles below give the taps in lane order.
                let perm = _mm256_setr_epi32(0, 1, 4, 5, 2, 3, 6, 7);
                let perm = _mm256_permutevar8x32_epi32(off, perm);
                let (a, b) = (
                    _mm256_castsi256_si128(perm),
                    _mm256_extracti128_si256::<1>(perm),
                );
                let s = _mm_set1_epi32(fr.stride_px as i32);
                let base = fr.base.cast::<f64>();
                let top_a = _mm256_castpd_ps(_mm256_i32gather_pd::<4>(base, a));
                let top_b = _mm256_castpd_ps(_mm256_i32gather_pd::<4>(base, b));
                let bot_a = _mm256_castpd_ps(_mm256_i32gather_pd::<4>(base, _mm_add_epi32(a, s)));
                let bot_b = _mm256_castpd_ps(_mm256_i32gather_pd::<4>(base, _mm_add_epi32(b, s)));
                let p00 = _mm256_shuffle_ps::<0x88>(top_a, top_b);
                let p01 = _mm256_shuffle_ps::<0xdd>(top_a, top_b);
                let p10 = _mm256_shuffle_ps::<0x88>(bot_a, bot_b);
                let p11 = _mm256_shuffle_ps::<0xdd>(bot_a, bot_b);
                let (t, b) = (lerp(p00, p01, tx), lerp(p10, p11, tx));
                _mm256_storeu_ps(o, lerp(t, b, ty));
            } else {
                let idx = to_array(off);
                prefetch_ahead(fr, &idx);
                let s = fr.stride_px;
                for q in 0..4 {
                    let (a0, a1) = (fr.base.add(idx[2 * q]), fr.base.add(idx[2 * q + 1]));
                    let tl = _mm256_loadu2_m128(a1, a0);
                    let tr = _mm256_loadu2_m128(a1.add(C), a0.add(C));
                    let bl = _mm256_loadu2_m128(a1.add(s), a0.add(s));
                    let br = _mm256_loadu2_m128(a1.add(s + C), a0.add(s + C));
                    let (wx, wy) = (pair_lanes(tx, q as i32), pair_lanes(ty, q as i32));
                    let (t, b) = (lerp(tl, tr, wx), lerp(bl, br, wx));
                    store_pair::<C>(o.add(2 * q * C), lerp(t, b, wy), last && q == 3);
                }
            }
        }
    }

    /// # Safety
    /// As for the calls in [`span`].
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn bicubic<const C: usize>(fr: &Frame, px: Lanes, py: Lanes, o: *mut f32, last: bool) {
        let idx = to_array(fr.offsets::<C, Bicubic>(px.hi, py.hi));
        let (wx, wy) = (catmull_rom8(frac(px)), catmull_rom8(frac(py)));
        let s = fr.stride_px;
        // The operations and order of `Bicubic::sample_inside`: each tap row
        // summed from zero over the taps, the rows summed from zero.
        // SAFETY: reads at tap pixels inside the image (the caller's), writes
        // as documented in `span`.
        unsafe {
            if C == 1 {
                // Lanes are pixels: per tap row, the 4 taps of pixels l and
                // l + 4 in one register, transposed into one register per tap.
                let mut acc = _mm256_setzero_ps();
                for (j, &wyj) in wy.iter().enumerate() {
                    let row = |l: usize| {
                        _mm256_loadu2_m128(
                            fr.base.add(idx[l + 4] + j * s),
                            fr.base.add(idx[l] + j * s),
                        )
                    };
                    let (v0, v1, v2, v3) = (row(0), row(1), row(2), row(3));
                    let t0 = _mm256_castps_pd(_mm256_unpacklo_ps(v0, v1));
                    let t1 = _mm256_castps_pd(_mm256_unpackhi_ps(v0, v1));
                    let t2 = _mm256_castps_pd(_mm256_unpacklo_ps(v2, v3));
                    let t3 = _mm256_castps_pd(_mm256_unpackhi_ps(v2, v3));
                    let taps = [
                        _mm256_castpd_ps(_mm256_unpacklo_pd(t0, t2)),
                        _mm256_castpd_ps(_mm256_unpackhi_pd(t0, t2)),
                        _mm256_castpd_ps(_mm256_unpacklo_pd(t1, t3)),
                        _mm256_castpd_ps(_mm256_unpackhi_pd(t1, t3)),
                    ];
                    let mut line = _mm256_setzero_ps();
                    for (&w, &tap) in wx.iter().zip(&taps) {
                        line = _mm256_add_ps(line, _mm256_mul_ps(w, tap));
                    }
                    acc = _mm256_add_ps(acc, _mm256_mul_ps(wyj, line));
                }
                _mm256_storeu_ps(o, acc);
            } else {
                for q in 0..4 {
                    let (a0, a1) = (fr.base.add(idx[2 * q]), fr.base.add(idx[2 * q + 1]));
                    let mut acc = _mm256_setzero_ps();
                    for (j, &wyj) in wy.iter().enumerate() {
                        let mut line = _mm256_setzero_ps();
                        for (i, &wxi) in wx.iter().enumerate() {
                            let k = j * s + i * C;
                            let v = _mm256_loadu2_m128(a1.add(k), a0.add(k));
                            line = _mm256_add_ps(line, _mm256_mul_ps(pair_lanes(wxi, q as i32), v));
                        }
                        acc = _mm256_add_ps(acc, _mm256_mul_ps(pair_lanes(wyj, q as i32), line));
                    }
                    store_pair::<C>(o.add(2 * q * C), acc, last && q == 3);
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

    /// A deterministic pseudo-random stream (xorshift64*), for test inputs.
    struct Rng(u64);

    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
        }

        /// Uniform in [0, 1).
        fn unit(&mut self) -> f64 {
            (self.next() >> 11) as f64 / (1u64 << 53) as f64
        }

        fn below(&mut self, n: u32) -> u32 {
            (self.next() % u64::from(n)) as u32
        }
    }

    /// Every instruction set this CPU runs.
    fn isas() -> Vec<Isa> {
        let mut v = vec![Isa::Portable];
        if Isa::best() != Isa::Portable {
            v.push(Isa::best());
        }
        v
    }

    /// The plane computed one pixel at a time with the clamping kernels, at
    /// the same fixed-point positions the tiled loop steps.
    fn reference(img: &ImageF32, rot: &BackRotation, m: Resample) -> Vec<f32> {
        let src = Src::new(img);
        let ch = img.channels as usize;
        let (w, h) = (rot.roi_px[2] as usize, rot.roi_px[3] as usize);
        let mut out = vec![0.0; w * h * ch];
        for v in 0..h {
            let row = row_span(rot, rot.cos_sin(), v, w);
            for u in 0..w {
                let (x, y) = row.at(u);
                let px = &mut out[(v * w + u) * ch..][..ch];
                match m {
                    Resample::Nearest => Nearest::sample::<0>(&src, x, y, px, ch),
                    Resample::Bilinear => Bilinear::sample::<0>(&src, x, y, px, ch),
                    Resample::Bicubic => Bicubic::sample::<0>(&src, x, y, px, ch),
                }
            }
        }
        out
    }

    #[test]
    fn chunked_paths_match_one_pixel_kernels_exactly() {
        // Random sizes, angles, centres and ROIs, 1, 3 and 4 channels (2 for
        // the generic path); full-frame ROIs put interior spans against
        // every edge and the last pixel (the 3-channel over-read guard).
        // Every path does the one-pixel kernel's operations in its order, so
        // the results are equal, not merely close.
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        for case in 0..48 {
            let ch = [1u32, 3, 4, 2][case % 4];
            let (w, h) = (9 + rng.below(60), 9 + rng.below(50));
            let mut img = ImageF32::new(w, h, ch);
            for s in img.data.iter_mut() {
                *s = rng.unit() as f32;
            }
            let r = match case % 3 {
                0 => rng.unit() * 360.0,
                1 => rng.unit() * 4.0 - 2.0,
                _ => 90.0 * rng.below(4) as f64 + rng.unit() - 0.5,
            };
            let roi = if case % 2 == 0 {
                [0, 0, w, h]
            } else {
                let (x, y) = (rng.below(w / 2), rng.below(h / 2));
                [x, y, 1 + rng.below(w - x), 1 + rng.below(h - y)]
            };
            let rot = BackRotation {
                center_px: [
                    w as f64 * (0.3 + 0.4 * rng.unit()),
                    h as f64 * (0.3 + 0.4 * rng.unit()),
                ],
                rotary_deg: r,
                roi_px: roi,
            };
            let roi_w = roi[2] as usize;
            for m in METHODS {
                let want = reference(&img, &rot, m);
                for isa in isas() {
                    let mut got = vec![f32::NAN; rot.plane_len(ch)];
                    back_rotate_with(&img, &rot, m, &mut got, isa).unwrap();
                    if let Some(i) = (0..want.len()).find(|&i| got[i] != want[i]) {
                        let (px, k) = (i / ch as usize, i % ch as usize);
                        panic!(
                            "{isa:?} {m:?} case {case} ({w}x{h}x{ch}, R {r:.3}, roi {roi:?}) \
                             pixel ({}, {}) channel {k}: expected {}, got {}",
                            px % roi_w,
                            px / roi_w,
                            want[i],
                            got[i]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn chunked_paths_handle_the_bottom_right_corner() {
        // A slight turn about the centre keeps interior spans running into
        // the last pixel of the frame, where 128-bit loads of 3-channel
        // pixels would read one sample past the data.
        for (w, h) in [(40u32, 30u32), (17, 9), (64, 64)] {
            let mut img = ImageF32::new(w, h, 3);
            for (i, s) in img.data.iter_mut().enumerate() {
                *s = ((i * 7919) % 1009) as f32 / 1009.0;
            }
            for r in [0.3, -0.3, 0.01, 359.9] {
                let rot = BackRotation {
                    center_px: [w as f64 / 2.0, h as f64 / 2.0],
                    rotary_deg: r,
                    roi_px: [0, 0, w, h],
                };
                for m in METHODS {
                    let want = reference(&img, &rot, m);
                    for isa in isas() {
                        let mut got = vec![f32::NAN; want.len()];
                        back_rotate_with(&img, &rot, m, &mut got, isa).unwrap();
                        let bad = (0..want.len()).find(|&i| got[i] != want[i]);
                        assert!(
                            bad.is_none(),
                            "{isa:?} {m:?} {w}x{h} R {r}: sample {bad:?} differs"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn stepped_positions_stay_on_the_exact_ones() {
        // Rows are stepped in 32.32 fixed point from u = 0: across a 16k-px
        // row the drift from the f64 positions stays far below 1e-4 px.
        let rot = BackRotation {
            center_px: [8191.5, 8191.5],
            rotary_deg: 37.3,
            roi_px: [0, 0, 16384, 16384],
        };
        for v in [0usize, 8000, 16383] {
            let row = row_span(&rot, rot.cos_sin(), v, 16384);
            for u in [0usize, 1, 63, 1000, 8191, 16383] {
                let (x, y) = row.at(u);
                let [ex, ey] = rot.source_position(u as f64, v as f64);
                let err = (x as f64 / FX_ONE - ex)
                    .abs()
                    .max((y as f64 / FX_ONE - ey).abs());
                assert!(err < 1e-5, "pixel ({u}, {v}): position off by {err:e} px");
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
