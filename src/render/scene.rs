//! Scene description: meshes with UVs and tangent frames, cameras, lights.
//!
//! Why tangents matter here: an ABTF pixel's situations are indexed by the
//! light direction in the *part's* tangent frame (+u image right, +v image
//! up, normal toward the camera). On a flat part seen from the rig camera
//! that frame is the world frame; on a curved mesh each fragment must turn
//! the light into its own frame (normal and tangent from the geometry)
//! before θ and φ mean anything.
//!
//! Conventions: world units are millimetres, x right, y up, z toward the top
//! camera. Texture coordinates are (u, v) in [0, 1] with v running *down*
//! the ABTF rows (texel x = u·W − 0.5, y = v·H − 0.5, pixel centres at
//! integers), while the tangent frame's +v points up: the bitangent a
//! fragment uses is the direction of *decreasing* v. A vertex tangent is
//! (t, sign) like glTF: bitangent_up = sign · (n × t).

use super::RenderError;
use glam::{Mat4, Vec3};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// A fresh id for caches keyed by object (meshes, textures).
pub(crate) fn next_id() -> u64 {
    NEXT_ID.fetch_add(1, Ordering::Relaxed)
}

/// One vertex as the GPU reads it (48 bytes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Vertex {
    pub position: [f32; 3],
    pub normal: [f32; 3],
    /// xyz: unit tangent along +u; w: ±1, bitangent_up = w · (n × t).
    pub tangent: [f32; 4],
    /// (u, v), v down the ABTF rows.
    pub uv: [f32; 2],
}

/// A triangle mesh (indexed, counter-clockwise seen from outside).
#[derive(Debug, Clone)]
pub struct Mesh {
    pub vertices: Vec<Vertex>,
    pub indices: Vec<u32>,
    id: u64,
    name: String,
}

/// The built-in meshes and OBJ files (`--mesh plane|sphere|cylinder|X.obj`).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum MeshKind {
    #[default]
    Plane,
    Sphere,
    Cylinder,
    Obj(PathBuf),
}

impl FromStr for MeshKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "plane" => Ok(MeshKind::Plane),
            "sphere" => Ok(MeshKind::Sphere),
            "cylinder" => Ok(MeshKind::Cylinder),
            p if p.to_ascii_lowercase().ends_with(".obj") => Ok(MeshKind::Obj(PathBuf::from(p))),
            other => Err(format!(
                "unknown mesh {other:?} (expected plane, sphere, cylinder or a .obj file)"
            )),
        }
    }
}

impl Mesh {
    fn new(vertices: Vec<Vertex>, indices: Vec<u32>, name: impl Into<String>) -> Self {
        Self {
            vertices,
            indices,
            id: next_id(),
            name: name.into(),
        }
    }

