//! A rigid warp computed once and applied to many planes.
//!
//! `compare` warps every plane of a part (480 at `default.toml`) with the
//! same transform. [`crate::inspect::warp_rigid_into`] recomputes the source
//! position, the clamps and the kernel weights of every pixel for every
//! plane; here they are computed once per comparison into a table of taps,
//! and each plane is a gather: four loads and three lerps per pixel and
//! channel for bilinear.
//!
//! The values are **bit-identical** to `warp_rigid_into` (same f64
//! positions, same f32 weights, same arithmetic order; tested), so the two
//! can be mixed, and [`crate::inspect::deviation::PointWarp`] (the second
//! pass of a comparison) reproduces them for nearest and bilinear.
//!
//! A warp is linear in the plane, so blending warped planes equals warping
//! the blend up to rounding; `compare` warps each part plane once and blends
//! the warped planes (the azimuth compensation), and its second pass blends
//! point-warped values in the same order.

use super::Rigid;
use super::deviation::PointWarp;
use crate::profile::Resample;
use crate::resample::catmull_rom;
use std::ops::Range;

/// One golden pixel's bilinear taps: sample pixel indices and weights.
#[derive(Debug, Clone, Copy, Default)]
struct Bilinear {
    a: u32,
    b: u32,
    c: u32,
    d: u32,
    tx: f32,
    ty: f32,
}

/// One golden pixel's bicubic taps: the 4 columns, the 4 row offsets
/// (row × width) and the separable weights.
#[derive(Debug, Clone, Copy, Default)]
struct Bicubic {
    cols: [u32; 4],
    rows: [u32; 4],
    wx: [f32; 4],
    wy: [f32; 4],
}

#[derive(Debug, Clone)]
enum Taps {
    Nearest(Vec<u32>),
    Bilinear(Vec<Bilinear>),
    Bicubic(Vec<Bicubic>),
}

/// The warp of one `golden_from_sample` transform between two images of
/// `width × height` pixels (golden and sample share their size).
#[derive(Debug, Clone)]
pub struct WarpMap {
    width: u32,
    height: u32,
    /// Golden pixels whose source lies inside the sample (the warp's own
    /// tolerance of 1e-6 px beyond the outer pixel centres).
    inside: Vec<bool>,
    inside_count: usize,
    taps: Taps,
    /// Bilinear, one channel: the taps again in groups of eight golden
    /// pixels that read two rows of consecutive sample pixels (the fast
    /// path of [`Self::warp_slice`]); `None` for the other methods.
    groups: Option<RowGroups>,
}

/// Pixels per [`RowGroups`] group (one AVX2 vector of f32).
const GROUP: usize = 8;

/// The bilinear taps of a small rotation, regrouped for vector loads.
///
/// Why: a golden row maps to a line in the sample that advances by
/// (cos R, −sin R) per pixel, so along eight golden pixels the source column
/// advances by one per pixel (it repeats once every 1/(1 − cos R) ≈ 300
/// pixels at 4.6°) and the source row changes at most once (8·|sin R| < 1
/// for |R| < 7.1°). In such a group pixel k's taps are `base + k + s_k·w`
/// and its right, lower and lower-right neighbours, with s_k ∈ {0, 1}: they
/// are lanes of unaligned loads of three sample rows at `base`, selected
/// by s. Groups that do not have this form (a repeated column, a pixel
/// outside the sample, the last rows) keep the per-pixel taps.
#[derive(Debug, Clone)]
struct RowGroups {
    /// Per group: the top-left tap of row offset 0, bit k = s_k, and
    /// whether the group has this form (else it uses the per-pixel taps).
    base: Vec<u32>,
    sel: Vec<u8>,
    fast: Vec<bool>,
    /// Bit k: pixel k is inside the sample (the others are NaN).
    lanes: Vec<u8>,
    /// Per pixel, the bilinear weights (a copy of the taps', contiguous).
    tx: Vec<f32>,
    ty: Vec<f32>,
}

impl RowGroups {
    fn new(taps: &[Bilinear], inside: &[bool], w: usize) -> Self {
        let n = taps.len();
        let groups = n / GROUP;
        let mut base = vec![0u32; groups];
        let mut sel = vec![0u8; groups];
        let mut fast = vec![false; groups];
        let mut lanes = vec![0u8; groups];
        for g in 0..groups {
            let px = g * GROUP..(g + 1) * GROUP;
            // The lanes inside the sample; the others are NaN, their loads
            // (from the same rows) unused.
            let ins: u8 = (0..GROUP)
                .filter(|&k| inside[g * GROUP + k])
                .fold(0, |m, k| m | 1 << k);
            if ins == 0 {
                continue;
            }
            let t = &taps[px];
            let lane_in = |k: usize| (ins >> k) & 1 == 1;
            // Every inside pixel's taps must be the unclamped 2×2 block.
            let block = t.iter().enumerate().all(|(k, t)| {
                !lane_in(k)
                    || (t.b == t.a + 1 && t.c as usize == t.a as usize + w && t.d == t.c + 1)
            });
            if !block {
                continue;
            }
            // a_k − k over the inside lanes, and its smallest value.
            let off: Vec<(usize, i64)> = t
                .iter()
                .enumerate()
                .filter(|&(k, _)| lane_in(k))
                .map(|(k, t)| (k, i64::from(t.a) - k as i64))
                .collect();
            let lo = off.iter().map(|o| o.1).min().unwrap_or(0);
            let mut bits = 0u8;
            let mut ok = lo >= 0;
            for &(k, o) in &off {
                match o - lo {
                    0 => {}
                    d if d == w as i64 => bits |= 1 << k,
                    _ => ok = false,
                }
            }
            // The three rows read (9 values each) lie inside the plane.
            let rows = if bits == 0 { 2 } else { 3 };
            if ok && lo as usize + (rows - 1) * w + GROUP < n {
                base[g] = lo as u32;
                sel[g] = bits;
                fast[g] = true;
                lanes[g] = ins;
            }
        }
        Self {
            base,
            sel,
            fast,
            lanes,
            tx: taps.iter().map(|t| t.tx).collect(),
            ty: taps.iter().map(|t| t.ty).collect(),
        }
    }
}

