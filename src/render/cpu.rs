//! The CPU reference renderer: a small rasterizer (perspective-correct
//! attributes at pixel centres, depth test) and [`super::shade`] per pixel,
//! rows in parallel.
//!
//! Why keep a CPU renderer next to wgpu: it is the definition the GPU output
//! is tested against (same geometry, same weights from
//! [`crate::lighting::Grid::weights`] or, for scattered tables,
//! [`crate::lighting::Triangulation::weights_dir`], same sampler rule and
//! sRGB encoder),
//! and the fallback on a machine without any adapter. It is not meant to be
//! fast; the GPU path is.
//!
//! Clipping is per pixel against the depth range; triangles with a vertex
//! behind the eye (w ≤ 0) are skipped, which only matters for a camera
//! placed inside the mesh (the orbit camera keeps its near plane outside).

use super::scene::{Light, Mesh};
use super::shade;
use super::texture::{Plane, RelightTexture};
use super::{Frame, FrameSpec, FrameStats, Output, Pixels, RenderError};
use crate::lighting::Interpolation;
use glam::{Mat4, Vec3, Vec4};
use rayon::prelude::*;
use std::time::Instant;

/// The surface seen at one pixel centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fragment {
    pub uv: [f32; 2],
    pub pos: Vec3,
    /// Interpolated (not normalized) vertex normal.
    pub normal: Vec3,
    /// Interpolated vertex tangent (xyz, sign).
    pub tangent: [f32; 4],
    /// The triangle's geometric normal (fallback for a degenerate normal).
    pub face_normal: Vec3,
}

/// What the rasterizer sees per pixel: `frags[y * width + x]`.
#[derive(Debug, Clone)]
pub struct GBuffer {
    pub width: u32,
    pub height: u32,
    pub frags: Vec<Option<Fragment>>,
}

/// Rasterize `mesh` with `clip_from_world` into a `width` × `height`
/// G-buffer (pixel centres at (x + 0.5, y + 0.5), y down, as wgpu).
pub fn rasterize(mesh: &Mesh, clip_from_world: Mat4, width: u32, height: u32) -> GBuffer {
    let npx = width as usize * height as usize;
    let mut target = Dense {
        depth: vec![f32::INFINITY; npx],
        frags: vec![None; npx],
    };
    rasterize_into(mesh, clip_from_world, width, height, &mut target);
    GBuffer {
        width,
        height,
        frags: target.frags,
    }
}

/// Where the rasterizer writes: which pixels it covers, their depth so far,
/// and the nearest fragment.
trait RasterTarget {
    /// Whether pixel (x, y) is wanted at all.
    fn admits(&self, x: u32, y: u32) -> bool;
    /// Whether any pixel of the rectangle x0..=x1 × y0..=y1 may be wanted
    /// (a triangle whose box holds none is skipped).
    fn admits_any(&self, x0: u32, y0: u32, x1: u32, y1: u32) -> bool;
    /// The depth stored at pixel `i` (+∞ when none).
    fn depth(&self, i: usize) -> f32;
    fn put(&mut self, i: usize, z: f32, f: Fragment);
}

/// Every pixel, dense (the renderer's G-buffer).
struct Dense {
    depth: Vec<f32>,
    frags: Vec<Option<Fragment>>,
}

impl RasterTarget for Dense {
    #[inline(always)]
    fn admits(&self, _: u32, _: u32) -> bool {
        true
    }
    #[inline(always)]
    fn admits_any(&self, _: u32, _: u32, _: u32, _: u32) -> bool {
        true
    }
    #[inline(always)]
    fn depth(&self, i: usize) -> f32 {
        self.depth[i]
    }
    #[inline(always)]
    fn put(&mut self, i: usize, z: f32, f: Fragment) {
        self.depth[i] = z;
        self.frags[i] = Some(f);
    }
}

/// The pixels of a full-resolution frame whose cell of a coarse grid
/// (`cells_w` × `cells_h` over the same view) is flagged, sparse: the
/// needed set's refinement along silhouettes and creases.
struct Sparse<'a> {
    width: u32,
    height: u32,
    cells_w: u32,
    cells_h: u32,
    flagged: &'a [bool],
    frags: std::collections::HashMap<usize, (f32, Fragment)>,
}