    /// A cache key unique to this mesh object (a clone gets its own later
    /// only if rebuilt; clones share the id, which is fine: same geometry).
    pub fn id(&self) -> u64 {
        self.id
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The mesh of `kind` sized for a texture of `width_mm` × `height_mm`:
    /// the plane covers it exactly; the sphere (radius max/2) and the
    /// cylinder (radius max/2, height `height_mm`, axis along y) wrap u once
    /// around; an OBJ is used as it is (its own units, read as mm).
    pub fn for_kind(kind: &MeshKind, width_mm: f32, height_mm: f32) -> Result<Mesh, RenderError> {
        let r = 0.5 * width_mm.max(height_mm);
        match kind {
            MeshKind::Plane => Ok(Mesh::plane(width_mm, height_mm)),
            MeshKind::Sphere => Ok(Mesh::sphere(r, 96, 48)),
            MeshKind::Cylinder => Ok(Mesh::cylinder(r, height_mm, 96)),
            MeshKind::Obj(p) => Mesh::from_obj(p),
        }
    }

    /// The plane z = 0 centred at the origin covering `width_mm` × `height_mm`:
    /// u = 0 at x = −w/2, v = 0 at y = +h/2 (the ABTF's top row), normal +z,
    /// tangent +x, bitangent_up +y.
    pub fn plane(width_mm: f32, height_mm: f32) -> Mesh {
        let (hw, hh) = (0.5 * width_mm, 0.5 * height_mm);
        let v = |x: f32, y: f32, u: f32, vv: f32| Vertex {
            position: [x, y, 0.0],
            normal: [0.0, 0.0, 1.0],
            tangent: [1.0, 0.0, 0.0, 1.0],
            uv: [u, vv],
        };
        Mesh::new(
            vec![
                v(-hw, hh, 0.0, 0.0),
                v(hw, hh, 1.0, 0.0),
                v(hw, -hh, 1.0, 1.0),
                v(-hw, -hh, 0.0, 1.0),
            ],
            vec![0, 2, 1, 0, 3, 2],
            "plane",
        )
    }

    /// A UV sphere with its poles on ±y: u = longitude (u = 0.5 faces the
    /// camera, +u toward +x there), v = colatitude / π from the north pole
    /// (+y, v = 0). Tangents analytic (d position / du), the bitangent up
    /// the meridian toward +y.
    pub fn sphere(radius: f32, segments: u32, rings: u32) -> Mesh {
        let segments = segments.max(3);
        let rings = rings.max(2);
        let mut vertices = Vec::with_capacity(((segments + 1) * (rings + 1)) as usize);
        for j in 0..=rings {
            let v = j as f32 / rings as f32;
            let c = std::f32::consts::PI * v;
            let (sc, cc) = c.sin_cos();
            for i in 0..=segments {
                let u = i as f32 / segments as f32;
                let lon = std::f32::consts::TAU * u - std::f32::consts::PI;
                let (sl, cl) = lon.sin_cos();
                let n = Vec3::new(sc * sl, cc, sc * cl);
                // d/du ∝ (cos λ, 0, −sin λ), defined at the poles too.
                let t = Vec3::new(cl, 0.0, -sl);
                vertices.push(Vertex {
                    position: (n * radius).to_array(),
                    normal: n.to_array(),
                    tangent: [t.x, t.y, t.z, 1.0],
                    uv: [u, v],
                });
            }
        }
        let mut indices = Vec::with_capacity((segments * rings * 6) as usize);
        let row = segments + 1;
        for j in 0..rings {
            for i in 0..segments {
                let a = j * row + i;
                let b = a + row;
                // Counter-clockwise seen from outside.
                indices.extend_from_slice(&[a, b, a + 1, a + 1, b, b + 1]);
            }
        }
        let mut m = Mesh::new(vertices, indices, "sphere");
        m.fix_tangent_signs();
        m
    }

    /// An open cylinder of `radius` around the y axis from y = +h/2 (v = 0)
    /// to −h/2 (v = 1); u = longitude as on the sphere.
    pub fn cylinder(radius: f32, height: f32, segments: u32) -> Mesh {
        let segments = segments.max(3);
        let mut vertices = Vec::with_capacity(((segments + 1) * 2) as usize);
        for (v, y) in [(0.0f32, 0.5 * height), (1.0, -0.5 * height)] {
            for i in 0..=segments {
                let u = i as f32 / segments as f32;
                let lon = std::f32::consts::TAU * u - std::f32::consts::PI;
                let (sl, cl) = lon.sin_cos();
                vertices.push(Vertex {
                    position: [radius * sl, y, radius * cl],
                    normal: [sl, 0.0, cl],
                    tangent: [cl, 0.0, -sl, 1.0],
                    uv: [u, v],
                });
            }
        }
        let row = segments + 1;
        let mut indices = Vec::with_capacity((segments * 6) as usize);
        for i in 0..segments {
            let a = i;
            let b = a + row;
            indices.extend_from_slice(&[a, b, a + 1, a + 1, b, b + 1]);
        }
        let mut m = Mesh::new(vertices, indices, "cylinder");
        m.fix_tangent_signs();
        m
    }

    /// An OBJ mesh with texture coordinates (tobj; faces triangulated, one
    /// index per vertex). OBJ's vt runs up, so v = 1 − vt. Normals are taken
    /// from the file or computed (area-weighted); tangents are generated.
    pub fn from_obj(path: &Path) -> Result<Mesh, RenderError> {
        let opts = tobj::LoadOptions {
            triangulate: true,
            single_index: true,
            ..Default::default()
        };
        let (models, _) = tobj::load_obj(path, &opts).map_err(|e| RenderError::Mesh {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let err = |m: String| RenderError::Mesh {
            path: path.to_path_buf(),
            message: m,
        };
        let mut positions = Vec::new();
        let mut uvs = Vec::new();
        let mut normals = Vec::new();
        let mut indices = Vec::new();
        for (mi, model) in models.iter().enumerate() {
            let m = &model.mesh;
            let n = m.positions.len() / 3;
            if m.texcoords.len() / 2 != n {
                return Err(err(format!(
                    "object {mi} ({}) has no texture coordinates (vt) for every vertex",
                    model.name
                )));
            }
            let base = u32::try_from(positions.len())
                .map_err(|_| err("more than 2^32 vertices".into()))?;
            for k in 0..n {
                positions.push(Vec3::new(
                    m.positions[3 * k],
                    m.positions[3 * k + 1],
                    m.positions[3 * k + 2],
                ));
                uvs.push([m.texcoords[2 * k], 1.0 - m.texcoords[2 * k + 1]]);
                if m.normals.len() == m.positions.len() {
                    normals.push(Vec3::new(
                        m.normals[3 * k],
                        m.normals[3 * k + 1],
                        m.normals[3 * k + 2],
                    ));
                }
            }
            for &i in &m.indices {
                if i as usize >= n {
                    return Err(err(format!(
                        "object {mi}: index {i} out of range ({n} vertices)"
                    )));
                }
                indices.push(base + i);
            }
        }
        if indices.is_empty() {
            return Err(err("no triangles".into()));
        }
        if positions.iter().any(|p| !p.is_finite()) || uvs.iter().flatten().any(|x| !x.is_finite())
        {
            return Err(err(
                "non-finite vertex position or texture coordinate".into()
            ));
        }
        let normals = if normals.len() == positions.len() {
            Some(normals)
        } else {
            None
        };
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "obj".into());
        Ok(Mesh::from_triangles(
            &positions,
            &uvs,
            normals.as_deref(),
            indices,
            name,
        ))
    }

    /// A mesh from positions, UVs (v down) and optional normals; normals
    /// (area-weighted) and tangents are generated. Triangles with zero-area
    /// UVs contribute no tangent; a vertex left without one gets any unit
    /// vector perpendicular to its normal (the shader does the same), so
    /// nothing downstream divides by zero.
    pub fn from_triangles(
        positions: &[Vec3],
        uvs: &[[f32; 2]],
        normals: Option<&[Vec3]>,
        indices: Vec<u32>,
        name: impl Into<String>,
    ) -> Mesh {
        let n = positions.len();
        let mut nacc = vec![Vec3::ZERO; n];
        let mut tacc = vec![Vec3::ZERO; n];
        let mut bacc = vec![Vec3::ZERO; n];
        let tris: Vec<[usize; 3]> = indices
            .chunks_exact(3)
            .map(|t| [t[0] as usize, t[1] as usize, t[2] as usize])
            .filter(|t| t.iter().all(|&i| i < n && i < uvs.len()))
            .collect();
        for t in &tris {
            let (p0, p1, p2) = (positions[t[0]], positions[t[1]], positions[t[2]]);
            let (e1, e2) = (p1 - p0, p2 - p0);
            let fnorm = e1.cross(e2); // length = 2 × area: area weighting
            let (w0, w1, w2) = (uvs[t[0]], uvs[t[1]], uvs[t[2]]);
            let (du1, dv1) = (w1[0] - w0[0], w1[1] - w0[1]);
            let (du2, dv2) = (w2[0] - w0[0], w2[1] - w0[1]);
            let det = du1 * dv2 - du2 * dv1;
            for &i in t {
                nacc[i] += fnorm;
            }
            if det.abs() > 1e-12 && det.is_finite() {
                // Solve [e1 e2] = [T Bdown] [[du1 du2] [dv1 dv2]].
                let r = 1.0 / det;
                let tan = (e1 * dv2 - e2 * dv1) * r;
                let bdown = (e2 * du1 - e1 * du2) * r;
                // Weight by triangle area so slivers do not dominate.
                let area = 0.5 * fnorm.length();
                for &i in t {
                    tacc[i] += tan.normalize_or_zero() * area;
                    bacc[i] -= bdown.normalize_or_zero() * area;
                }
            }
        }
        let vertices = (0..n)
            .map(|i| {
                let nrm = normals
                    .and_then(|ns| ns.get(i).copied())
                    .map(|v| v.normalize_or_zero())
                    .filter(|v| *v != Vec3::ZERO)
                    .unwrap_or_else(|| nacc[i].normalize_or_zero());
                let nrm = if nrm == Vec3::ZERO { Vec3::Z } else { nrm };
                let t = tacc[i] - nrm * nrm.dot(tacc[i]);
                let (t, sign) = match t.try_normalize() {
                    Some(t) => {
                        let sign = if nrm.cross(t).dot(bacc[i]) < 0.0 {
                            -1.0
                        } else {
                            1.0
                        };
                        (t, sign)
                    }
                    None => (any_perpendicular(nrm), 1.0),
                };
                Vertex {
                    position: positions[i].to_array(),
                    normal: nrm.to_array(),
                    tangent: [t.x, t.y, t.z, sign],
                    uv: uvs.get(i).copied().unwrap_or([0.0, 0.0]),
                }
            })
            .collect();
        Mesh::new(vertices, indices, name)
    }

    /// Sets each tangent's sign from the UV layout (bitangent_up = −d p / d v).
    /// The built-in meshes are laid out so the sign is +1; this keeps it
    /// right by construction rather than by hand.
    fn fix_tangent_signs(&mut self) {
        let n = self.vertices.len();
        let mut bacc = vec![Vec3::ZERO; n];
        for t in self.indices.chunks_exact(3) {
            let idx = [t[0] as usize, t[1] as usize, t[2] as usize];
            if idx.iter().any(|&i| i >= n) {
                continue;
            }
            let p = idx.map(|i| Vec3::from_array(self.vertices[i].position));
            let w = idx.map(|i| self.vertices[i].uv);
            let (e1, e2) = (p[1] - p[0], p[2] - p[0]);
            let (du1, dv1) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
            let (du2, dv2) = (w[2][0] - w[0][0], w[2][1] - w[0][1]);
            let det = du1 * dv2 - du2 * dv1;
            if det.abs() > 1e-12 {
                let bdown = (e2 * du1 - e1 * du2) / det;
                for &i in &idx {
                    bacc[i] -= bdown;
                }
            }
        }
        for (v, b) in self.vertices.iter_mut().zip(bacc) {
            let nrm = Vec3::from_array(v.normal);
            let t = Vec3::new(v.tangent[0], v.tangent[1], v.tangent[2]);
            if nrm.cross(t).dot(b) < 0.0 {
                v.tangent[3] = -1.0;
            }
        }
    }

    /// Axis-aligned bounds (min, max); the unit cube around the origin for
    /// an empty mesh.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        if self.vertices.is_empty() {
            return (Vec3::splat(-0.5), Vec3::splat(0.5));
        }
        self.vertices.iter().fold(
            (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
            |(lo, hi), v| {
                let p = Vec3::from_array(v.position);
                (lo.min(p), hi.max(p))
            },
        )
    }
}

/// A unit vector perpendicular to `n` (unit): the shader's fallback tangent
/// for degenerate UVs, written identically there.
pub fn any_perpendicular(n: Vec3) -> Vec3 {
    let a = if n.x.abs() < 0.9 { Vec3::X } else { Vec3::Y };
    (a - n * n.dot(a)).normalize_or(Vec3::X)
}

/// Where the camera looks from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Camera {
    /// The rig camera: orthographic, straight down −z, framing the mesh's
    /// xy bounds onto the whole output (for the plane at the ABTF's size,
    /// output pixel (i, j) is ABTF pixel (i, j)).
    Top,
    /// The top camera framing the part of the bounds given as fractions
    /// (u0, v0)–(u1, v1), v down (for the plane: an ABTF pixel rectangle
    /// x/W, y/H): a crop rendered at the output's full resolution.
    TopRegion { u0: f32, v0: f32, u1: f32, v1: f32 },
    /// Perspective (30° vertical field of view) orbiting the mesh centre:
    /// azimuth about +z (0 = from −y, i.e. from the image bottom, counter-
    /// clockwise), elevation above the xy plane (90 = the top view), distance
    /// in mm (≤ 0: far enough to frame the whole mesh).
    Orbit {
        azimuth_deg: f32,
        elevation_deg: f32,
        distance_mm: f32,
    },
}