impl WarpMap {
    /// The warp of `golden_from_sample` with `method`.
    pub fn new(golden_from_sample: &Rigid, width: u32, height: u32, method: Resample) -> Self {
        Self::with_margin(golden_from_sample, width, height, method, 0.0)
    }

    /// [`Self::new`], with golden pixels within `margin_px` of the golden
    /// frame's edge, or whose source lies within it of the sample's edge,
    /// counted as outside: the outermost pixels of an ABTF are the least
    /// reliable (resampled at the edge of the camera image by the
    /// back-rotation, then by the registration warp, and covered by fewer
    /// golden parts), and scored they draw thin false lines along the edges.
    pub fn with_margin(
        golden_from_sample: &Rigid,
        width: u32,
        height: u32,
        method: Resample,
        margin_px: f64,
    ) -> Self {
        let (w, h) = (width as usize, height as usize);
        let n = w * h;
        let pw = PointWarp::new(golden_from_sample, width, height, method);
        let mut inside = vec![false; n];
        let (xmax, ymax) = (f64::from(width) - 1.0, f64::from(height) - 1.0);
        let m = margin_px.max(0.0);
        let within = |x: f64, y: f64| x >= m && y >= m && x <= xmax - m && y <= ymax - m;
        let positions: Vec<Option<(f64, f64)>> = (0..n)
            .map(|p| {
                let (gx, gy) = ((p % w) as f64, (p / w) as f64);
                pw.source(p % w, p / w)
                    .filter(|&(x, y)| m == 0.0 || (within(x, y) && within(gx, gy)))
            })
            .collect();
        for (ok, pos) in inside.iter_mut().zip(&positions) {
            *ok = pos.is_some();
        }
        let inside_count = inside.iter().filter(|&&b| b).count();
        let taps = match method {
            Resample::Nearest => Taps::Nearest(
                positions
                    .iter()
                    .map(|pos| {
                        pos.map_or(0, |(x, y)| {
                            // Round half up, as the warp does.
                            let ix = ((x + 0.5) as usize).min(w - 1);
                            let iy = ((y + 0.5) as usize).min(h - 1);
                            (iy * w + ix) as u32
                        })
                    })
                    .collect(),
            ),
            Resample::Bilinear => Taps::Bilinear(
                positions
                    .iter()
                    .map(|pos| {
                        pos.map_or(Bilinear::default(), |(x, y)| {
                            let (ix, iy) = (x as usize, y as usize);
                            let (x1, y1) = ((ix + 1).min(w - 1), (iy + 1).min(h - 1));
                            let at = |xx: usize, yy: usize| (yy * w + xx) as u32;
                            Bilinear {
                                a: at(ix, iy),
                                b: at(x1, iy),
                                c: at(ix, y1),
                                d: at(x1, y1),
                                tx: (x - ix as f64) as f32,
                                ty: (y - iy as f64) as f32,
                            }
                        })
                    })
                    .collect(),
            ),
            Resample::Bicubic => Taps::Bicubic(
                positions
                    .iter()
                    .map(|pos| {
                        pos.map_or(Bicubic::default(), |(x, y)| {
                            let (ix, iy) = (x as usize, y as usize);
                            let cols = [
                                ix.saturating_sub(1),
                                ix,
                                (ix + 1).min(w - 1),
                                (ix + 2).min(w - 1),
                            ];
                            let rows = [
                                iy.saturating_sub(1),
                                iy,
                                (iy + 1).min(h - 1),
                                (iy + 2).min(h - 1),
                            ];
                            Bicubic {
                                cols: cols.map(|c| c as u32),
                                rows: rows.map(|r| (r * w) as u32),
                                wx: catmull_rom((x - ix as f64) as f32),
                                wy: catmull_rom((y - iy as f64) as f32),
                            }
                        })
                    })
                    .collect(),
            ),
        };
        let groups = match &taps {
            Taps::Bilinear(t) => Some(RowGroups::new(t, &inside, w)),
            _ => None,
        };
        Self {
            width,
            height,
            inside,
            inside_count,
            taps,
            groups,
        }
    }

