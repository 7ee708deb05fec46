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
    let (wf, hf) = (width as f32, height as f32);
    let npx = width as usize * height as usize;
    let mut depth = vec![f32::INFINITY; npx];
    let mut frags: Vec<Option<Fragment>> = vec![None; npx];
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
        let v = idx.map(|i| &mesh.vertices[i]);
        let p = v.map(|v| Vec3::from_array(v.position));
        let face_normal = (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
        let inv_w = c.map(|v| 1.0 / v.w);
        for y in y0..=y1 {
            let py = y as f32 + 0.5;
            for x in x0..=x1 {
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
                if z >= depth[i] {
                    continue;
                }
                depth[i] = z;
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
                frags[i] = Some(Fragment {
                    uv,
                    pos,
                    normal,
                    tangent: [t.x, t.y, t.z, sign],
                    face_normal,
                });
            }
        }
    }
    GBuffer {
        width,
        height,
        frags,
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

/// The needed set of a frame for the GPU upload: computed from a G-buffer at
/// most [`NEEDED_SET_MAX_SIDE`] on a side covering the same view, with a
/// margin that covers the directions between its samples (0.05° plus 0.6 ×
/// the 90th percentile of the angle between neighbouring samples' light
/// directions, at most 10°).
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
    let mut margin = 0.05f64;
    if stride > 1 {
        let mut diffs: Vec<f32> = Vec::new();
        for row in gb.frags.chunks_exact(w as usize) {
            for pair in row.windows(2) {
                if let (Some(a), Some(b)) = (pair[0], pair[1]) {
                    for light in lights {
                        if let (Some((la, _)), Some((lb, _))) =
                            (shade::light_at(light, a.pos), shade::light_at(light, b.pos))
                        {
                            let ta = shade::to_tangent(la, frame_of(&a), offset);
                            let tb = shade::to_tangent(lb, frame_of(&b), offset);
                            diffs.push(ta.angle_between(tb).to_degrees());
                        }
                    }
                }
            }
        }
        if !diffs.is_empty() {
            let k = (diffs.len() * 9 / 10).min(diffs.len() - 1);
            diffs.select_nth_unstable_by(k, f32::total_cmp);
            let p90 = f64::from(diffs[k]);
            if p90.is_finite() {
                margin += (0.6 * p90).min(10.0);
            }
        }
    }
    needed_situations(&gb, interp, lights, offset, margin)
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
}