impl Sparse<'_> {
    /// The coarse cell holding pixel (x, y): the one whose view footprint
    /// contains the pixel centre.
    #[inline]
    fn cell_xy(&self, x: u32, y: u32) -> (usize, usize) {
        let cx = ((u64::from(x) * 2 + 1) * u64::from(self.cells_w) / (2 * u64::from(self.width)))
            .min(u64::from(self.cells_w) - 1);
        let cy = ((u64::from(y) * 2 + 1) * u64::from(self.cells_h) / (2 * u64::from(self.height)))
            .min(u64::from(self.cells_h) - 1);
        (cx as usize, cy as usize)
    }

    #[inline]
    fn cell_of(&self, x: u32, y: u32) -> usize {
        let (cx, cy) = self.cell_xy(x, y);
        cy * self.cells_w as usize + cx
    }
}

impl RasterTarget for Sparse<'_> {
    #[inline]
    fn admits(&self, x: u32, y: u32) -> bool {
        self.flagged[self.cell_of(x, y)]
    }
    fn admits_any(&self, x0: u32, y0: u32, x1: u32, y1: u32) -> bool {
        let ((cx0, cy0), (cx1, cy1)) = (self.cell_xy(x0, y0), self.cell_xy(x1, y1));
        let cw = self.cells_w as usize;
        (cy0..=cy1).any(|cy| {
            self.flagged[cy * cw + cx0..=cy * cw + cx1]
                .iter()
                .any(|&f| f)
        })
    }
    fn depth(&self, i: usize) -> f32 {
        self.frags.get(&i).map_or(f32::INFINITY, |e| e.0)
    }
    fn put(&mut self, i: usize, z: f32, f: Fragment) {
        self.frags.insert(i, (z, f));
    }
}