    /// Fraction of the inside golden pixels warped through vector loads
    /// (bilinear, one channel); 0 for the other methods. For tests and
    /// measurements.
    pub fn vector_fraction(&self) -> f64 {
        match &self.groups {
            Some(g) if self.inside_count > 0 => {
                (g.fast.iter().filter(|&&f| f).count() * GROUP) as f64 / self.inside_count as f64
            }
            _ => 0.0,
        }
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// Per golden pixel, whether its source lies inside the sample.
    pub fn inside(&self) -> &[bool] {
        &self.inside
    }

    /// Golden pixels whose source lies inside the sample.
    pub fn inside_count(&self) -> usize {
        self.inside_count
    }

    /// `valid[p]` = golden pixel p is inside and every channel of `values`
    /// (a warped or blended plane) is finite there.
    pub fn validity(&self, values: &[f32], channels: usize, valid: &mut Vec<bool>) {
        let n = self.inside.len();
        valid.resize(n, false);
        if channels == 1 {
            // Branch-free, so that it vectorizes (a comparison calls it
            // twice per situation).
            for ((v, &x), &ok) in valid.iter_mut().zip(&values[..n]).zip(&self.inside) {
                *v = ok & x.is_finite();
            }
            return;
        }
        for ((v, px), &ok) in valid
            .iter_mut()
            .zip(values.chunks_exact(channels.max(1)))
            .zip(&self.inside)
        {
            *v = ok && px.iter().all(|x| x.is_finite());
        }
    }

    /// Warp `src` (interleaved, `channels` per pixel, the sample frame) into
    /// `out` (the golden frame, same layout; resized). Pixels outside the
    /// sample and pixels whose value is not finite are NaN, as with
    /// `warp_rigid_into`; a pixel is valid exactly where every channel of
    /// `out` is finite. Returns the number of valid pixels.
    ///
    /// # Panics
    /// If `src.len()` is not `width × height × channels` (a programming
    /// error: planes come from a reader whose size was checked).
    pub fn warp_into(&self, src: &[f32], channels: usize, out: &mut Vec<f32>) -> usize {
        out.resize(self.inside.len() * channels, 0.0);
        self.warp_slice(src, channels, out)
    }

    /// [`Self::warp_into`] into a slice of exactly `width × height ×
    /// channels` values.
    ///
    /// # Panics
    /// If `src` or `out` has another length.
    pub fn warp_slice(&self, src: &[f32], channels: usize, out: &mut [f32]) -> usize {
        let n = self.inside.len();
        assert_eq!(src.len(), n * channels, "warp source size");
        assert_eq!(out.len(), n * channels, "warp destination size");
        match channels {
            1 if self.groups.is_some() => self.warp_bilinear_mono(src, out),
            1 => self.warp_ch::<1>(src, 1, out),
            3 => self.warp_ch::<3>(src, 3, out),
            _ => self.warp_ch::<0>(src, channels, out),
        }
    }

    /// Channel `k` of golden pixel `p` warped from `src` (interleaved,
    /// `channels` per pixel), the value [`Self::warp_slice`] computes; NaN
    /// outside the sample or where it is not finite. An empty or short
    /// `src` gives NaN.
    #[inline]
    pub fn sample_at(&self, src: &[f32], channels: usize, p: usize, k: usize) -> f32 {
        if !self.inside.get(p).copied().unwrap_or(false) || src.len() < self.inside.len() * channels
        {
            return f32::NAN;
        }
        let ch = channels;
        let v = match &self.taps {
            Taps::Nearest(idx) => src[idx[p] as usize * ch + k],
            Taps::Bilinear(taps) => {
                let t = &taps[p];
                let (sa, sb, sc, sd) = (
                    src[t.a as usize * ch + k],
                    src[t.b as usize * ch + k],
                    src[t.c as usize * ch + k],
                    src[t.d as usize * ch + k],
                );
                let top = sa + t.tx * (sb - sa);
                let bottom = sc + t.tx * (sd - sc);
                top + t.ty * (bottom - top)
            }
            Taps::Bicubic(taps) => {
                let t = &taps[p];
                let mut o = 0.0;
                for (&r, &wr) in t.rows.iter().zip(&t.wy) {
                    for (&c, &wc) in t.cols.iter().zip(&t.wx) {
                        o += wr * wc * src[(r + c) as usize * ch + k];
                    }
                }
                o
            }
        };
        if v.is_finite() { v } else { f32::NAN }
    }

    /// Bilinear, one channel: the groups of [`RowGroups`] through vector
    /// loads, the rest per pixel; the same values as `warp_ch::<1>`, bit for
    /// bit (same weights, same arithmetic order).
    fn warp_bilinear_mono(&self, src: &[f32], out: &mut [f32]) -> usize {
        let n = self.inside.len();
        self.warp_range_mono(&src[..n], 0, 0..n, &mut out[..n]);
        out[..n].iter().filter(|v| v.is_finite()).count()
    }

    /// The sample rows that the taps of golden pixels `pixels` read (one
    /// channel; an empty range when none of them is inside).
    pub fn source_rows(&self, pixels: Range<usize>) -> Range<usize> {
        let w = self.width as usize;
        let (mut lo, mut hi) = (usize::MAX, 0usize);
        let mut see = |first: usize, last: usize| {
            lo = lo.min(first / w);
            hi = hi.max(last / w + 1);
        };
        for p in pixels.clone() {
            if !self.inside.get(p).copied().unwrap_or(false) {
                continue;
            }
            match &self.taps {
                Taps::Nearest(idx) => see(idx[p] as usize, idx[p] as usize),
                Taps::Bilinear(t) => see(t[p].a as usize, t[p].d as usize),
                Taps::Bicubic(t) => {
                    let t = &t[p];
                    see(
                        (t.rows[0] + t.cols[0]) as usize,
                        (t.rows[3] + t.cols[3]) as usize,
                    )
                }
            }
        }
        if lo > hi { 0..0 } else { lo..hi }
    }

    /// Warp golden pixels `pixels` of a one-channel plane into `out`
    /// (`out[k]` is pixel `pixels.start + k`) from `src`, which holds the
    /// sample values from index `src_start` on (whole rows covering
    /// [`Self::source_rows`] of the range). The values of
    /// [`Self::warp_slice`] there, bit for bit; NaN outside the sample, where
    /// not finite, and where a tap lies outside `src`.
    pub fn warp_range_mono(
        &self,
        src: &[f32],
        src_start: usize,
        pixels: Range<usize>,
        out: &mut [f32],
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.groups.is_some() && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked above).
            unsafe { self.range_mono_avx2(src, src_start, pixels, out) };
            return;
        }
        self.range_mono_generic::<false>(src, src_start, pixels, out);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn range_mono_avx2(
        &self,
        src: &[f32],
        src_start: usize,
        pixels: Range<usize>,
        out: &mut [f32],
    ) {
        self.range_mono_generic::<true>(src, src_start, pixels, out);
    }