/// Vertical field of view of the orbit camera.
pub const ORBIT_FOV_DEG: f32 = 30.0;

impl Camera {
    pub(crate) fn validate(&self) -> Result<(), RenderError> {
        match *self {
            Camera::Top => Ok(()),
            Camera::TopRegion { u0, v0, u1, v1 } => {
                if [u0, v0, u1, v1].iter().all(|x| x.is_finite()) && u1 > u0 && v1 > v0 {
                    Ok(())
                } else {
                    Err(RenderError::invalid(
                        "camera region",
                        format!("({u0}, {v0})–({u1}, {v1}) is empty or not finite"),
                    ))
                }
            }
            Camera::Orbit {
                azimuth_deg,
                elevation_deg,
                distance_mm,
            } => {
                if [azimuth_deg, elevation_deg, distance_mm]
                    .iter()
                    .all(|x| x.is_finite())
                {
                    Ok(())
                } else {
                    Err(RenderError::invalid(
                        "camera",
                        format!("orbit:{azimuth_deg},{elevation_deg},{distance_mm} is not finite"),
                    ))
                }
            }
        }
    }

    /// clip_from_world for a mesh with `bounds` and an output of `aspect` =
    /// width / height (wgpu clip space: depth 0..1, y up).
    pub fn clip_from_world(&self, bounds: (Vec3, Vec3), aspect: f32) -> Mat4 {
        let (lo, hi) = bounds;
        let centre = 0.5 * (lo + hi);
        let radius = (0.5 * (hi - lo).length()).max(1e-3);
        match *self {
            Camera::Top | Camera::TopRegion { .. } => {
                let (u0, v0, u1, v1) = match *self {
                    Camera::TopRegion { u0, v0, u1, v1 } => (u0, v0, u1, v1),
                    _ => (0.0, 0.0, 1.0, 1.0),
                };
                let (w, h) = ((hi.x - lo.x).max(1e-6), (hi.y - lo.y).max(1e-6));
                let left = lo.x + u0 * w;
                let right = lo.x + u1 * w;
                let top = hi.y - v0 * h;
                let bottom = hi.y - v1 * h;
                let depth = (hi.z - lo.z).max(1e-3);
                let eye_z = hi.z + depth + 1.0;
                let view = Mat4::look_at_rh(
                    Vec3::new(0.0, 0.0, eye_z),
                    Vec3::new(0.0, 0.0, eye_z - 1.0),
                    Vec3::Y,
                );
                let proj = Mat4::orthographic_rh(
                    left,
                    right,
                    bottom,
                    top,
                    0.5,
                    eye_z - lo.z + depth + 1.0,
                );
                proj * view
            }
            Camera::Orbit {
                azimuth_deg,
                elevation_deg,
                distance_mm,
            } => {
                let fov = ORBIT_FOV_DEG.to_radians();
                let dist = if distance_mm > 0.0 {
                    distance_mm
                } else {
                    0.8 * radius / (0.5 * fov).sin() * if aspect < 1.0 { 1.0 / aspect } else { 1.0 }
                };
                let (sa, ca) = azimuth_deg.to_radians().sin_cos();
                let el = elevation_deg.clamp(-89.99, 89.99).to_radians();
                let (se, ce) = el.sin_cos();
                let dir = Vec3::new(ce * sa, -ce * ca, se);
                let up = Vec3::new(-se * sa, se * ca, ce);
                let eye = centre + dir * dist;
                let view = Mat4::look_at_rh(eye, centre, up);
                let near = (dist - 1.5 * radius).max(0.01 * dist);
                let far = dist + 1.5 * radius;
                Mat4::perspective_rh(fov, aspect.max(1e-6), near, far) * view
            }
        }
    }
}

