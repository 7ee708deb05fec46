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
        Self {
            width,
            height,
            inside,
            inside_count,
            taps,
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