    #[inline(always)]
    fn range_mono_generic<const AVX2: bool>(
        &self,
        src: &[f32],
        src_start: usize,
        pixels: Range<usize>,
        out: &mut [f32],
    ) {
        let out = &mut out[..pixels.len()];
        let Some(g) = &self.groups else {
            for (o, p) in out.iter_mut().zip(pixels) {
                *o = self.sample_offset(src, src_start, p);
            }
            return;
        };
        let w = self.width as usize;
        let (p0, p1) = (pixels.start, pixels.end);
        // Whole groups inside the range; the pixels before and after one by
        // one.
        let g0 = p0.div_ceil(GROUP);
        let g1 = (p1 / GROUP).max(g0);
        for p in p0..(g0 * GROUP).min(p1) {
            out[p - p0] = self.sample_offset(src, src_start, p);
        }
        for gi in g0..g1 {
            let q = gi * GROUP;
            let o: &mut [f32; GROUP] = (&mut out[q - p0..q - p0 + GROUP])
                .try_into()
                .expect("group of eight");
            let mut done = false;
            if g.fast[gi]
                && let Some(b) = (g.base[gi] as usize).checked_sub(src_start)
            {
                done = group_fast::<AVX2>(
                    src,
                    b,
                    w,
                    g.sel[gi],
                    g.lanes[gi],
                    &g.tx[q..],
                    &g.ty[q..],
                    o,
                );
            }
            if !done {
                for (k, v) in o.iter_mut().enumerate() {
                    *v = self.sample_offset(src, src_start, q + k);
                }
            }
        }
        for p in (g1 * GROUP).max(p0)..p1 {
            out[p - p0] = self.sample_offset(src, src_start, p);
        }
    }

    /// A plan for warping golden pixels `pixels` (one channel) from whole
    /// sample rows `src_rows` many times ([`Self::warp_planned`]): the
    /// vector groups checked once against the rows, the other pixels
    /// listed.
    pub fn plan_mono(&self, pixels: Range<usize>, src_rows: Range<usize>) -> WarpPlan {
        let w = self.width as usize;
        let src_start = src_rows.start * w;
        let src_len = src_rows.len() * w;
        let (p0, p1) = (pixels.start, pixels.end.min(self.inside.len()));
        let mut groups = Vec::new();
        let mut slow = Vec::new();
        let Some(g) = &self.groups else {
            return WarpPlan {
                pixels: p0..p1,
                src_start,
                src_len,
                groups,
                slow: (p0..p1).map(|p| p as u32).collect(),
            };
        };
        let g0 = p0.div_ceil(GROUP);
        let g1 = (p1 / GROUP).max(g0);
        slow.extend((p0..(g0 * GROUP).min(p1)).map(|p| p as u32));
        for gi in g0..g1 {
            let q = gi * GROUP;
            let rows = if g.sel[gi] == 0 { 2 } else { 3 };
            let fits = g.fast[gi]
                && (g.base[gi] as usize)
                    .checked_sub(src_start)
                    .is_some_and(|b| b + (rows - 1) * w + GROUP < src_len);
            if fits {
                groups.push(FastGroup {
                    pixel: q as u32,
                    base: (g.base[gi] as usize - src_start) as u32,
                    sel: g.sel[gi],
                    lanes: g.lanes[gi],
                });
            } else {
                slow.extend((q..q + GROUP).map(|p| p as u32));
            }
        }
        slow.extend(((g1 * GROUP).max(p0)..p1).map(|p| p as u32));
        WarpPlan {
            pixels: p0..p1,
            src_start,
            src_len,
            groups,
            slow,
        }
    }

    /// Warp the pixels of `plan` from `src` (the plan's sample rows, from
    /// its first row on) into `out` (`out[k]` is pixel `pixels.start + k`):
    /// the values of [`Self::warp_slice`], bit for bit.
    ///
    /// # Panics
    /// If `src` or `out` is shorter than the plan's rows or pixels (a
    /// programming error).
    pub fn warp_planned(&self, plan: &WarpPlan, src: &[f32], out: &mut [f32]) {
        assert!(src.len() >= plan.src_len, "warp_planned: source rows");
        assert!(out.len() >= plan.pixels.len(), "warp_planned: output");
        let p0 = plan.pixels.start;
        if let Some(g) = &self.groups {
            let w = self.width as usize;
            #[cfg(target_arch = "x86_64")]
            let avx2 = std::arch::is_x86_feature_detected!("avx2");
            #[cfg(not(target_arch = "x86_64"))]
            let avx2 = false;
            if avx2 {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the CPU has AVX2; every group's rows were checked
                // against the plan's rows, whose length `src` has.
                unsafe {
                    planned_groups_avx2(&plan.groups, src, w, &g.tx, &g.ty, p0, out)
                };
            } else {
                for fg in &plan.groups {
                    let q = fg.pixel as usize;
                    let o: &mut [f32; GROUP] = (&mut out[q - p0..q - p0 + GROUP])
                        .try_into()
                        .expect("group of eight");
                    if !group_fast::<false>(
                        src,
                        fg.base as usize,
                        w,
                        fg.sel,
                        fg.lanes,
                        &g.tx[q..],
                        &g.ty[q..],
                        o,
                    ) {
                        for (k, v) in o.iter_mut().enumerate() {
                            *v = self.sample_offset(src, plan.src_start, q + k);
                        }
                    }
                }
            }
        }
        for &p in &plan.slow {
            let p = p as usize;
            out[p - p0] = self.sample_offset(src, plan.src_start, p);
        }
    }

    /// [`Self::warp_planned`] straight from the stored bytes of a
    /// little-endian f16 plane (no decoded copy): the same values, bit for
    /// bit — a stored infinity makes every value that uses it non-finite,
    /// hence NaN, as the decoded NaN does. `plan` must cover the whole
    /// plane (`src_rows` = all rows).
    ///
    /// # Panics
    /// If the plan does not start at the first row, or `bytes` or `out` is
    /// too short (programming errors).
    pub fn warp_planned_f16(&self, plan: &WarpPlan, bytes: &[u8], out: &mut [f32]) {
        assert!(
            plan.src_start == 0 && bytes.len() >= 2 * plan.src_len,
            "warp_planned_f16: the plan must cover the plane"
        );
        assert!(out.len() >= plan.pixels.len(), "warp_planned_f16: output");
        let p0 = plan.pixels.start;
        let get = |i: u32| {
            let i = 2 * i as usize;
            match bytes.get(i..i + 2) {
                Some(b) => half::f16::from_le_bytes([b[0], b[1]]).to_f32(),
                None => f32::NAN,
            }
        };
        #[cfg(target_arch = "x86_64")]
        if let Some(g) = &self.groups
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("f16c")
        {
            // SAFETY: the CPU has AVX2 and F16C; every group's rows were
            // checked against the plan's rows, which `bytes` holds.
            unsafe {
                planned_groups_f16_avx2(
                    &plan.groups,
                    bytes,
                    self.width as usize,
                    &g.tx,
                    &g.ty,
                    p0,
                    out,
                )
            };
            for &p in &plan.slow {
                out[p as usize - p0] = self.sample_with(p as usize, get);
            }
            return;
        }
        for p in plan.pixels.clone() {
            out[p - p0] = self.sample_with(p, get);
        }
    }