impl FromStr for Camera {
    type Err = String;

    /// `top`, or `orbit:AZ,EL[,DIST]`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        if s == "top" {
            return Ok(Camera::Top);
        }
        if let Some(rest) = s.strip_prefix("orbit:") {
            let v = parse_numbers(rest, 2, 3).map_err(|m| format!("camera {s:?}: {m}"))?;
            return Ok(Camera::Orbit {
                azimuth_deg: v[0] as f32,
                elevation_deg: v[1] as f32,
                distance_mm: v.get(2).copied().unwrap_or(0.0) as f32,
            });
        }
        Err(format!(
            "unknown camera {s:?} (expected top or orbit:AZ,EL[,DIST])"
        ))
    }
}

fn parse_numbers(s: &str, min: usize, max: usize) -> Result<Vec<f64>, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| {
            x.trim()
                .parse::<f64>()
                .map_err(|_| format!("{:?} is not a number", x.trim()))
        })
        .collect::<Result<_, _>>()?;
    if v.len() < min || v.len() > max {
        return Err(format!(
            "expected {min} to {max} comma-separated numbers, got {}",
            v.len()
        ));
    }
    if let Some(x) = v.iter().find(|x| !x.is_finite()) {
        return Err(format!("{x} is not finite"));
    }
    Ok(v)
}

