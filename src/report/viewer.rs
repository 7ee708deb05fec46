//! The data behind the page's WebGL2 relighting viewer (`viewer.js`).
//!
//! The viewer relights golden and sample side by side, and their difference,
//! while the operator drags the light, with the same interpolation as the
//! renderer: `lighting::Grid::weights` (φ wrap, pole plane, clamps) times
//! `lighting::horizon_visibility`, transcribed line by line in `viewer.js`
//! and checked against the Rust weights by the browser test.
//!
//! What is embedded, and why so little:
//! - every situation is kept (the interpolation needs the whole grid, and a
//!   specular highlight lives in a few of them), plus the pole plane (the
//!   mean of ring 0) as one extra plane, as `GridWeights` suggests for
//!   renderers that hold planes as layers;
//! - the planes are area-downsampled so that both images together fit
//!   [`ViewerOptions::budget_bytes`] (≤ 128 px per side by default);
//! - the sample is warped into the golden frame first (`warp_rigid_into`
//!   with the registration of the comparison, the comparison's resampling)
//!   and divided by its per-situation gain, so the difference panel shows
//!   what inspection compared;
//! - values are stored as 8 bits of sqrt(v / scale) with one scale per plane
//!   (the plane's maximum): the square-root code spends its levels where the
//!   eye needs them and keeps dark grazing-light planes from collapsing to a
//!   few grey levels; decode is q² · scale;
//! - four channel-planes share one RGBA8 texel, planes are layers of a
//!   `TEXTURE_2D_ARRAY` (at most 256 layers, the WebGL2 minimum; more planes
//!   tile horizontally within a layer).
//!
//! The data file is a plain script assigning base64 strings
//! (`viewer-data.js`): `file://` pages may load scripts but Chromium blocks
//! `fetch`/XHR from them, and line PCs open reports from disk.

use super::ReportError;
use crate::abtf::AbtfReader;
use crate::golden::GoldenModel;
use crate::image_buf::ImageF32;
use crate::inspect::{Rigid, warp_rigid_into};
use crate::lighting::{Grid, Interpolation};
use crate::profile::Resample;
use rayon::prelude::*;
use std::path::Path;

/// Size limits of the embedded relighting data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewerOptions {
    /// Longest side of the downsampled planes, in pixels.
    pub max_side: u32,
    /// Bytes of the two packed images together (before base64, which adds
    /// a third).
    pub budget_bytes: usize,
}

impl Default for ViewerOptions {
    fn default() -> Self {
        Self {
            max_side: 128,
            budget_bytes: 12 << 20,
        }
    }
}

/// Most layers of a `TEXTURE_2D_ARRAY` every WebGL2 implementation offers.
pub const MAX_LAYERS: usize = 256;
/// Widest texture every WebGL2 implementation offers.
pub const MAX_TEXTURE_WIDTH: usize = 2048;

/// Downsampled, quantized golden and sample planes, packed for the viewer.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewerData {
    /// Plane size (downsampled).
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    /// Size of the golden frame the planes were downsampled from.
    pub source_width: u32,
    pub source_height: u32,
    pub thetas_deg: Vec<f64>,
    pub phis_deg: Vec<f64>,
    /// Situations (planes) of the ABTF; plane `situations` is the pole plane.
    pub situations: usize,
    /// Planes (of 4 channel-planes) per texture layer, side by side.
    pub tiles: usize,
    pub layers: usize,
    /// Per plane (situations + 1): decode scale, value = (q / 255)² · scale.
    pub scale_golden: Vec<f32>,
    pub scale_sample: Vec<f32>,
    /// Per plane: 99th percentile of the golden values (the viewer's
    /// automatic exposure is these, interpolated with the light's weights).
    pub white: Vec<f32>,
    /// RGBA8 texels, layer-major, then rows (top first), then columns.
    pub golden: Vec<u8>,
    pub sample: Vec<u8>,
    /// Per pixel 255 where the warped sample is valid.
    pub mask: Vec<u8>,
    /// The sample is looked up at golden φ plus this (−`azimuth_compensation_deg`
    /// of the comparison, so the viewer shows the sample as compare judged it).
    pub sample_phi_offset_deg: f64,
    /// A scattered (dome, `.lp`) table: its triangulation, which `viewer.js`
    /// interpolates over as `lighting::Triangulation::weights_at` does
    /// (`thetas_deg` and `phis_deg` are then empty). `None` for a grid.
    pub scattered: Option<ScatteredMeta>,
}