    /// Golden pixel `p` (one channel) from `src` holding the sample from
    /// index `src_start` on: [`Self::sample_at`]'s value, NaN where a tap
    /// lies outside `src`.
    #[inline(always)]
    fn sample_offset(&self, src: &[f32], src_start: usize, p: usize) -> f32 {
        self.sample_with(p, |i: u32| {
            (i as usize)
                .checked_sub(src_start)
                .and_then(|j| src.get(j))
                .copied()
                .unwrap_or(f32::NAN)
        })
    }

    /// Golden pixel `p` (one channel) from the sample read through
    /// `at(sample pixel index)`: [`Self::sample_at`]'s arithmetic (NaN
    /// outside the sample or where the value is not finite).
    #[inline(always)]
    pub fn sample_with(&self, p: usize, at: impl Fn(u32) -> f32) -> f32 {
        if !self.inside.get(p).copied().unwrap_or(false) {
            return f32::NAN;
        }
        let v = match &self.taps {
            Taps::Nearest(idx) => at(idx[p]),
            Taps::Bilinear(taps) => {
                let t = &taps[p];
                let (sa, sb, sc, sd) = (at(t.a), at(t.b), at(t.c), at(t.d));
                let top = sa + t.tx * (sb - sa);
                let bottom = sc + t.tx * (sd - sc);
                top + t.ty * (bottom - top)
            }
            Taps::Bicubic(taps) => {
                let t = &taps[p];
                let mut o = 0.0;
                for (&r, &wr) in t.rows.iter().zip(&t.wy) {
                    for (&c, &wc) in t.cols.iter().zip(&t.wx) {
                        o += wr * wc * at(r + c);
                    }
                }
                o
            }
        };
        if v.is_finite() { v } else { f32::NAN }
    }

    fn warp_ch<const C: usize>(&self, src: &[f32], channels: usize, out: &mut [f32]) -> usize {
        let ch = if C == 0 { channels } else { C };
        let mut count = 0;
        let mut finish = |px: &mut [f32]| {
            if px.iter().all(|v| v.is_finite()) {
                count += 1;
            } else {
                px.fill(f32::NAN);
            }
        };
        match &self.taps {
            Taps::Nearest(idx) => {
                for ((px, &i), &ok) in out.chunks_exact_mut(ch).zip(idx).zip(&self.inside) {
                    if !ok {
                        px.fill(f32::NAN);
                        continue;
                    }
                    let a = i as usize * ch;
                    px.copy_from_slice(&src[a..a + ch]);
                    finish(px);
                }
            }
            Taps::Bilinear(taps) => {
                for ((px, t), &ok) in out.chunks_exact_mut(ch).zip(taps).zip(&self.inside) {
                    if !ok {
                        px.fill(f32::NAN);
                        continue;
                    }
                    let (a, b, c, d) = (
                        t.a as usize * ch,
                        t.b as usize * ch,
                        t.c as usize * ch,
                        t.d as usize * ch,
                    );
                    for (k, o) in px.iter_mut().enumerate() {
                        let (sa, sb, sc, sd) = (src[a + k], src[b + k], src[c + k], src[d + k]);
                        let top = sa + t.tx * (sb - sa);
                        let bottom = sc + t.tx * (sd - sc);
                        *o = top + t.ty * (bottom - top);
                    }
                    finish(px);
                }
            }
            Taps::Bicubic(taps) => {
                for ((px, t), &ok) in out.chunks_exact_mut(ch).zip(taps).zip(&self.inside) {
                    if !ok {
                        px.fill(f32::NAN);
                        continue;
                    }
                    px.fill(0.0);
                    for (&r, &wr) in t.rows.iter().zip(&t.wy) {
                        for (&c, &wc) in t.cols.iter().zip(&t.wx) {
                            let w = wr * wc;
                            let a = (r + c) as usize * ch;
                            for (o, &v) in px.iter_mut().zip(&src[a..a + ch]) {
                                *o += w * v;
                            }
                        }
                    }
                    finish(px);
                }
            }
        }
        count
    }
}

/// One group of [`RowGroups`]: pixel k's taps are `b + k + s_k·w` (s_k =
/// bit k of `sel`) and its right, lower and lower-right neighbours in
/// `src`; the bilinear values (NaN where not finite) into `out`. `false`
/// (and `out` untouched) when a row it reads lies outside `src`.
#[inline(always)]
#[allow(clippy::too_many_arguments, reason = "one group's taps and output")]
fn group_fast<const AVX2: bool>(
    src: &[f32],
    b: usize,
    w: usize,
    sel: u8,
    lanes: u8,
    tx: &[f32],
    ty: &[f32],
    out: &mut [f32; GROUP],
) -> bool {
    let row = |start: usize| -> Option<&[f32; GROUP + 1]> {
        src.get(start..start + GROUP + 1)?.try_into().ok()
    };
    let (Some(r0), Some(r1)) = (row(b), row(b + w)) else {
        return false;
    };
    // The third row only when a pixel steps down to row 1.
    let r2 = if sel == 0 {
        r1
    } else {
        match row(b + 2 * w) {
            Some(r) => r,
            None => return false,
        }
    };
    let (Some(tx), Some(ty)) = (tx.get(..GROUP), ty.get(..GROUP)) else {
        return false;
    };
    let (tx, ty): (&[f32; GROUP], &[f32; GROUP]) = match (tx.try_into(), ty.try_into()) {
        (Ok(a), Ok(b)) => (a, b),
        _ => return false,
    };
    #[cfg(target_arch = "x86_64")]
    if AVX2 {
        // SAFETY: only instantiated with AVX2 = true inside functions that
        // enable AVX2 (`range_mono_avx2`, called after the CPU check).
        unsafe { group_avx2(r0, r1, r2, sel, tx, ty, out) };
        for (k, o) in out.iter_mut().enumerate() {
            if (lanes >> k) & 1 == 0 {
                *o = f32::NAN;
            }
        }
        return true;
    }
    // Every row loaded whole, the lanes chosen by bit masks: a selection
    // between two loads would become a selection between two addresses
    // (a gather).
    let pick = |k: usize, lo: &[f32; GROUP + 1], hi: &[f32; GROUP + 1], j: usize| {
        let m = 0u32.wrapping_sub(u32::from((sel >> k) & 1));
        f32::from_bits((hi[j].to_bits() & m) | (lo[j].to_bits() & !m))
    };
    for k in 0..GROUP {
        let (sa, sb) = (pick(k, r0, r1, k), pick(k, r0, r1, k + 1));
        let (sc, sd) = (pick(k, r1, r2, k), pick(k, r1, r2, k + 1));
        let top = sa + tx[k] * (sb - sa);
        let bottom = sc + tx[k] * (sd - sc);
        let v = top + ty[k] * (bottom - top);
        let bad = !v.is_finite() | ((lanes >> k) & 1 == 0);
        let nan = 0u32.wrapping_sub(u32::from(bad));
        out[k] = f32::from_bits((f32::NAN.to_bits() & nan) | (v.to_bits() & !nan));
    }
    true
}