/// A light. Directions and positions are in the world frame (for the plane
/// under the top camera that is the ABTF's tangent frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Light {
    /// Light arriving from (θ, φ) (θ from world +z, φ counter-clockwise
    /// from +x toward +y), the same everywhere.
    Directional {
        theta_deg: f64,
        phi_deg: f64,
        intensity: f32,
    },
    /// A point light at `position_mm`: per fragment its own direction and
    /// the inverse-square falloff (reference_mm / distance)²; `intensity` is
    /// what a fragment at `reference_mm` receives.
    Point {
        position_mm: [f32; 3],
        intensity: f32,
        reference_mm: f32,
    },
}

impl Light {
    pub fn directional(theta_deg: f64, phi_deg: f64) -> Light {
        Light::Directional {
            theta_deg,
            phi_deg,
            intensity: 1.0,
        }
    }

    /// A point light whose intensity is referred to the world origin (the
    /// part centre): there it matches a directional light of `intensity`.
    pub fn point(position_mm: [f32; 3], intensity: f32) -> Light {
        let r = Vec3::from_array(position_mm).length();
        Light::Point {
            position_mm,
            intensity,
            reference_mm: if r > 0.0 { r } else { 1.0 },
        }
    }

    fn validate(&self) -> Result<(), RenderError> {
        let ok = match *self {
            Light::Directional {
                theta_deg,
                phi_deg,
                intensity,
            } => {
                theta_deg.is_finite()
                    && phi_deg.is_finite()
                    && intensity.is_finite()
                    && intensity >= 0.0
            }
            Light::Point {
                position_mm,
                intensity,
                reference_mm,
            } => {
                position_mm.iter().all(|x| x.is_finite())
                    && intensity.is_finite()
                    && intensity >= 0.0
                    && reference_mm.is_finite()
                    && reference_mm > 0.0
            }
        };
        if ok {
            Ok(())
        } else {
            Err(RenderError::invalid(
                "light",
                format!("{self:?}: values must be finite, intensity ≥ 0"),
            ))
        }
    }
}