/// The rasterizer proper (see [`rasterize`]), into any target.
fn rasterize_into<T: RasterTarget>(
    mesh: &Mesh,
    clip_from_world: Mat4,
    width: u32,
    height: u32,
    target: &mut T,
) {
    let (wf, hf) = (width as f32, height as f32);
    let clip: Vec<Vec4> = mesh
        .vertices
        .iter()
        .map(|v| clip_from_world * Vec3::from_array(v.position).extend(1.0))
        .collect();
    for tri in mesh.indices.chunks_exact(3) {
        let idx = [tri[0] as usize, tri[1] as usize, tri[2] as usize];
        if idx.iter().any(|&i| i >= clip.len()) {
            continue;
        }
        let c = idx.map(|i| clip[i]);
        if c.iter()
            .any(|v| v.w.is_nan() || v.w <= 1e-6 || !v.is_finite())
        {
            continue;
        }
        // Screen positions (pixels, y down) and NDC depth.
        let s = c.map(|v| {
            let inv = 1.0 / v.w;
            Vec3::new(
                (v.x * inv + 1.0) * 0.5 * wf,
                (1.0 - v.y * inv) * 0.5 * hf,
                v.z * inv,
            )
        });
        let edge = |a: Vec3, b: Vec3, px: f32, py: f32| {
            (px - a.x) * (b.y - a.y) - (py - a.y) * (b.x - a.x)
        };
        let area = edge(s[0], s[1], s[2].x, s[2].y);
        if !area.is_finite() || area.abs() <= 1e-12 {
            continue;
        }
        let minx = s.iter().map(|v| v.x).fold(f32::INFINITY, f32::min);
        let maxx = s.iter().map(|v| v.x).fold(f32::NEG_INFINITY, f32::max);
        let miny = s.iter().map(|v| v.y).fold(f32::INFINITY, f32::min);
        let maxy = s.iter().map(|v| v.y).fold(f32::NEG_INFINITY, f32::max);
        let x0 = ((minx - 0.5).ceil().max(0.0)) as u32;
        let y0 = ((miny - 0.5).ceil().max(0.0)) as u32;
        let x1 = ((maxx - 0.5).floor().min(wf - 1.0)).max(-1.0);
        let y1 = ((maxy - 0.5).floor().min(hf - 1.0)).max(-1.0);
        if x1 < 0.0 || y1 < 0.0 {
            continue;
        }
        let (x1, y1) = (x1 as u32, y1 as u32);
        if x0 > x1 || y0 > y1 || !target.admits_any(x0, y0, x1, y1) {
            continue;
        }
        let v = idx.map(|i| &mesh.vertices[i]);
        let p = v.map(|v| Vec3::from_array(v.position));
        let face_normal = (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
        let inv_w = c.map(|v| 1.0 / v.w);
        for y in y0..=y1 {
            let py = y as f32 + 0.5;
            for x in x0..=x1 {
                if !target.admits(x, y) {
                    continue;
                }
                let px = x as f32 + 0.5;
                let b0 = edge(s[1], s[2], px, py) / area;
                let b1 = edge(s[2], s[0], px, py) / area;
                let b2 = edge(s[0], s[1], px, py) / area;
                if b0 < 0.0 || b1 < 0.0 || b2 < 0.0 {
                    continue;
                }
                let z = b0 * s[0].z + b1 * s[1].z + b2 * s[2].z;
                if !(0.0..=1.0).contains(&z) {
                    continue;
                }
                let i = y as usize * width as usize + x as usize;
                if z >= target.depth(i) {
                    continue;
                }
                // Perspective-correct weights.
                let q = [b0 * inv_w[0], b1 * inv_w[1], b2 * inv_w[2]];
                let qs = q[0] + q[1] + q[2];
                let q = if qs > 0.0 {
                    q.map(|x| x / qs)
                } else {
                    [b0, b1, b2]
                };
                let lerp3 = |f: &dyn Fn(usize) -> Vec3| f(0) * q[0] + f(1) * q[1] + f(2) * q[2];
                let pos = lerp3(&|k| p[k]);
                let normal = lerp3(&|k| Vec3::from_array(v[k].normal));
                let t = lerp3(&|k| Vec3::new(v[k].tangent[0], v[k].tangent[1], v[k].tangent[2]));
                let sign = v[0].tangent[3] * q[0] + v[1].tangent[3] * q[1] + v[2].tangent[3] * q[2];
                let uv = [
                    v[0].uv[0] * q[0] + v[1].uv[0] * q[1] + v[2].uv[0] * q[2],
                    v[0].uv[1] * q[0] + v[1].uv[1] * q[1] + v[2].uv[1] * q[2],
                ];
                target.put(
                    i,
                    z,
                    Fragment {
                        uv,
                        pos,
                        normal,
                        tangent: [t.x, t.y, t.z, sign],
                        face_normal,
                    },
                );
            }
        }
    }
}

/// The rotation (cos, sin) of a texture's azimuth offset.
pub(crate) fn offset_of(texture: &RelightTexture) -> (f32, f32) {
    let (s, c) = texture.azimuth_offset_deg().to_radians().sin_cos();
    (c as f32, s as f32)
}

fn frame_of(f: &Fragment) -> (Vec3, Vec3, Vec3) {
    // The shader has no face normal: both fall back to +z.
    shade::tangent_frame(f.normal, f.tangent, Vec3::Z)
}

/// Which situations (and whether the pole plane) the fragments of `gb` can
/// reach under `lights`, with `margin_deg` of slack in θ and φ.
pub fn needed_situations(
    gb: &GBuffer,
    interp: Interpolation<'_>,
    lights: &[Light],
    offset: (f32, f32),
    margin_deg: f64,
) -> (Vec<usize>, bool) {
    let n = shade::situation_count(interp);
    let (need, pole) = gb
        .frags
        .par_chunks(gb.width.max(1) as usize)
        .fold(
            || (vec![false; n], false),
            |(mut need, mut pole), row| {
                for f in row.iter().flatten() {
                    let frame = frame_of(f);
                    for light in lights {
                        if let Some((l, _)) = shade::light_at(light, f.pos) {
                            let lt = shade::to_tangent(l, frame, offset);
                            shade::mark_needed_in(interp, lt, margin_deg, &mut need, &mut pole);
                        }
                    }
                }
                (need, pole)
            },
        )
        .reduce(
            || (vec![false; n], false),
            |(mut a, pa), (b, pb)| {
                a.iter_mut().zip(b).for_each(|(x, y)| *x |= y);
                (a, pa || pb)
            },
        );
    let list = need
        .iter()
        .enumerate()
        .filter_map(|(k, &b)| b.then_some(k))
        .collect();
    (list, pole)
}

/// The largest side of the G-buffer the GPU path computes its needed set
/// from (the frame itself may be larger).
pub const NEEDED_SET_MAX_SIDE: u32 = 256;

/// Slack of the needed set for the GPU's f32 arithmetic (degrees).
const NEEDED_EPS_DEG: f64 = 0.05;

/// A coarse sample whose light direction differs from a neighbour's by
/// more than this (degrees) is refined at full resolution instead of
/// widening its margin (creases, occlusion edges, strong curvature).
const REFINE_DEG: f32 = 3.0;

/// The needed set of a frame for the GPU upload: every situation (and the
/// pole plane) that a full-resolution fragment can reach, computed from a
/// G-buffer at most [`NEEDED_SET_MAX_SIDE`] on a side covering the same
/// view.
///
/// Why not one global margin: the light direction in the tangent frame is
/// smooth inside a surface, but at a silhouette the normal turns by up to
/// 90° within the last coarse pixel, and the full-resolution pixels there
/// reach situations no coarse sample does (a 512² sphere missed 2 of 53
/// situations with the former 90th-percentile margin). So:
///
/// - a coarse sample with all eight neighbours covered and within
///   [`REFINE_DEG`] of its own direction marks every situation within its
///   local margin (the largest neighbour angle, plus 0.05°): any
///   full-resolution pixel of its cell lies within half a coarse pixel of
///   it, inside the neighbourhood, where the direction moves by less than
///   that; the margin is converted to φ by 1/sin θ, and near the pole
///   covers the whole first ring;
/// - every other cell (silhouettes, the empty side of them, creases,
///   occlusion edges, a light that reaches one side only), dilated by one
///   cell, is rasterized at full resolution and marks exactly what its
///   fragments reach (plus 0.05°).
///
/// At stride 1 (frames up to [`NEEDED_SET_MAX_SIDE`]) the G-buffer is the
/// frame and every fragment marks its own situations.
pub fn needed_for_frame(
    mesh: &Mesh,
    clip_from_world: Mat4,
    spec_w: u32,
    spec_h: u32,
    interp: Interpolation<'_>,
    lights: &[Light],
    offset: (f32, f32),
) -> (Vec<usize>, bool) {
    let side = spec_w.max(spec_h);
    let stride = side.div_ceil(NEEDED_SET_MAX_SIDE).max(1);
    let (w, h) = (
        spec_w.div_ceil(stride).max(1),
        spec_h.div_ceil(stride).max(1),
    );
    let gb = rasterize(mesh, clip_from_world, w, h);
    if stride == 1 {
        return needed_situations(&gb, interp, lights, offset, NEEDED_EPS_DEG);
    }
    let (wu, hu) = (w as usize, h as usize);
    let nl = lights.len();
    // Tangent-frame light direction per coarse pixel and light.
    let dirs: Vec<Option<Vec3>> = gb
        .frags
        .iter()
        .flat_map(|f| {
            lights.iter().map(move |light| {
                let f = f.as_ref()?;
                let (l, _) = shade::light_at(light, f.pos)?;
                Some(shade::to_tangent(l, frame_of(f), offset))
            })
        })
        .collect();
    // Per coarse pixel: the largest angle to a neighbour, or refine
    // (rows in parallel).
    let mut refine = vec![false; wu * hu];
    let mut local = vec![0f32; wu * hu];
    local
        .par_chunks_mut(wu)
        .zip(refine.par_chunks_mut(wu))
        .enumerate()
        .for_each(|(y, (lrow, rrow))| {
            for x in 0..wu {
                let p = y * wu + x;
                let covered = gb.frags[p].is_some();
                // The smallest cosine to a neighbour (one acos per pixel).
                let mut min_cos = 1f32;
                let mut edge = false;
                for ny in y.saturating_sub(1)..(y + 2).min(hu) {
                    for nx in x.saturating_sub(1)..(x + 2).min(wu) {
                        // Beyond the frame's border nothing is seen.
                        let q = ny * wu + nx;
                        if q == p {
                            continue;
                        }
                        if gb.frags[q].is_some() != covered {
                            edge = true;
                            continue;
                        }
                        if !covered {
                            continue;
                        }
                        for k in 0..nl {
                            match (dirs[p * nl + k], dirs[q * nl + k]) {
                                (Some(a), Some(b)) => {
                                    let c = a.dot(b) / (a.length() * b.length());
                                    // NaN (a zero vector): the widest angle.
                                    min_cos = if c.is_nan() { -1.0 } else { min_cos.min(c) };
                                }
                                (None, None) => {}
                                _ => edge = true,
                            }
                        }
                    }
                }
                let worst = min_cos.clamp(-1.0, 1.0).acos().to_degrees();
                lrow[x] = worst;
                rrow[x] = edge || worst > REFINE_DEG;
            }
        });
    // Dilate by one cell: the cell mapping of full-resolution pixels and
    // the coarse raster's coverage agree only to a pixel.
    let mut flagged = refine.clone();
    for y in 0..hu {
        for x in 0..wu {
            if refine[y * wu + x] {
                for ny in y.saturating_sub(1)..(y + 2).min(hu) {
                    for nx in x.saturating_sub(1)..(x + 2).min(wu) {
                        flagged[ny * wu + nx] = true;
                    }
                }
            }
        }
    }
    let n = shade::situation_count(interp);
    let (mut need, mut pole) = (0..wu * hu)
        .into_par_iter()
        .with_min_len(4096)
        .fold(
            || (vec![false; n], false),
            |(mut need, mut pole), p| {
                if !flagged[p] && gb.frags[p].is_some() {
                    let margin = f64::from(local[p]) + NEEDED_EPS_DEG;
                    for lt in dirs[p * nl..(p + 1) * nl].iter().flatten() {
                        mark_within(interp, *lt, margin, &mut need, &mut pole);
                    }
                }
                (need, pole)
            },
        )
        .reduce(
            || (vec![false; n], false),
            |(mut a, pa), (b, pb)| {
                a.iter_mut().zip(b).for_each(|(x, y)| *x |= y);
                (a, pa || pb)
            },
        );
    if flagged.iter().any(|&f| f) {
        let mut fine = Sparse {
            width: spec_w,
            height: spec_h,
            cells_w: w,
            cells_h: h,
            flagged: &flagged,
            frags: std::collections::HashMap::new(),
        };
        rasterize_into(mesh, clip_from_world, spec_w, spec_h, &mut fine);
        for (_, f) in fine.frags.values() {
            let frame = frame_of(f);
            for light in lights {
                if let Some((l, _)) = shade::light_at(light, f.pos) {
                    let lt = shade::to_tangent(l, frame, offset);
                    shade::mark_needed_in(interp, lt, NEEDED_EPS_DEG, &mut need, &mut pole);
                }
            }
        }
    }
    let list = need
        .iter()
        .enumerate()
        .filter_map(|(k, &b)| b.then_some(k))
        .collect();
    (list, pole)
}

/// Mark every situation a light direction within `margin_deg` of arc of
/// `lt` (tangent frame) can blend, and the pole plane when it can.
///
/// Grid tables: the θ rings and φ columns bracketing θ ± margin and
/// φ ± margin / sin θ (the whole first ring and the pole when the margin
/// reaches the pole), all their combinations, on top of
/// [`shade::mark_needed`] at `lt` itself; unlike sampling the corners of the
/// box this holds for margins wider than a grid cell. Scattered tables:
/// the triangulation's own arc margin.
fn mark_within(
    interp: Interpolation<'_>,
    lt: Vec3,
    margin_deg: f64,
    need: &mut [bool],
    pole: &mut bool,
) {
    let g = match interp {
        Interpolation::Grid(g) => g,
        Interpolation::Scattered(_) => {
            shade::mark_needed_in(interp, lt, margin_deg, need, pole);
            return;
        }
    };
    shade::mark_needed(g, lt, NEEDED_EPS_DEG, need, pole);
    let d = glam::DVec3::new(f64::from(lt.x), f64::from(lt.y), f64::from(lt.z));
    let Some((theta, phi)) = crate::lighting::angles_from_dir(d) else {
        return;
    };
    let m = margin_deg.max(0.0);
    if theta - m >= 90.0 {
        // Below the horizon everywhere within the margin: no light.
        return;
    }
    let (th, ph) = (&g.thetas_deg, &g.phis_deg);
    if th.is_empty() || ph.is_empty() {
        return;
    }
    let (lo, hi) = ((theta - m).max(0.0), (theta + m).min(90.0));
    // Rings: from the one at or below `lo` to the one at or above `hi`
    // (clamped: above the last ring the weights use the last one).
    let i0 = th.partition_point(|&t| t <= lo).saturating_sub(1);
    let i1 = th.partition_point(|&t| t < hi).min(th.len() - 1);
    if lo < th[0] {
        *pole = true;
    }
    // φ half-width: an arc of m moves φ by at most m / sin θ', θ' the
    // smallest θ within the margin; through the pole, every φ.
    let all_phi = theta - m <= 0.0 || {
        let s = (theta - m).to_radians().sin();
        m / s >= 180.0
    };
    let mut cols: Vec<usize> = Vec::new();
    if all_phi {
        cols.extend(0..ph.len());
    } else {
        let dphi = m / (theta - m).to_radians().sin();
        let a = crate::lighting::wrap_deg(phi - dphi);
        let span = 2.0 * dphi;
        // The column at or below `a` (cyclically), then every column up to
        // and including the first at or beyond a + span.
        let kp = ph.partition_point(|&p| p <= a);
        let j0 = if kp == 0 { ph.len() - 1 } else { kp - 1 };
        for step in 0..=ph.len() {
            let j = (j0 + step) % ph.len();
            cols.push(j);
            // Unwrapped angle of column j relative to `a`.
            let rel = (ph[j] - a).rem_euclid(360.0);
            if step > 0 && rel >= span {
                break;
            }
        }
    }
    for i in i0..=i1.max(i0) {
        for &j in &cols {
            if let Some(s) = need.get_mut(g.index(i, j)) {
                *s = true;
            }
        }
    }
}

/// The CPU reference renderer (stateless; planes live in the texture).
#[derive(Debug, Default)]
pub struct CpuRenderer;

impl CpuRenderer {
    pub fn new() -> Self {
        CpuRenderer
    }

    pub fn render(
        &mut self,
        texture: &mut RelightTexture,
        mesh: &Mesh,
        lights: &super::LightSet,
        spec: &FrameSpec,
    ) -> Result<Frame, RenderError> {
        let t0 = Instant::now();
        let (w, h) = (spec.width, spec.height);
        let vp = spec
            .camera
            .clip_from_world(mesh.bounds(), w as f32 / h as f32);
        let gb = rasterize(mesh, vp, w, h);
        let offset = offset_of(texture);
        let table = texture.table().clone();
        // The clone shares the triangulation; the texture is borrowed
        // mutably below to load planes.
        let interp = table.interpolation().ok_or_else(|| RenderError::Input {
            path: texture.label().to_path_buf(),
            message: "no situations to interpolate".into(),
        })?;
        let (needed, pole) = needed_situations(&gb, interp, &lights.lights, offset, 0.0);
        let load_s = texture.ensure(&needed, pole)?;
        let planes: Vec<Option<Plane>> = (0..table.len())
            .map(|k| texture.loaded(k).cloned())
            .collect();
        let pole_plane = texture.loaded_pole().cloned();
        let size = (texture.width(), texture.height());
        let exposure = spec.exposure;
        let mut out = vec![0.0f32; w as usize * h as usize * 4];
        let lookup = |k: usize| planes.get(k).and_then(|p| p.as_deref());
        out.par_chunks_mut(w as usize * 4)
            .zip(gb.frags.par_chunks(w as usize))
            .for_each(|(orow, frow)| {
                for (o, f) in orow.chunks_exact_mut(4).zip(frow) {
                    let Some(f) = f else {
                        continue;
                    };
                    let c = shade::shade_fragment(
                        interp,
                        &lights.lights,
                        f.pos,
                        frame_of(f),
                        f.uv,
                        offset,
                        size,
                        &lookup,
                        pole_plane.as_deref(),
                    );
                    for i in 0..3 {
                        let v = c[i] * exposure;
                        o[i] = if v.is_finite() { v.max(0.0) } else { 0.0 };
                    }
                    o[3] = 1.0;
                }
            });
        let pixels = match spec.output {
            Output::Linear => Pixels::Linear(out),
            Output::Srgb8 => {
                let bytes: Vec<u8> = out
                    .chunks_exact(4)
                    .flat_map(|c| {
                        [
                            shade::encode_srgb8(c[0]),
                            shade::encode_srgb8(c[1]),
                            shade::encode_srgb8(c[2]),
                            shade::encode_unorm8(c[3]),
                        ]
                    })
                    .collect();
                Pixels::Srgb8(image::RgbaImage::from_raw(w, h, bytes).ok_or_else(|| {
                    RenderError::invalid("size", format!("{w}x{h}: buffer size mismatch"))
                })?)
            }
        };
        Ok(Frame {
            width: w,
            height: h,
            pixels,
            stats: FrameStats {
                needed_layers: needed.len() + usize::from(pole),
                resident_layers: 0,
                uploaded_layers: 0,
                uploaded_bytes: 0,
                load_s,
                upload_s: 0.0,
                total_s: t0.elapsed().as_secs_f64(),
                tiles: 1,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lighting::Grid;
    use crate::render::scene::Camera;
    use crate::render::{FrameSpec, LightSet};

    fn grid() -> Grid {
        Grid {
            thetas_deg: vec![10.0, 40.0, 70.0],
            phis_deg: vec![0.0, 90.0, 180.0, 270.0],
        }
    }

    /// Plane k constant (k + 1) × (1, 2, 3) with a horizontal ramp in red.
    fn texture(w: u32, h: u32) -> RelightTexture {
        let g = grid();
        let planes = (0..g.len())
            .map(|k| {
                let mut p = Vec::with_capacity((w * h * 3) as usize);
                for _y in 0..h {
                    for x in 0..w {
                        let base = (k + 1) as f32;
                        p.extend_from_slice(&[base + x as f32, 2.0 * base, 3.0 * base]);
                    }
                }
                p
            })
            .collect();
        RelightTexture::from_planes("mem", w, h, 0.5, g, planes).expect("planes")
    }

    #[test]
    fn plane_top_view_is_the_lighting_blend_per_pixel() {
        let (w, h) = (8, 4);
        let mut tex = texture(w, h);
        let (wm, hm) = tex.size_mm();
        let mesh = Mesh::plane(wm, hm);
        let g = grid();
        for (theta, phi) in [(25.0, 45.0), (5.0, 300.0), (70.0, 359.999), (0.0, 0.0)] {
            let lights = LightSet::directional(theta, phi);
            let spec = FrameSpec {
                output: Output::Linear,
                ..FrameSpec::top(w, h, 1.0)
            };
            let f = CpuRenderer
                .render(&mut tex, &mesh, &lights, &spec)
                .expect("render");
            let lin = f.linear().expect("linear");
            let dir = crate::lighting::dir_from_angles(theta, phi);
            let weights = crate::lighting::SituationTable::from_grid(&g.thetas_deg, &g.phis_deg)
                .weights(dir)
                .expect("grid");
            let vis = crate::lighting::horizon_visibility(dir);
            for y in 0..h {
                for x in 0..w {
                    let want_r: f64 = weights
                        .iter()
                        .map(|&(k, wt)| wt * ((k + 1) as f64 + x as f64))
                        .sum::<f64>()
                        * vis;
                    let want_g: f64 = weights
                        .iter()
                        .map(|&(k, wt)| wt * 2.0 * (k + 1) as f64)
                        .sum::<f64>()
                        * vis;
                    let i = ((y * w + x) * 4) as usize;
                    assert!(
                        (f64::from(lin[i]) - want_r).abs() < 1e-4 * want_r.max(1.0),
                        "θ={theta} φ={phi} pixel ({x}, {y}) red: expected {want_r}, got {}",
                        lin[i]
                    );
                    assert!(
                        (f64::from(lin[i + 1]) - want_g).abs() < 1e-4 * want_g.max(1.0),
                        "θ={theta} φ={phi} pixel ({x}, {y}) green: expected {want_g}, got {}",
                        lin[i + 1]
                    );
                    assert_eq!(lin[i + 3], 1.0);
                }
            }
        }
    }

    #[test]
    fn orbit_sphere_covers_the_centre_and_leaves_corners_empty() {
        let mesh = Mesh::sphere(5.0, 32, 16);
        let vp = Camera::Orbit {
            azimuth_deg: 0.0,
            elevation_deg: 90.0,
            distance_mm: 0.0,
        }
        .clip_from_world(mesh.bounds(), 1.0);
        let gb = rasterize(&mesh, vp, 33, 33);
        let c = gb.frags[16 * 33 + 16].expect("centre covered");
        assert!(
            (c.uv[0] - 0.5).abs() < 0.02 && (c.uv[1] - 0.5).abs() < 0.02,
            "centre uv {:?}",
            c.uv
        );
        assert!(gb.frags[0].is_none(), "corner covered");
    }

    /// The situations the full-resolution frame reaches (what the CPU
    /// renderer loads, margin 0) that `needed_for_frame` leaves out.
    fn missed_by_needed_for_frame(
        mesh: &Mesh,
        camera: Camera,
        side: u32,
        table: &crate::lighting::SituationTable,
        lights: &LightSet,
    ) -> (Vec<usize>, bool, usize, usize) {
        let interp = table.interpolation().expect("grid");
        let clip = camera.clip_from_world(mesh.bounds(), 1.0);
        let offset = (1.0, 0.0);
        let gb = rasterize(mesh, clip, side, side);
        let (exact, exact_pole) = needed_situations(&gb, interp, &lights.lights, offset, 0.0);
        let (fast, fast_pole) =
            needed_for_frame(mesh, clip, side, side, interp, &lights.lights, offset);
        let missed: Vec<usize> = exact
            .iter()
            .copied()
            .filter(|k| !fast.contains(k))
            .collect();
        (missed, exact_pole && !fast_pole, fast.len(), exact.len())
    }

    #[test]
    fn needed_for_frame_covers_every_situation_the_full_frame_reaches() {
        // The bench's sphere (render knob): the quick profile's 10 × 8 grid,
        // 512² frames; and more lights, cameras and meshes.
        let profile = crate::profile::Profile::builtin("quick").expect("quick profile");
        let (table, _) = profile.situation_table();
        let (wm, hm) = (12.8f32, 12.8f32);
        let orbit = |azimuth_deg, elevation_deg| Camera::Orbit {
            azimuth_deg,
            elevation_deg,
            distance_mm: 0.0,
        };
        let sphere = Mesh::sphere(0.5 * wm.max(hm), 96, 48);
        let cylinder = Mesh::cylinder(0.4 * wm, hm, 64);
        let plane = Mesh::plane(wm, hm);
        let cases: Vec<(&str, &Mesh, Camera, LightSet)> = vec![
            (
                "sphere",
                &sphere,
                orbit(20.0, 35.0),
                LightSet::directional(60.0, 30.0),
            ),
            (
                "sphere",
                &sphere,
                orbit(0.0, 90.0),
                LightSet::directional(60.0, 30.0),
            ),
            (
                "sphere",
                &sphere,
                orbit(200.0, 10.0),
                LightSet::directional(5.0, 250.0),
            ),
            (
                "sphere",
                &sphere,
                orbit(20.0, 35.0),
                LightSet::directional(85.0, 300.0),
            ),
            (
                "cylinder",
                &cylinder,
                orbit(30.0, 20.0),
                LightSet::directional(45.0, 120.0),
            ),
            (
                "plane",
                &plane,
                Camera::Top,
                LightSet::directional(60.0, 30.0),
            ),
            (
                "plane",
                &plane,
                orbit(40.0, 25.0),
                LightSet::directional(30.0, 200.0),
            ),
        ];
        let mut failures = Vec::new();
        for (name, mesh, camera, lights) in &cases {
            for side in [512, 300, 1000] {
                let (missed, pole, n, exact) =
                    missed_by_needed_for_frame(mesh, *camera, side, &table, lights);
                eprintln!("{name} {camera:?} {side}²: needed {n}, reached {exact}");
                // Not much more than needed: the point of the needed set.
                if n > exact + exact / 4 + 4 {
                    failures.push(format!(
                        "{name} {camera:?} {side}²: needed set {n} for {exact} reached situations"
                    ));
                }
                if !missed.is_empty() || pole {
                    failures.push(format!(
                        "{name} {camera:?} {:?} {side}²: situations {missed:?}{} reached but not in the needed set ({n} situations)",
                        lights.lights,
                        if pole { " and the pole plane" } else { "" }
                    ));
                }
            }
        }
        assert!(failures.is_empty(), "{}", failures.join("\n"));
    }

    /// Run time of the needed set against the full-resolution one (numbers
    /// only): `cargo test --lib render::cpu::tests::needed_set_timing -- --ignored --nocapture`.
    #[test]
    #[ignore = "measurement"]
    fn needed_set_timing() {
        let profile = crate::profile::Profile::builtin("quick").expect("quick profile");
        let (table, _) = profile.situation_table();
        let interp = table.interpolation().expect("grid");
        let sphere = Mesh::sphere(6.4, 96, 48);
        let camera = Camera::Orbit {
            azimuth_deg: 20.0,
            elevation_deg: 35.0,
            distance_mm: 0.0,
        };
        let lights = LightSet::directional(60.0, 30.0);
        let clip = camera.clip_from_world(sphere.bounds(), 1.0);
        for side in [512u32, 2048] {
            let t = Instant::now();
            let fast = needed_for_frame(
                &sphere,
                clip,
                side,
                side,
                interp,
                &lights.lights,
                (1.0, 0.0),
            );
            let fast_s = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let gb = rasterize(&sphere, clip, side, side);
            let exact = needed_situations(&gb, interp, &lights.lights, (1.0, 0.0), 0.0);
            let exact_s = t.elapsed().as_secs_f64();
            eprintln!(
                "{side}²: needed_for_frame {:.1} ms ({} situations), full resolution {:.1} ms ({})",
                fast_s * 1e3,
                fast.0.len(),
                exact_s * 1e3,
                exact.0.len()
            );
        }
    }
}