/// A [`WarpMap::plan_mono`]: what [`WarpMap::warp_planned`] warps.
#[derive(Debug, Clone)]
pub struct WarpPlan {
    pixels: Range<usize>,
    src_start: usize,
    src_len: usize,
    groups: Vec<FastGroup>,
    slow: Vec<u32>,
}

impl WarpPlan {
    /// The golden pixels it warps.
    pub fn pixels(&self) -> Range<usize> {
        self.pixels.clone()
    }
}

/// A vector group of a plan: its first golden pixel and its top-left tap
/// relative to the plan's first sample row.
#[derive(Debug, Clone, Copy)]
struct FastGroup {
    pixel: u32,
    base: u32,
    sel: u8,
    /// Bit k: lane k is inside the sample.
    lanes: u8,
}

/// The vector groups of a plan, AVX2.
///
/// # Safety
/// The CPU has AVX2; every group's rows (`base .. base + 2·w + 9`, or
/// `+ w + 9` when `sel` is 0) lie inside `src`, its pixels inside `tx`,
/// `ty` and (less `p0`) `out`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn planned_groups_avx2(
    groups: &[FastGroup],
    src: &[f32],
    w: usize,
    tx: &[f32],
    ty: &[f32],
    p0: usize,
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let bits = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
    let inf = _mm256_set1_ps(f32::INFINITY);
    let nan = _mm256_set1_ps(f32::NAN);
    let (sp, txp, typ, op) = (src.as_ptr(), tx.as_ptr(), ty.as_ptr(), out.as_mut_ptr());
    for fg in groups {
        let (b, q) = (fg.base as usize, fg.pixel as usize);
        // SAFETY: the caller's contract.
        unsafe {
            let m = _mm256_castsi256_ps(_mm256_cmpeq_epi32(
                _mm256_and_si256(_mm256_set1_epi32(i32::from(fg.sel)), bits),
                bits,
            ));
            let r0 = sp.add(b);
            let r1 = r0.add(w);
            let (a1, b1) = (_mm256_loadu_ps(r1), _mm256_loadu_ps(r1.add(1)));
            let (a2, b2) = if fg.sel == 0 {
                (a1, b1)
            } else {
                let r2 = r1.add(w);
                (_mm256_loadu_ps(r2), _mm256_loadu_ps(r2.add(1)))
            };
            let sa = _mm256_blendv_ps(_mm256_loadu_ps(r0), a1, m);
            let sb = _mm256_blendv_ps(_mm256_loadu_ps(r0.add(1)), b1, m);
            let sc = _mm256_blendv_ps(a1, a2, m);
            let sd = _mm256_blendv_ps(b1, b2, m);
            let tx = _mm256_loadu_ps(txp.add(q));
            let ty = _mm256_loadu_ps(typ.add(q));
            let top = _mm256_add_ps(sa, _mm256_mul_ps(tx, _mm256_sub_ps(sb, sa)));
            let bottom = _mm256_add_ps(sc, _mm256_mul_ps(tx, _mm256_sub_ps(sd, sc)));
            let v = _mm256_add_ps(top, _mm256_mul_ps(ty, _mm256_sub_ps(bottom, top)));
            let finite = _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(v, abs_mask), inf);
            let lanes = _mm256_castsi256_ps(_mm256_cmpeq_epi32(
                _mm256_and_si256(_mm256_set1_epi32(i32::from(fg.lanes)), bits),
                bits,
            ));
            let keep = _mm256_and_ps(finite, lanes);
            _mm256_storeu_ps(op.add(q - p0), _mm256_blendv_ps(nan, v, keep));
        }
    }
}