impl FromStr for Light {
    type Err = String;

    /// `THETA,PHI[,INTENSITY]` (directional), `dir:THETA,PHI[,I]` or
    /// `point:X,Y,Z[,I]` (mm, world frame).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        if let Some(rest) = s.strip_prefix("point:") {
            let v = parse_numbers(rest, 3, 4).map_err(|m| format!("light {s:?}: {m}"))?;
            let i = v.get(3).copied().unwrap_or(1.0);
            if i < 0.0 {
                return Err(format!("light {s:?}: intensity {i} is negative"));
            }
            let p = [v[0] as f32, v[1] as f32, v[2] as f32];
            if p == [0.0; 3] {
                return Err(format!(
                    "light {s:?}: a point light cannot sit at the part centre"
                ));
            }
            return Ok(Light::point(p, i as f32));
        }
        let rest = s.strip_prefix("dir:").unwrap_or(s);
        let v = parse_numbers(rest, 2, 3).map_err(|m| format!("light {s:?}: {m}"))?;
        let i = v.get(2).copied().unwrap_or(1.0);
        if i < 0.0 {
            return Err(format!("light {s:?}: intensity {i} is negative"));
        }
        Ok(Light::Directional {
            theta_deg: v[0],
            phi_deg: v[1],
            intensity: i as f32,
        })
    }
}