/// What `viewer.js` needs to interpolate a scattered table: a transcription
/// of [`crate::lighting::Triangulation`] (projected vertices, the situations
/// each vertex stands for, triangles, hull edges), and every situation's
/// direction for the dome display.
#[derive(Debug, Clone, PartialEq)]
pub struct ScatteredMeta {
    /// Projected position of each vertex on the unit disk.
    pub verts: Vec<[f64; 2]>,
    /// Per vertex, the situations it stands for (near-duplicates merged).
    pub members: Vec<Vec<u32>>,
    /// Vertex indices, counter-clockwise.
    pub tris: Vec<[u32; 3]>,
    /// The boundary: hull edges (or the chain of collinear vertices).
    pub hull: Vec<[u32; 2]>,
    /// (θ, φ) in degrees of each situation.
    pub dirs_deg: Vec<[f64; 2]>,
}

impl ScatteredMeta {
    /// The transcription of `table`'s triangulation; `None` for a grid or an
    /// empty table.
    pub fn of(table: &crate::lighting::SituationTable) -> Option<Self> {
        let t = table.triangulation()?;
        let nv = t.vertex_count();
        Some(Self {
            verts: (0..nv).filter_map(|v| t.vertex(v)).collect(),
            members: (0..nv).map(|v| t.members(v).to_vec()).collect(),
            tris: t.triangles().to_vec(),
            hull: t.hull().to_vec(),
            dirs_deg: table
                .situations()
                .iter()
                .map(|s| [s.theta_deg, s.phi_deg])
                .collect(),
        })
    }
}