/// [`planned_groups_avx2`] reading the f16 bytes of the plane, eight values
/// at a time converted with F16C.
///
/// # Safety
/// As [`planned_groups_avx2`], with `bytes` holding two bytes per value and
/// the CPU having F16C.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,f16c")]
unsafe fn planned_groups_f16_avx2(
    groups: &[FastGroup],
    bytes: &[u8],
    w: usize,
    tx: &[f32],
    ty: &[f32],
    p0: usize,
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let bits = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
    let inf = _mm256_set1_ps(f32::INFINITY);
    let nan = _mm256_set1_ps(f32::NAN);
    let (sp, txp, typ, op) = (bytes.as_ptr(), tx.as_ptr(), ty.as_ptr(), out.as_mut_ptr());
    for fg in groups {
        let (b, q) = (fg.base as usize, fg.pixel as usize);
        // SAFETY: the caller's contract (values b .. b + 9 of each row read
        // lie inside the plane).
        unsafe {
            macro_rules! ld {
                ($v:expr) => {
                    _mm256_cvtph_ps(_mm_loadu_si128(sp.add(2 * ($v)).cast()))
                };
            }
            let m = _mm256_castsi256_ps(_mm256_cmpeq_epi32(
                _mm256_and_si256(_mm256_set1_epi32(i32::from(fg.sel)), bits),
                bits,
            ));
            let (a1, b1) = (ld!(b + w), ld!(b + w + 1));
            let (a2, b2) = if fg.sel == 0 {
                (a1, b1)
            } else {
                (ld!(b + 2 * w), ld!(b + 2 * w + 1))
            };
            let sa = _mm256_blendv_ps(ld!(b), a1, m);
            let sb = _mm256_blendv_ps(ld!(b + 1), b1, m);
            let sc = _mm256_blendv_ps(a1, a2, m);
            let sd = _mm256_blendv_ps(b1, b2, m);
            let tx = _mm256_loadu_ps(txp.add(q));
            let ty = _mm256_loadu_ps(typ.add(q));
            let top = _mm256_add_ps(sa, _mm256_mul_ps(tx, _mm256_sub_ps(sb, sa)));
            let bottom = _mm256_add_ps(sc, _mm256_mul_ps(tx, _mm256_sub_ps(sd, sc)));
            let v = _mm256_add_ps(top, _mm256_mul_ps(ty, _mm256_sub_ps(bottom, top)));
            let finite = _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(v, abs_mask), inf);
            let lanes = _mm256_castsi256_ps(_mm256_cmpeq_epi32(
                _mm256_and_si256(_mm256_set1_epi32(i32::from(fg.lanes)), bits),
                bits,
            ));
            let keep = _mm256_and_ps(finite, lanes);
            _mm256_storeu_ps(op.add(q - p0), _mm256_blendv_ps(nan, v, keep));
        }
    }
}