/// The most lights one frame takes.
pub const MAX_LIGHTS: usize = 64;

/// The lights of a frame; their contributions add.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LightSet {
    pub lights: Vec<Light>,
}

impl LightSet {
    pub fn new(lights: Vec<Light>) -> Self {
        Self { lights }
    }

    /// One directional light of intensity 1 from (θ, φ).
    pub fn directional(theta_deg: f64, phi_deg: f64) -> Self {
        Self::new(vec![Light::directional(theta_deg, phi_deg)])
    }

    pub(crate) fn validate(&self) -> Result<(), RenderError> {
        if self.lights.len() > MAX_LIGHTS {
            return Err(RenderError::TooLarge {
                what: "number of lights".into(),
                got: self.lights.len() as u64,
                limit: MAX_LIGHTS as u64,
            });
        }
        self.lights.iter().try_for_each(Light::validate)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame_of(v: &Vertex) -> (Vec3, Vec3, Vec3) {
        let n = Vec3::from_array(v.normal);
        let t = Vec3::new(v.tangent[0], v.tangent[1], v.tangent[2]);
        (t, n.cross(t) * v.tangent[3], n)
    }

    #[test]
    fn plane_frame_is_world_frame() {
        let m = Mesh::plane(12.8, 6.4);
        for v in &m.vertices {
            let (t, b, n) = frame_of(v);
            assert_eq!((t, b, n), (Vec3::X, Vec3::Y, Vec3::Z), "vertex {v:?}");
        }
        let (lo, hi) = m.bounds();
        assert_eq!(
            (lo, hi),
            (Vec3::new(-6.4, -3.2, 0.0), Vec3::new(6.4, 3.2, 0.0))
        );
    }

    #[test]
    fn generated_tangents_match_analytic_ones() {
        // The plane rebuilt through the generator: same frame.
        let p = Mesh::plane(4.0, 2.0);
        let pos: Vec<Vec3> = p
            .vertices
            .iter()
            .map(|v| Vec3::from_array(v.position))
            .collect();
        let uv: Vec<[f32; 2]> = p.vertices.iter().map(|v| v.uv).collect();
        let g = Mesh::from_triangles(&pos, &uv, None, p.indices.clone(), "g");
        for (a, b) in p.vertices.iter().zip(&g.vertices) {
            let (ta, ba, na) = frame_of(a);
            let (tb, bb, nb) = frame_of(b);
            assert!(
                ta.abs_diff_eq(tb, 1e-6) && ba.abs_diff_eq(bb, 1e-6) && na.abs_diff_eq(nb, 1e-6),
                "analytic {a:?} vs generated {b:?}"
            );
        }
        // The sphere's front point: tangent +x, bitangent +y, normal +z.
        let s = Mesh::sphere(1.0, 8, 4);
        let front = s
            .vertices
            .iter()
            .find(|v| (v.uv[0] - 0.5).abs() < 1e-6 && (v.uv[1] - 0.5).abs() < 1e-6)
            .expect("front vertex");
        let (t, b, n) = frame_of(front);
        assert!(
            t.abs_diff_eq(Vec3::X, 1e-5)
                && b.abs_diff_eq(Vec3::Y, 1e-5)
                && n.abs_diff_eq(Vec3::Z, 1e-5),
            "sphere front frame {t} {b} {n}"
        );
    }

    #[test]
    fn degenerate_uvs_give_a_perpendicular_tangent() {
        let pos = [Vec3::ZERO, Vec3::X, Vec3::Y];
        let uv = [[0.5, 0.5]; 3];
        let m = Mesh::from_triangles(&pos, &uv, None, vec![0, 1, 2], "degenerate");
        for v in &m.vertices {
            let (t, _, n) = frame_of(v);
            assert!(
                t.is_finite() && (t.length() - 1.0).abs() < 1e-5 && t.dot(n).abs() < 1e-5,
                "{v:?}"
            );
        }
    }

    #[test]
    fn parses_lights_and_cameras() {
        assert_eq!("60,30".parse::<Light>(), Ok(Light::directional(60.0, 30.0)));
        assert!(
            matches!("point:0,0,100,2".parse::<Light>(), Ok(Light::Point { intensity, reference_mm, .. }) if intensity == 2.0 && reference_mm == 100.0)
        );
        assert!("60".parse::<Light>().is_err());
        assert!("point:0,0,0".parse::<Light>().is_err());
        assert!("60,x".parse::<Light>().unwrap_err().contains("\"x\""));
        assert_eq!("top".parse::<Camera>(), Ok(Camera::Top));
        assert_eq!(
            "orbit:30,45,200".parse::<Camera>(),
            Ok(Camera::Orbit {
                azimuth_deg: 30.0,
                elevation_deg: 45.0,
                distance_mm: 200.0
            })
        );
        assert!("side".parse::<Camera>().is_err());
        assert_eq!("sphere".parse::<MeshKind>(), Ok(MeshKind::Sphere));
        assert!("cube".parse::<MeshKind>().is_err());
    }

    #[test]
    fn top_camera_maps_plane_to_pixel_centres() {
        let m = Mesh::plane(8.0, 4.0);
        let vp = Camera::Top.clip_from_world(m.bounds(), 2.0);
        // World x at the centre of output pixel i of 8: −4 + (i + 0.5).
        for i in 0..8 {
            let x = -4.0 + i as f32 + 0.5;
            let c = vp * glam::Vec4::new(x, 1.5, 0.0, 1.0);
            let px = (c.x / c.w + 1.0) * 0.5 * 8.0;
            assert!((px - (i as f32 + 0.5)).abs() < 1e-4, "pixel {i}: {px}");
            let py = (1.0 - c.y / c.w) * 0.5 * 4.0;
            assert!((py - 0.5).abs() < 1e-4, "row 0: {py}");
        }
    }
}