fn data_err(path: &Path, message: impl std::fmt::Display) -> ReportError {
    ReportError::Data {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// Output size for a `w` × `h` frame of `planes` channel-planes per image.
fn target_size(w: u32, h: u32, planes: usize, opts: &ViewerOptions) -> (u32, u32) {
    let side = f64::from(w.max(h).max(1));
    let per_image = (opts.budget_bytes / 2) as f64;
    let by_budget = (per_image / (planes.max(1) as f64 * f64::from(w) * f64::from(h))).sqrt();
    let s = (f64::from(opts.max_side) / side).min(by_budget).min(1.0);
    let dw = ((f64::from(w) * s).floor() as u32).max(1);
    let dh = ((f64::from(h) * s).floor() as u32).max(1);
    (dw, dh)
}

/// Source index ranges of each output cell of an area downsample n → m.
fn boxes(n: u32, m: u32) -> Vec<(usize, usize)> {
    (0..m)
        .map(|o| {
            let a = (u64::from(o) * u64::from(n) / u64::from(m)) as usize;
            let b = ((u64::from(o) + 1) * u64::from(n) / u64::from(m)) as usize;
            (a, b.max(a + 1).min(n as usize))
        })
        .collect()
}

/// Area-average `src` (w × h × ch) into the boxes; pixels with `valid`
/// false (or a non-finite channel) are left out of their box. Returns the
/// values and, per output pixel, the fraction of valid source pixels.
///
/// Streams the source row by row (each source pixel visited once, in memory
/// order), accumulating one output row; a span that is valid and finite as
/// a whole is summed without per-pixel checks.
fn downsample(
    src: &[f32],
    w: usize,
    ch: usize,
    valid: Option<&[bool]>,
    bx: &[(usize, usize)],
    by: &[(usize, usize)],
) -> (Vec<f32>, Vec<f32>) {
    let dw = bx.len();
    let mut out = vec![0f32; dw * by.len() * ch];
    let mut frac = vec![0f32; dw * by.len()];
    let mut acc = vec![0f32; dw * ch];
    let mut cnt = vec![0u32; dw];
    for (oy, &(y0, y1)) in by.iter().enumerate() {
        acc.iter_mut().for_each(|a| *a = 0.0);
        cnt.iter_mut().for_each(|c| *c = 0);
        for y in y0..y1 {
            let row = &src[y * w * ch..(y + 1) * w * ch];
            let vrow = valid.map(|v| &v[y * w..(y + 1) * w]);
            for (ox, &(x0, x1)) in bx.iter().enumerate() {
                let span = &row[x0 * ch..x1 * ch];
                // Fast path: the whole span is valid and finite (a NaN or
                // infinity makes the sum non-finite).
                let all_valid = vrow.is_none_or(|v| v[x0..x1].iter().all(|&b| b));
                if all_valid && span.iter().sum::<f32>().is_finite() {
                    cnt[ox] += (x1 - x0) as u32;
                    for px in span.chunks_exact(ch) {
                        for (a, &v) in acc[ox * ch..ox * ch + ch].iter_mut().zip(px) {
                            *a += v;
                        }
                    }
                    continue;
                }
                for (k, px) in span.chunks_exact(ch).enumerate() {
                    if vrow.is_some_and(|v| !v[x0 + k]) || px.iter().any(|v| !v.is_finite()) {
                        continue;
                    }
                    cnt[ox] += 1;
                    for (a, &v) in acc[ox * ch..ox * ch + ch].iter_mut().zip(px) {
                        *a += v;
                    }
                }
            }
        }
        for (ox, &(x0, x1)) in bx.iter().enumerate() {
            let o = oy * dw + ox;
            let total = ((x1 - x0) * (y1 - y0)) as f32;
            let n = cnt[ox];
            frac[o] = if total > 0.0 { n as f32 / total } else { 0.0 };
            if n > 0 {
                let inv = 1.0 / n as f32;
                for c in 0..ch {
                    out[o * ch + c] = acc[ox * ch + c] * inv;
                }
            }
        }
    }
    (out, frac)
}

/// The `q`-th quantile (0..1) of the finite values (0 when none).
fn quantile(values: &[f32], q: f64) -> f32 {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return 0.0;
    }
    let k = ((v.len() - 1) as f64 * q).round() as usize;
    let (_, x, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    *x
}

/// Decode scale of a plane: its largest value (never 0, so decode is finite).
fn plane_scale(values: &[f32]) -> f32 {
    let m = values
        .iter()
        .copied()
        .filter(|x| x.is_finite())
        .fold(0f32, f32::max);
    if m > 1e-20 { m } else { 1e-20 }
}

/// 8-bit square-root code of v / scale.
fn encode(v: f32, scale: f32) -> u8 {
    let t = if v.is_finite() && v > 0.0 {
        (v / scale).min(1.0).sqrt()
    } else {
        0.0
    };
    (t * 255.0).round() as u8
}

/// Inverse of [`encode`] (what the shader does).
pub fn decode(q: u8, scale: f32) -> f32 {
    let t = f32::from(q) / 255.0;
    t * t * scale
}

/// Texture layout for `cplanes` channel-planes of `w` × `h`: (tiles per
/// layer, layers).
fn layout(cplanes: usize, w: u32) -> Option<(usize, usize)> {
    let groups = cplanes.div_ceil(4);
    let tiles = groups.div_ceil(MAX_LAYERS).max(1);
    if tiles * w as usize > MAX_TEXTURE_WIDTH {
        return None;
    }
    Some((tiles, groups.div_ceil(tiles)))
}

/// Pack planes (each `w*h*ch`, interleaved) into the RGBA8 array layout.
fn pack(planes: &[Vec<u8>], w: usize, h: usize, ch: usize, tiles: usize, layers: usize) -> Vec<u8> {
    let tex_w = w * tiles;
    let mut out = vec![0u8; tex_w * h * layers * 4];
    for (s, plane) in planes.iter().enumerate() {
        for c in 0..ch {
            let cp = s * ch + c;
            let (g, comp) = (cp / 4, cp % 4);
            let (layer, tx) = (g / tiles, g % tiles);
            for y in 0..h {
                let row = (layer * h + y) * tex_w + tx * w;
                for x in 0..w {
                    out[(row + x) * 4 + comp] = plane[(y * w + x) * ch + c];
                }
            }
        }
    }
    out
}

impl ViewerData {
    /// Build the viewer data of a comparison: the golden model's mean and
    /// the sample warped by `golden_from_sample` with `resample`, each
    /// situation divided by its gain (`gains[i]`, 1 where absent).
    pub fn build(
        golden: &GoldenModel,
        sample: &AbtfReader,
        golden_from_sample: &Rigid,
        gains: &[f64],
        resample: Resample,
        opts: &ViewerOptions,
    ) -> Result<Self, ReportError> {
        let gh = golden.header();
        let gpath = golden.dir().join("mean.abtf");
        // A grid is interpolated with `Grid::weights` (and its pole plane), a
        // scattered table over its triangulation; the page transcribes both.
        let (grid, scattered) = match gh.situations.interpolation() {
            Some(Interpolation::Grid(g)) => (Some(g.clone()), None),
            Some(Interpolation::Scattered(_)) => {
                let Some(meta) = ScatteredMeta::of(&gh.situations) else {
                    return Err(data_err(&gpath, "the situation table has no triangulation"));
                };
                (None, Some(meta))
            }
            None => return Err(data_err(&gpath, "the situation table is empty")),
        };
        let sh = sample.header();
        if (sh.width, sh.height, sh.channels) != (gh.width, gh.height, gh.channels)
            || sample.plane_count() != golden.situation_count()
        {
            return Err(data_err(
                sample.path(),
                format!(
                    "sample is {}x{}x{} with {} situations, golden {}x{}x{} with {}",
                    sh.width,
                    sh.height,
                    sh.channels,
                    sample.plane_count(),
                    gh.width,
                    gh.height,
                    gh.channels,
                    golden.situation_count()
                ),
            ));
        }
        let (w, h, ch) = (gh.width, gh.height, gh.channels as usize);
        let n = golden.situation_count();
        let (dw, dh) = target_size(w, h, (n + 1) * ch, opts);
        let Some((tiles, layers)) = layout((n + 1) * ch, dw) else {
            return Err(data_err(&gpath, "too many situations for a WebGL2 texture"));
        };
        let bx = boxes(w, dw);
        let by = boxes(h, dh);
        let spp = w as usize * h as usize * ch;

        struct Planes {
            golden: Vec<f32>,
            sample: Vec<f32>,
            valid: Vec<f32>,
        }
        let planes: Vec<Planes> = (0..n)
            .into_par_iter()
            .map_init(
                || {
                    (
                        vec![0f32; spp],
                        ImageF32::new(w, h, ch as u32),
                        ImageF32::new(0, 0, 0),
                        Vec::new(),
                    )
                },
                |(mean, simg, warped, valid), i| -> Result<Planes, ReportError> {
                    golden
                        .mean_plane(i, mean)
                        .map_err(|e| data_err(&gpath, e))?;
                    let (g, _) = downsample(mean, w as usize, ch, None, &bx, &by);
                    sample
                        .read_plane_f32(i, &mut simg.data)
                        .map_err(|e| data_err(sample.path(), e))?;
                    warp_rigid_into(simg, golden_from_sample, resample, warped, valid)
                        .map_err(|e| data_err(sample.path(), e))?;
                    let (mut s, frac) =
                        downsample(&warped.data, w as usize, ch, Some(valid), &bx, &by);
                    let gain = gains.get(i).copied().filter(|g| g.is_finite() && *g > 0.0);
                    if let Some(g) = gain {
                        let inv = (1.0 / g) as f32;
                        s.iter_mut().for_each(|v| *v *= inv);
                    }
                    Ok(Planes {
                        golden: g,
                        sample: s,
                        valid: frac,
                    })
                },
            )
            .collect::<Result<_, _>>()?;

        // The pole plane: mean of ring 0 (every φ at the first θ), as
        // `GridWeights::pole` defines it. A scattered table never weights it
        // (the triangulation is exact at its situations and takes the nearest
        // hull point outside them); it holds the mean of all situations so
        // that the layout stays the same.
        let ring0: Vec<usize> = match &grid {
            Some(grid) => (0..grid.n_phi()).map(|ip| grid.index(0, ip)).collect(),
            None => (0..n).collect(),
        };
        let mean_of = |pick: &dyn Fn(&Planes) -> &Vec<f32>| -> Vec<f32> {
            let len = pick(&planes[0]).len();
            let mut acc = vec![0f64; len];
            for &k in &ring0 {
                for (a, &v) in acc.iter_mut().zip(pick(&planes[k])) {
                    *a += f64::from(v);
                }
            }
            acc.iter()
                .map(|a| (a / ring0.len() as f64) as f32)
                .collect()
        };
        let pole_g = mean_of(&|p| &p.golden);
        let pole_s = mean_of(&|p| &p.sample);

        let mask: Vec<u8> = planes[0]
            .valid
            .iter()
            .map(|&f| if f >= 0.5 { 255 } else { 0 })
            .collect();
        let quantize = |values: &[f32], masked: bool| -> (Vec<u8>, f32) {
            let scale = plane_scale(values);
            let q = values
                .iter()
                .enumerate()
                .map(|(k, &v)| {
                    if masked && mask[k / ch] == 0 {
                        0
                    } else {
                        encode(v, scale)
                    }
                })
                .collect();
            (q, scale)
        };
        let golden_src: Vec<&[f32]> = planes
            .iter()
            .map(|p| p.golden.as_slice())
            .chain(std::iter::once(pole_g.as_slice()))
            .collect();
        let sample_src: Vec<&[f32]> = planes
            .iter()
            .map(|p| p.sample.as_slice())
            .chain(std::iter::once(pole_s.as_slice()))
            .collect();
        let (gq, scale_golden): (Vec<Vec<u8>>, Vec<f32>) =
            golden_src.par_iter().map(|p| quantize(p, false)).unzip();
        let (sq, scale_sample): (Vec<Vec<u8>>, Vec<f32>) =
            sample_src.par_iter().map(|p| quantize(p, true)).unzip();
        let white: Vec<f32> = golden_src.par_iter().map(|p| quantile(p, 0.99)).collect();
        let (dwu, dhu) = (dw as usize, dh as usize);
        let (golden_packed, sample_packed) = rayon::join(
            || pack(&gq, dwu, dhu, ch, tiles, layers),
            || pack(&sq, dwu, dhu, ch, tiles, layers),
        );
        Ok(Self {
            width: dw,
            height: dh,
            channels: ch as u32,
            source_width: w,
            source_height: h,
            thetas_deg: grid
                .as_ref()
                .map(|g| g.thetas_deg.clone())
                .unwrap_or_default(),
            phis_deg: grid
                .as_ref()
                .map(|g| g.phis_deg.clone())
                .unwrap_or_default(),
            situations: n,
            tiles,
            layers,
            scale_golden,
            scale_sample,
            white,
            golden: golden_packed,
            sample: sample_packed,
            mask,
            sample_phi_offset_deg: 0.0,
            scattered,
        })
    }

    /// The decoded value of `image` (golden or sample bytes) at plane `s`,
    /// channel `c`, pixel (x, y): what the shader's fetch returns.
    pub fn value(&self, golden: bool, s: usize, c: usize, x: usize, y: usize) -> f32 {
        let (bytes, scale) = if golden {
            (&self.golden, &self.scale_golden)
        } else {
            (&self.sample, &self.scale_sample)
        };
        let (w, h, ch) = (
            self.width as usize,
            self.height as usize,
            self.channels as usize,
        );
        let cp = s * ch + c;
        let (g, comp) = (cp / 4, cp % 4);
        let (layer, tx) = (g / self.tiles, g % self.tiles);
        let tex_w = w * self.tiles;
        let i = (((layer * h + y) * tex_w) + tx * w + x) * 4 + comp;
        decode(bytes[i], scale[s])
    }

    /// The grid of the embedded planes (empty for a scattered table).
    pub fn grid(&self) -> Grid {
        Grid {
            thetas_deg: self.thetas_deg.clone(),
            phis_deg: self.phis_deg.clone(),
        }
    }

    /// The metadata the script needs (numbers only: nothing in it comes from
    /// an operator, so the file cannot carry markup or script).
    pub fn meta_json(&self) -> serde_json::Value {
        serde_json::json!({
            "format": "abtf-inspect-viewer",
            "version": 1,
            "encoding": "sqrt-u8",
            "width": self.width,
            "height": self.height,
            "channels": self.channels,
            "source_width": self.source_width,
            "source_height": self.source_height,
            "thetas_deg": self.thetas_deg,
            "phis_deg": self.phis_deg,
            "situations": self.situations,
            "pole_plane": self.situations,
            "tiles": self.tiles,
            "layers": self.layers,
            "tex_width": self.width as usize * self.tiles,
            "scale_golden": self.scale_golden,
            "scale_sample": self.scale_sample,
            "white": self.white,
            "horizon_fade_deg": crate::lighting::HORIZON_FADE_DEG,
            "sample_phi_offset_deg": self.sample_phi_offset_deg,
            "scattered": self.scattered.as_ref().map(|t| serde_json::json!({
                "verts": t.verts,
                "members": t.members,
                "tris": t.tris,
                "hull": t.hull,
                "dirs_deg": t.dirs_deg,
            })),
        })
    }

    /// `viewer-data.js`: one assignment of the metadata and the base64 data.
    pub fn to_script(&self) -> String {
        let mut s = String::with_capacity(
            (self.golden.len() + self.sample.len() + self.mask.len()) * 4 / 3 + 4096,
        );
        s.push_str("// abtf-inspect relighting data (generated; see docs/report.md)\n");
        s.push_str("window.ABTF_VIEWER_DATA = {\"meta\": ");
        s.push_str(&self.meta_json().to_string());
        s.push_str(",\n\"golden\": \"");
        base64_into(&self.golden, &mut s);
        s.push_str("\",\n\"sample\": \"");
        base64_into(&self.sample, &mut s);
        s.push_str("\",\n\"mask\": \"");
        base64_into(&self.mask, &mut s);
        s.push_str("\"};\n");
        s
    }
}

/// Standard base64 (RFC 4648, padded), appended to `out`.
pub fn base64_into(bytes: &[u8], out: &mut String) {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut buf = Vec::with_capacity(bytes.len().div_ceil(3) * 4);
    let mut chunks = bytes.chunks_exact(3);
    for c in &mut chunks {
        let v = (u32::from(c[0]) << 16) | (u32::from(c[1]) << 8) | u32::from(c[2]);
        buf.extend_from_slice(&[
            A[(v >> 18) as usize & 63],
            A[(v >> 12) as usize & 63],
            A[(v >> 6) as usize & 63],
            A[v as usize & 63],
        ]);
    }
    let rest = chunks.remainder();
    if !rest.is_empty() {
        let b1 = rest.get(1).copied().unwrap_or(0);
        let v = (u32::from(rest[0]) << 16) | (u32::from(b1) << 8);
        buf.push(A[(v >> 18) as usize & 63]);
        buf.push(A[(v >> 12) as usize & 63]);
        buf.push(if rest.len() == 2 {
            A[(v >> 6) as usize & 63]
        } else {
            b'='
        });
        buf.push(b'=');
    }
    // The alphabet is ASCII, so this never fails.
    out.push_str(std::str::from_utf8(&buf).unwrap_or_default());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (input, want) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            let mut s = String::new();
            base64_into(input.as_bytes(), &mut s);
            assert_eq!(s, want, "base64({input:?})");
        }
    }

    #[test]
    fn sqrt_code_round_trips_within_a_level() {
        let scale = 7.5f32;
        for k in 0..=100 {
            let v = scale * k as f32 / 100.0;
            let d = decode(encode(v, scale), scale);
            // One code step of sqrt(v/scale) is 1/255: |Δv| ≤ 2·sqrt(v/s)/255·s + s/255².
            let tol = 2.0 * (v / scale).sqrt() / 255.0 * scale + scale / 65025.0;
            assert!(
                (d - v).abs() <= tol,
                "v = {v}: decoded {d}, tolerance {tol}"
            );
        }
        assert_eq!(encode(f32::NAN, 1.0), 0);
        assert_eq!(encode(-1.0, 1.0), 0);
        assert_eq!(encode(9.0, 1.0), 255);
    }

    #[test]
    fn budget_sets_the_size() {
        let o = ViewerOptions::default();
        // default.toml: 480 situations + pole, mono, 256².
        let (w, h) = target_size(256, 256, 481, &o);
        assert!(w <= 128 && w == h, "{w}x{h}");
        let bytes = 2 * 481usize.div_ceil(4) * 4 * (w * h) as usize;
        assert!(
            bytes <= o.budget_bytes + 8 * (w * h) as usize,
            "{bytes} bytes for {w}²"
        );
        // quick.toml: small enough to keep 128² whole.
        assert_eq!(target_size(128, 128, 81, &o), (128, 128));
        assert_eq!(target_size(64, 32, 81, &o), (64, 32));
    }

    #[test]
    fn downsample_averages_valid_pixels_per_box() {
        // 4×2, 2 channels → 2×1; pixel (1, 0) invalid, (3, 1) NaN.
        let src: Vec<f32> = (0..16).map(|k| k as f32).collect();
        let mut src = src;
        src[(4 + 3) * 2] = f32::NAN;
        let mut valid = vec![true; 8];
        valid[1] = false;
        let (out, frac) = downsample(&src, 4, 2, Some(&valid), &boxes(4, 2), &boxes(2, 1));
        // Box 0: pixels (0,0), (0,1), (1,1) → channel 0 values 0, 8, 10.
        assert_eq!(out[0], 6.0, "box 0 channel 0: {out:?}");
        assert_eq!(out[1], 7.0, "box 0 channel 1: {out:?}");
        // Box 1: pixels (2,0), (3,0), (2,1) → 4, 6, 12.
        assert!(
            (out[2] - 22.0 / 3.0).abs() < 1e-6,
            "box 1 channel 0: {out:?}"
        );
        assert_eq!(frac, vec![0.75, 0.75]);
        let (out, frac) = downsample(&[1.0, 3.0], 2, 1, None, &boxes(2, 1), &boxes(1, 1));
        assert_eq!((out, frac), (vec![2.0], vec![1.0]));
    }

    #[test]
    fn boxes_cover_the_source_once() {
        for (n, m) in [(256, 114), (128, 128), (7, 3), (5, 5), (3, 1)] {
            let b = boxes(n, m);
            assert_eq!(b.len(), m as usize);
            assert_eq!(b[0].0, 0);
            assert_eq!(b[m as usize - 1].1, n as usize);
            for w in b.windows(2) {
                assert_eq!(w[0].1, w[1].0, "{n}→{m}: gap or overlap at {w:?}");
            }
        }
    }

    #[test]
    fn pack_places_every_channel_plane() {
        // 3 planes of 2×1, 3 channels: 9 channel-planes → 3 groups.
        let planes: Vec<Vec<u8>> = (0..3u8)
            .map(|s| (0..6u8).map(|k| s * 10 + k).collect())
            .collect();
        let (tiles, layers) = layout(9, 2).expect("fits");
        assert_eq!((tiles, layers), (1, 3));
        let packed = pack(&planes, 2, 1, 3, tiles, layers);
        let d = ViewerData {
            width: 2,
            height: 1,
            channels: 3,
            source_width: 2,
            source_height: 1,
            thetas_deg: vec![],
            phis_deg: vec![],
            situations: 2,
            tiles,
            layers,
            scale_golden: vec![255.0 * 255.0; 3],
            scale_sample: vec![1.0; 3],
            white: vec![1.0; 3],
            golden: packed,
            sample: vec![],
            mask: vec![],
            sample_phi_offset_deg: 0.0,
            scattered: None,
        };
        for (s, plane) in planes.iter().enumerate() {
            for c in 0..3 {
                for x in 0..2 {
                    let want = f32::from(plane[x * 3 + c]);
                    let got = d.value(true, s, c, x, 0);
                    assert!(
                        (got - want * want).abs() < 1e-2,
                        "plane {s} channel {c} pixel {x}: {got} vs {}",
                        want * want
                    );
                }
            }
        }
        // Many planes tile within a layer instead of exceeding 256 layers.
        let (tiles, layers) = layout(481 * 3, 128).expect("fits");
        assert!(
            layers <= MAX_LAYERS && tiles == 2,
            "{tiles} tiles, {layers} layers"
        );
    }
}