/// [`group_fast`] in AVX2 intrinsics: the same loads, selections and
/// arithmetic, lane by lane.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn group_avx2(
    r0: &[f32; GROUP + 1],
    r1: &[f32; GROUP + 1],
    r2: &[f32; GROUP + 1],
    sel: u8,
    tx: &[f32; GROUP],
    ty: &[f32; GROUP],
    out: &mut [f32; GROUP],
) {
    use std::arch::x86_64::*;
    // SAFETY: every load and store reads or writes 8 f32 inside arrays of
    // at least 8 (the rows hold 9: the loads at offset 1 end at index 8).
    unsafe {
        let bits = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
        let m = _mm256_castsi256_ps(_mm256_cmpeq_epi32(
            _mm256_and_si256(_mm256_set1_epi32(i32::from(sel)), bits),
            bits,
        ));
        macro_rules! ld {
            ($r:expr, $k:expr) => {
                _mm256_loadu_ps($r.as_ptr().add($k))
            };
        }
        let sa = _mm256_blendv_ps(ld!(r0, 0), ld!(r1, 0), m);
        let sb = _mm256_blendv_ps(ld!(r0, 1), ld!(r1, 1), m);
        let sc = _mm256_blendv_ps(ld!(r1, 0), ld!(r2, 0), m);
        let sd = _mm256_blendv_ps(ld!(r1, 1), ld!(r2, 1), m);
        let tx = _mm256_loadu_ps(tx.as_ptr());
        let ty = _mm256_loadu_ps(ty.as_ptr());
        let top = _mm256_add_ps(sa, _mm256_mul_ps(tx, _mm256_sub_ps(sb, sa)));
        let bottom = _mm256_add_ps(sc, _mm256_mul_ps(tx, _mm256_sub_ps(sd, sc)));
        let v = _mm256_add_ps(top, _mm256_mul_ps(ty, _mm256_sub_ps(bottom, top)));
        let abs = _mm256_and_ps(v, _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff)));
        let finite = _mm256_cmp_ps::<_CMP_LT_OQ>(abs, _mm256_set1_ps(f32::INFINITY));
        let v = _mm256_blendv_ps(_mm256_set1_ps(f32::NAN), v, finite);
        _mm256_storeu_ps(out.as_mut_ptr(), v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_buf::ImageF32;
    use crate::inspect::warp_rigid_into;

    fn texture(w: u32, h: u32, ch: u32) -> ImageF32 {
        let mut img = ImageF32::new(w, h, ch);
        for (i, v) in img.data.iter_mut().enumerate() {
            let x = i as f32;
            *v = 10.0 + 5.0 * (x * 0.731).sin() + (x * 0.0173).cos() * 3.0;
        }
        img
    }

    #[test]
    fn matches_warp_rigid_into_bit_for_bit() {
        let transforms = [
            Rigid::IDENTITY,
            Rigid {
                dx_px: 3.37,
                dy_px: -2.81,
                rotation_deg: 2.7,
            },
            Rigid {
                dx_px: -7.9,
                dy_px: 6.2,
                rotation_deg: -3.3,
            },
            Rigid {
                dx_px: 0.5,
                dy_px: 0.5,
                rotation_deg: 0.0,
            },
        ];
        for method in [Resample::Nearest, Resample::Bilinear, Resample::Bicubic] {
            for ch in [1u32, 2, 3] {
                for t in &transforms {
                    let (w, h) = (37, 23);
                    let mut img = texture(w, h, ch);
                    // A non-finite value: its neighbourhood becomes invalid.
                    img.data[(11 * w as usize + 17) * ch as usize] = f32::INFINITY;
                    let mut want = ImageF32::new(0, 0, 0);
                    let mut valid = Vec::new();
                    let n_want = warp_rigid_into(&img, t, method, &mut want, &mut valid).unwrap();
                    let map = WarpMap::new(t, w, h, method);
                    let mut got = Vec::new();
                    let n_got = map.warp_into(&img.data, ch as usize, &mut got);
                    assert_eq!(n_got, n_want, "{method:?} {ch} ch {t:?}: valid count");
                    for p in 0..(w * h) as usize {
                        let c = ch as usize;
                        let px = &got[p * c..(p + 1) * c];
                        for (k, &g) in px.iter().enumerate() {
                            let s = map.sample_at(&img.data, c, p, k);
                            // sample_at is per channel: where another channel
                            // is not finite the pixel is NaN in warp_slice.
                            if px.iter().all(|v| v.is_finite()) {
                                assert_eq!(s.to_bits(), g.to_bits(), "{method:?} pixel {p} ch {k}");
                            }
                        }
                    }
                    for (i, (&g, &e)) in got.iter().zip(&want.data).enumerate() {
                        assert!(
                            g.to_bits() == e.to_bits() || (g.is_nan() && e.is_nan()),
                            "{method:?} {ch} ch {t:?}: sample {i}: got {g}, want {e}"
                        );
                    }
                    for p in 0..(w * h) as usize {
                        let finite = got[p * ch as usize..(p + 1) * ch as usize]
                            .iter()
                            .all(|v| v.is_finite());
                        assert_eq!(finite, valid[p], "{method:?} pixel {p}: validity");
                        if valid[p] {
                            assert!(map.inside()[p], "{method:?} pixel {p}: valid but outside");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn the_vector_path_matches_warp_rigid_into_bit_for_bit() {
        // Widths that are multiples of the group size, rotations up to the
        // registration's range (and beyond, where groups fall back), with
        // and without the edge margin, a NaN and an infinity in the source.
        let (w, h) = (64u32, 40u32);
        for &(dx, dy, r) in &[
            (0.0, 0.0, 0.0),
            (3.37, -2.81, 2.7),
            (-7.9, 6.2, -3.3),
            (0.25, 0.75, 0.0),
            (1.1, -0.4, 6.9),
            (-2.0, 1.5, -12.0),
        ] {
            let t = Rigid::new(dx, dy, r);
            let mut img = texture(w, h, 1);
            img.data[17 * w as usize + 30] = f32::INFINITY;
            img.data[5 * w as usize + 9] = f32::NAN;
            let mut want = ImageF32::new(0, 0, 0);
            let mut valid = Vec::new();
            warp_rigid_into(&img, &t, Resample::Bilinear, &mut want, &mut valid).unwrap();
            for margin in [0.0, 3.0] {
                let map = WarpMap::with_margin(&t, w, h, Resample::Bilinear, margin);
                if r.abs() < 7.0 && margin > 0.0 {
                    assert!(
                        map.vector_fraction() > 0.75,
                        "{t:?}: only {:.2} of the pixels on the vector path",
                        map.vector_fraction()
                    );
                }
                // Planned, over bands of rows from just their source rows.
                for band in [0..w as usize * 8, w as usize * 8 + 5..w as usize * 29 + 3] {
                    let rows = map.source_rows(band.clone());
                    let plan = map.plan_mono(band.clone(), rows.clone());
                    let src = &img.data[rows.start * w as usize..rows.end * w as usize];
                    let mut out = vec![0f32; band.len()];
                    map.warp_planned(&plan, src, &mut out);
                    let mut reference = vec![0f32; (w * h) as usize];
                    map.warp_ch::<1>(&img.data, 1, &mut reference);
                    for (k, &g) in out.iter().enumerate() {
                        let e = reference[band.start + k];
                        assert!(
                            g.to_bits() == e.to_bits() || (g.is_nan() && e.is_nan()),
                            "{t:?} margin {margin}: planned pixel {}: got {g}, want {e}",
                            band.start + k
                        );
                    }
                }
                // Straight from f16 bytes (the texture rounded to f16 first),
                // against the decoded plane.
                let halves: Vec<half::f16> =
                    img.data.iter().map(|&v| half::f16::from_f32(v)).collect();
                let bytes: Vec<u8> = halves.iter().flat_map(|h| h.to_le_bytes()).collect();
                let decoded: Vec<f32> = halves
                    .iter()
                    .map(|h| {
                        let v = h.to_f32();
                        if v.is_finite() { v } else { f32::NAN }
                    })
                    .collect();
                let all = 0..(w * h) as usize;
                let plan = map.plan_mono(all.clone(), 0..h as usize);
                let mut direct = vec![0f32; all.len()];
                map.warp_planned_f16(&plan, &bytes, &mut direct);
                let mut via = vec![0f32; all.len()];
                map.warp_ch::<1>(&decoded, 1, &mut via);
                for p in all {
                    let (g, e) = (direct[p], via[p]);
                    assert!(
                        g.to_bits() == e.to_bits() || (g.is_nan() && e.is_nan()),
                        "{t:?} margin {margin}: f16 pixel {p}: got {g}, want {e}"
                    );
                }
                let mut got = Vec::new();
                map.warp_into(&img.data, 1, &mut got);
                let mut reference = vec![0f32; got.len()];
                map.warp_ch::<1>(&img.data, 1, &mut reference);
                for p in 0..(w * h) as usize {
                    let (g, e) = (got[p], reference[p]);
                    assert!(
                        g.to_bits() == e.to_bits() || (g.is_nan() && e.is_nan()),
                        "{t:?} margin {margin}: pixel {p}: got {g}, per-pixel taps {e}"
                    );
                    if map.inside()[p] {
                        let e = want.data[p];
                        assert!(
                            g.to_bits() == e.to_bits() || (g.is_nan() && e.is_nan()),
                            "{t:?} margin {margin}: pixel {p}: got {g}, warp_rigid_into {e}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn inside_is_the_geometry_only() {
        let t = Rigid {
            dx_px: 4.0,
            dy_px: 0.0,
            rotation_deg: 0.0,
        };
        let map = WarpMap::new(&t, 10, 3, Resample::Bilinear);
        // golden x = sample x + 4: golden columns 0..4 have no source.
        for y in 0..3 {
            for x in 0..10 {
                assert_eq!(map.inside()[y * 10 + x], x >= 4, "pixel ({x}, {y})");
            }
        }
        assert_eq!(map.inside_count(), 18);
    }
}
