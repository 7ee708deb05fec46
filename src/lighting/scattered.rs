//! Interpolation over scattered lighting situations: dome and `.lp` captures,
//! whose light directions do not form a θ × φ grid.
//!
//! Why a triangulation of a projected disk: barycentric weights over a
//! triangulation are the simplest interpolation that is exact at every
//! situation, continuous everywhere, non-negative and touches at most three
//! planes per light (which is what keeps a fragment shader cheap). The
//! hemisphere of light directions is mapped onto the unit disk by the
//! azimuthal equidistant projection `p = (θ / 90°)·(cos φ, sin φ)` — smooth
//! at the zenith (no φ singularity, unlike interpolating in (θ, φ)), and
//! radially undistorted, so triangle shapes stay close to their shapes on the
//! sphere except near the horizon — and the projected points are
//! Delaunay-triangulated (with exact predicates, `spade`), which avoids
//! needle triangles wherever the points allow it.
//!
//! The rules, all continuous in the light direction:
//!
//! - **Inside the convex hull**: barycentric weights of the triangle holding
//!   the point (found through a uniform bucket grid over the disk, so a query
//!   tests only the few triangles overlapping its bucket).
//! - **Outside the hull**: the weights of the nearest point of the hull
//!   boundary (a linear blend of the two ends of the nearest hull edge). The
//!   nearest point on a convex set is unique and moves continuously (it is a
//!   1-Lipschitz map), so the weights do too, and they equal the inside
//!   weights on the boundary. Rigs rarely light the zenith or the horizon, so
//!   this is the common case near both.
//! - **Below the horizon** (θ > 90°): clamped to θ = 90° at the same φ, as
//!   the grid does; renderers multiply by
//!   [`super::horizon_visibility`], which fades the light out over the last
//!   2° above the horizon.
//! - **Undefined directions** (zero or non-finite): the zenith.
//! - **Near-duplicate situations** (projected points within [`MERGE_TOL`],
//!   about 0.009°) share one vertex, whose weight is split equally among them:
//!   no needle triangles, no division by a vanishing area, and the planes of
//!   the duplicates are averaged rather than one chosen arbitrarily.
//! - **Degenerate sets**: one situation takes all the weight; collinear
//!   situations (no triangle) interpolate linearly along the line they form.
//!
//! The CPU computes in f64 ([`Triangulation::weights_dir`]); the GPU shader
//! (`shaders/relight.wgsl`) transcribes the same lookup in f32 over the
//! buffer of [`Triangulation::gpu_words`], with the same bucket order, so
//! both pick the same triangle.

use super::Situation;
use glam::DVec3;
use spade::{DelaunayTriangulation, Point2, Triangulation as _};
use std::collections::HashMap;
use std::f64::consts::FRAC_PI_2;

/// Projected points closer than this (in units of the disk radius, which is
/// 90°: about 0.009°) are one vertex.
pub const MERGE_TOL: f64 = 1e-4;

/// Triangles lower than this over their longest edge are slivers (see
/// [`remove_slivers`]); a tenth of [`MERGE_TOL`].
const SLIVER_TOL: f64 = 1e-5;

/// A point counts as inside a triangle when its smallest barycentric
/// coordinate is at least −INSIDE_TOL (rounding on shared edges).
const INSIDE_TOL: f64 = 1e-12;

/// The bucket grid covers [BUCKET_LO, −BUCKET_LO]² (the unit disk and a margin).
const BUCKET_LO: f64 = -1.001;
/// Triangle bounding boxes are widened by this before bucketing, so that
/// points accepted by the GPU's looser inside tolerance are still found.
const BUCKET_PAD: f64 = 1e-5;
/// Largest bucket grid side.
const MAX_BUCKETS: usize = 64;

/// Words of the header of [`Triangulation::gpu_words`].
pub const GPU_HEADER_WORDS: u32 = 12;

/// The projection of a light direction onto the unit disk (see the module
/// docs): `(θ / 90°)·(cos φ, sin φ)` with θ clamped to 90°. `None` for a zero
/// or non-finite vector. The nadir (no defined φ) maps to (1, 0), as
/// [`super::angles_from_dir`] gives it φ = 0.
pub fn project(dir: DVec3) -> Option<[f64; 2]> {
    let len = dir.length();
    if !len.is_finite() || len <= 0.0 {
        return None;
    }
    let d = dir / len;
    let rho = (d.x * d.x + d.y * d.y).sqrt();
    let r = rho.atan2(d.z).min(FRAC_PI_2) / FRAC_PI_2;
    if rho > 0.0 {
        Some([r * d.x / rho, r * d.y / rho])
    } else if d.z > 0.0 {
        Some([0.0, 0.0])
    } else {
        Some([1.0, 0.0])
    }
}

/// Interpolation weights of one light over a [`Triangulation`]: up to three
/// vertices (`vert`, `w`), all weights ≥ 0 summing to 1 (to rounding) unless
/// the triangulation is empty. Unused slots have weight 0 and vertex 0. A
/// vertex stands for one situation or several merged near-duplicates; use
/// [`ScatteredWeights::expand`] for per-situation weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScatteredWeights {
    pub vert: [u32; 3],
    pub w: [f64; 3],
}

impl ScatteredWeights {
    /// No weight at all (an empty triangulation).
    pub const NONE: ScatteredWeights = ScatteredWeights {
        vert: [0; 3],
        w: [0.0; 3],
    };

    /// Per-situation weights: every vertex with a non-zero weight, its
    /// weight split equally among its situations. An index occurs once
    /// (vertices are distinct and own disjoint situations).
    pub fn expand<'a>(&'a self, tri: &'a Triangulation) -> impl Iterator<Item = (usize, f64)> + 'a {
        self.vert
            .iter()
            .zip(self.w.iter())
            .filter(|(_, w)| **w > 0.0)
            .flat_map(move |(&v, &w)| {
                let m = tri.members(v as usize);
                let share = w / m.len().max(1) as f64;
                m.iter().map(move |&s| (s as usize, share))
            })
    }
}

/// Where a projected point falls.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Located {
    /// Triangle index and its clamped, normalized barycentric weights.
    Inside(usize, [f64; 3]),
    /// Hull segment index, the parameter along it and the nearest point.
    Outside(usize, f64, [f64; 2]),
    /// A single vertex (one situation, or all merged).
    Single,
    Empty,
}

/// A Delaunay triangulation of a table's projected light directions, with
/// the bucket grid that finds a point's triangle. See the module docs.
#[derive(Debug, Clone, PartialEq)]
pub struct Triangulation {
    n_situations: usize,
    /// Projected position of each vertex.
    verts: Vec<[f64; 2]>,
    /// `members[member_start[v]..member_start[v + 1]]` are vertex v's situations.
    member_start: Vec<u32>,
    members: Vec<u32>,
    /// Vertex indices, counter-clockwise.
    tris: Vec<[u32; 3]>,
    /// The boundary: hull edges, or for collinear vertices the chain along the line.
    hull: Vec<[u32; 2]>,
    bucket_n: usize,
    /// `bucket_items[bucket_start[b]..bucket_start[b + 1]]` are the
    /// triangles whose (padded) bounding box overlaps bucket b = iy·n + ix.
    bucket_start: Vec<u32>,
    bucket_items: Vec<u32>,
}

/// Distance from `p` to the segment a-b.
fn seg_dist(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (a[0] + t * dx - p[0]).hypot(a[1] + t * dy - p[1])
}

fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Snaps coordinates spade would reject as underflowing (|x| < 2⁻¹⁴²) to 0.
fn spade_safe(x: f64) -> f64 {
    if x.abs() < 1e-30 { 0.0 } else { x }
}

impl Triangulation {
    /// The triangulation of `situations` (any number, any order; situations
    /// with a non-finite direction get no weight ever).
    pub fn new(situations: &[Situation]) -> Self {
        let n = situations.len();
        let pts: Vec<Option<[f64; 2]>> = situations.iter().map(|s| project(s.dir)).collect();
        // Merge near-duplicates: union-find over pairs within MERGE_TOL,
        // found by a sweep in x.
        let mut parent: Vec<usize> = (0..n).collect();
        fn find(parent: &mut [usize], mut i: usize) -> usize {
            while parent[i] != i {
                parent[i] = parent[parent[i]];
                i = parent[i];
            }
            i
        }
        let mut by_x: Vec<usize> = (0..n).filter(|&i| pts[i].is_some()).collect();
        by_x.sort_by(|&a, &b| {
            let (pa, pb) = (pts[a].unwrap_or_default(), pts[b].unwrap_or_default());
            pa[0].total_cmp(&pb[0]).then(a.cmp(&b))
        });
        for (k, &i) in by_x.iter().enumerate() {
            let pi = pts[i].unwrap_or_default();
            for &j in &by_x[k + 1..] {
                let pj = pts[j].unwrap_or_default();
                if pj[0] - pi[0] > MERGE_TOL {
                    break;
                }
                if (pj[0] - pi[0]).hypot(pj[1] - pi[1]) <= MERGE_TOL {
                    let (ri, rj) = (find(&mut parent, i), find(&mut parent, j));
                    // The smaller situation index is the root (and the position).
                    let (lo, hi) = if ri < rj { (ri, rj) } else { (rj, ri) };
                    parent[hi] = lo;
                }
            }
        }
        // Vertices in order of their first (root) situation.
        let mut vert_of_root = vec![u32::MAX; n];
        let mut verts = Vec::new();
        let mut groups: Vec<Vec<u32>> = Vec::new();
        for (i, p) in pts.iter().enumerate() {
            let Some(p) = *p else { continue };
            let r = find(&mut parent, i);
            if vert_of_root[r] == u32::MAX {
                vert_of_root[r] = verts.len() as u32;
                // The root has the smallest index of its set, so it comes first.
                verts.push(p);
                groups.push(Vec::new());
            }
            groups[vert_of_root[r] as usize].push(i as u32);
        }
        let mut member_start = Vec::with_capacity(groups.len() + 1);
        let mut members = Vec::with_capacity(n);
        member_start.push(0);
        for g in &groups {
            members.extend_from_slice(g);
            member_start.push(members.len() as u32);
        }

        let (tris, hull) = triangulate(&verts);
        let mut t = Triangulation {
            n_situations: n,
            verts,
            member_start,
            members,
            tris,
            hull,
            bucket_n: 1,
            bucket_start: vec![0, 0],
            bucket_items: Vec::new(),
        };
        t.build_buckets();
        t
    }

    fn build_buckets(&mut self) {
        let nb = ((self.tris.len() as f64).sqrt().ceil() as usize).clamp(1, MAX_BUCKETS);
        let cell = -2.0 * BUCKET_LO / nb as f64;
        let clampi = |v: f64| ((v.floor().max(0.0)) as usize).min(nb - 1);
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); nb * nb];
        for (ti, t) in self.tris.iter().enumerate() {
            let p = t.map(|v| self.verts[v as usize]);
            let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            for q in p {
                x0 = x0.min(q[0]);
                x1 = x1.max(q[0]);
                y0 = y0.min(q[1]);
                y1 = y1.max(q[1]);
            }
            let ix0 = clampi((x0 - BUCKET_PAD - BUCKET_LO) / cell);
            let ix1 = clampi((x1 + BUCKET_PAD - BUCKET_LO) / cell);
            let iy0 = clampi((y0 - BUCKET_PAD - BUCKET_LO) / cell);
            let iy1 = clampi((y1 + BUCKET_PAD - BUCKET_LO) / cell);
            for iy in iy0..=iy1 {
                for ix in ix0..=ix1 {
                    lists[iy * nb + ix].push(ti as u32);
                }
            }
        }
        self.bucket_n = nb;
        self.bucket_start = Vec::with_capacity(nb * nb + 1);
        self.bucket_items.clear();
        self.bucket_start.push(0);
        for l in lists {
            self.bucket_items.extend_from_slice(&l);
            self.bucket_start.push(self.bucket_items.len() as u32);
        }
    }

    /// Number of situations of the table this was built from.
    pub fn situation_count(&self) -> usize {
        self.n_situations
    }

    /// Number of vertices (distinct directions after merging).
    pub fn vertex_count(&self) -> usize {
        self.verts.len()
    }

    /// Projected position of vertex `v`.
    pub fn vertex(&self, v: usize) -> Option<[f64; 2]> {
        self.verts.get(v).copied()
    }

    /// The situations of vertex `v` (empty when out of range).
    pub fn members(&self, v: usize) -> &[u32] {
        match (self.member_start.get(v), self.member_start.get(v + 1)) {
            (Some(&a), Some(&b)) => &self.members[a as usize..b as usize],
            _ => &[],
        }
    }

    /// The triangles (vertex indices, counter-clockwise).
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.tris
    }

    /// The boundary segments the outside-the-hull rule projects onto.
    pub fn hull(&self) -> &[[u32; 2]] {
        &self.hull
    }

    /// Whether the projected point `p` lies inside (or on) the hull; false
    /// for degenerate (triangle-free) triangulations.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        matches!(self.locate(p), Located::Inside(..))
    }

    fn bucket_of(&self, p: [f64; 2]) -> usize {
        let nb = self.bucket_n;
        let inv = nb as f64 / (-2.0 * BUCKET_LO);
        let clampi = |v: f64| {
            if v.is_nan() {
                0
            } else {
                ((v.floor().max(0.0)) as usize).min(nb - 1)
            }
        };
        clampi((p[1] - BUCKET_LO) * inv) * nb + clampi((p[0] - BUCKET_LO) * inv)
    }

    fn bary(&self, t: usize, p: [f64; 2]) -> [f64; 3] {
        let [a, b, c] = self.tris[t].map(|v| self.verts[v as usize]);
        let area = cross(a, b, c);
        // cross(p, b, c) etc.: exactly area at the vertex itself, so a
        // vertex gets weight 1.0 exactly.
        [
            cross(p, b, c) / area,
            cross(p, c, a) / area,
            cross(p, a, b) / area,
        ]
    }

    fn locate(&self, p: [f64; 2]) -> Located {
        match self.verts.len() {
            0 => return Located::Empty,
            1 => return Located::Single,
            _ => {}
        }
        if !self.tris.is_empty() {
            let b = self.bucket_of(p);
            let (s, e) = (
                self.bucket_start[b] as usize,
                self.bucket_start[b + 1] as usize,
            );
            for &t in &self.bucket_items[s..e] {
                let w = self.bary(t as usize, p);
                if w.iter().all(|&x| x >= -INSIDE_TOL) {
                    let w = w.map(|x| x.max(0.0));
                    let sum: f64 = w.iter().sum();
                    if sum > 0.0 && sum.is_finite() {
                        return Located::Inside(t as usize, w.map(|x| x / sum));
                    }
                }
            }
        }
        // Outside: the nearest point of the boundary (unique for a convex hull).
        let mut best = (f64::INFINITY, 0usize, 0.0f64, self.verts[0]);
        for (k, seg) in self.hull.iter().enumerate() {
            let (a, b) = (self.verts[seg[0] as usize], self.verts[seg[1] as usize]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len2 = dx * dx + dy * dy;
            let t = if len2 > 0.0 {
                (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let q = [a[0] + t * dx, a[1] + t * dy];
            let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
            if d2 < best.0 {
                best = (d2, k, t, q);
            }
        }
        if best.0.is_finite() {
            Located::Outside(best.1, best.2, best.3)
        } else {
            Located::Single
        }
    }

    /// Weights of the projected point `p` (see the module docs).
    pub fn weights_at(&self, p: [f64; 2]) -> ScatteredWeights {
        let p = if p.iter().all(|v| v.is_finite()) {
            p
        } else {
            [0.0, 0.0]
        };
        match self.locate(p) {
            Located::Empty => ScatteredWeights::NONE,
            Located::Single => ScatteredWeights {
                vert: [0; 3],
                w: [1.0, 0.0, 0.0],
            },
            Located::Inside(t, w) => {
                let mut out = ScatteredWeights {
                    vert: self.tris[t],
                    w,
                };
                for (v, w) in out.vert.iter_mut().zip(out.w.iter_mut()) {
                    if *w <= 0.0 {
                        *w = 0.0;
                        *v = 0;
                    }
                }
                out
            }
            Located::Outside(k, t, _) => {
                let [a, b] = self.hull[k];
                let mut out = ScatteredWeights {
                    vert: [a, b, 0],
                    w: [1.0 - t, t, 0.0],
                };
                for (v, w) in out.vert.iter_mut().zip(out.w.iter_mut()) {
                    if *w <= 0.0 {
                        *w = 0.0;
                        *v = 0;
                    }
                }
                out
            }
        }
    }

    /// Weights of a light direction in the tangent frame (any length; below
    /// the horizon clamps to it; zero or non-finite vectors are the zenith).
    pub fn weights_dir(&self, dir: DVec3) -> ScatteredWeights {
        self.weights_at(project(dir).unwrap_or([0.0, 0.0]))
    }

    /// Weights of the light at (θ, φ) in degrees.
    pub fn weights(&self, theta_deg: f64, phi_deg: f64) -> ScatteredWeights {
        if !theta_deg.is_finite() || !phi_deg.is_finite() {
            return self.weights_at([0.0, 0.0]);
        }
        self.weights_dir(super::dir_from_angles(theta_deg, phi_deg))
    }

    /// Marks (in `needed`, one slot per situation) every situation a
    /// direction within `margin_rad` radians of `dir` can take weight from:
    /// the vertices of every triangle near its projection and the ends of
    /// every hull edge near its nearest hull point. Conservative (a superset);
    /// used to decide which planes to upload. Directions that
    /// [`project`] rejects mark the zenith's situations.
    pub fn mark_needed(&self, dir: DVec3, margin_rad: f64, needed: &mut [bool]) {
        let p = project(dir).unwrap_or([0.0, 0.0]);
        // The disk radius 1 is π/2 of arc, and the projection stretches
        // tangential distances by θ / sin θ ≤ π/2: an arc of δ radians moves
        // the projected point by at most δ.
        let m = margin_rad.max(0.0) + 1e-9;
        let mut mark_vert = |v: u32| {
            for &s in self.members(v as usize) {
                if let Some(slot) = needed.get_mut(s as usize) {
                    *slot = true;
                }
            }
        };
        let w = self.weights_at(p);
        for (&v, &wt) in w.vert.iter().zip(&w.w) {
            if wt > 0.0 {
                mark_vert(v);
            }
        }
        if self.verts.len() == 1 {
            mark_vert(0);
            return;
        }
        // Triangles within m of p.
        if !self.tris.is_empty() {
            let lo = self.bucket_of([p[0] - m, p[1] - m]);
            let hi = self.bucket_of([p[0] + m, p[1] + m]);
            let nb = self.bucket_n;
            let (ix0, iy0, ix1, iy1) = (lo % nb, lo / nb, hi % nb, hi / nb);
            for iy in iy0..=iy1 {
                for ix in ix0..=ix1 {
                    let b = iy * nb + ix;
                    let (s, e) = (
                        self.bucket_start[b] as usize,
                        self.bucket_start[b + 1] as usize,
                    );
                    for &t in &self.bucket_items[s..e] {
                        let tv = self.tris[t as usize];
                        let inside = self.bary(t as usize, p).iter().all(|&x| x >= -INSIDE_TOL);
                        let near = inside
                            || (0..3).any(|k| {
                                let (a, b) = (tv[k], tv[(k + 1) % 3]);
                                seg_dist(self.verts[a as usize], self.verts[b as usize], p) <= m
                            });
                        if near {
                            tv.into_iter().for_each(&mut mark_vert);
                        }
                    }
                }
            }
        }
        // Hull edges near the nearest hull point (the identity inside): the
        // nearest-point map is 1-Lipschitz, so every direction within m
        // projects within m of it.
        let q = match self.locate(p) {
            Located::Outside(_, _, q) => q,
            _ => p,
        };
        for seg in &self.hull {
            let (a, b) = (self.verts[seg[0] as usize], self.verts[seg[1] as usize]);
            if seg_dist(a, b, q) <= m {
                mark_vert(seg[0]);
                mark_vert(seg[1]);
            }
        }
    }

    /// The triangulation as the words of a GPU storage buffer placed at word
    /// `base` of the buffer (offsets inside are absolute, floats are f32
    /// bits). Header, [`GPU_HEADER_WORDS`] words:
    ///
    /// | word | value |
    /// |---|---|
    /// | 0 | vertex count V |
    /// | 1 | offset of the vertices: 4 words each, x, y (f32), member start (absolute), member count |
    /// | 2 | offset of the members (situation indices) |
    /// | 3 | triangle count T |
    /// | 4 | offset of the triangles: 4 words each, v0, v1, v2, 0 |
    /// | 5 | hull segment count H |
    /// | 6 | offset of the hull: 2 words each, v0, v1 |
    /// | 7 | bucket grid side N |
    /// | 8 | offset of the bucket starts (N² + 1, absolute offsets into the items) |
    /// | 9 | offset of the bucket items (triangle indices) |
    /// | 10 | bucket origin (f32, both axes) |
    /// | 11 | buckets per unit (f32) |
    pub fn gpu_words(&self, base: u32) -> Vec<u32> {
        let nv = self.verts.len() as u32;
        let off_verts = base + GPU_HEADER_WORDS;
        let off_members = off_verts + 4 * nv;
        let off_tris = off_members + self.members.len() as u32;
        let off_hull = off_tris + 4 * self.tris.len() as u32;
        let off_bstart = off_hull + 2 * self.hull.len() as u32;
        let off_bitems = off_bstart + self.bucket_start.len() as u32;
        let nb = self.bucket_n as f64;
        let mut w = vec![
            nv,
            off_verts,
            off_members,
            self.tris.len() as u32,
            off_tris,
            self.hull.len() as u32,
            off_hull,
            self.bucket_n as u32,
            off_bstart,
            off_bitems,
            (BUCKET_LO as f32).to_bits(),
            ((nb / (-2.0 * BUCKET_LO)) as f32).to_bits(),
        ];
        for (v, p) in self.verts.iter().enumerate() {
            let (s, e) = (self.member_start[v], self.member_start[v + 1]);
            w.extend_from_slice(&[
                (p[0] as f32).to_bits(),
                (p[1] as f32).to_bits(),
                off_members + s,
                e - s,
            ]);
        }
        w.extend_from_slice(&self.members);
        for t in &self.tris {
            w.extend_from_slice(&[t[0], t[1], t[2], 0]);
        }
        for h in &self.hull {
            w.extend_from_slice(h);
        }
        w.extend(self.bucket_start.iter().map(|&s| off_bitems + s));
        w.extend_from_slice(&self.bucket_items);
        w
    }
}

/// Delaunay triangles (counter-clockwise) and boundary segments of `pts`
/// (distinct, finite, in the closed unit disk). Collinear points give no
/// triangle and the chain of consecutive points along their line.
fn triangulate(pts: &[[f64; 2]]) -> (Vec<[u32; 3]>, Vec<[u32; 2]>) {
    if pts.len() < 2 {
        return (Vec::new(), Vec::new());
    }
    let mut dt: DelaunayTriangulation<Point2<f64>> = DelaunayTriangulation::new();
    // spade's vertex index → ours.
    let mut ours: Vec<u32> = Vec::with_capacity(pts.len());
    for (i, p) in pts.iter().enumerate() {
        match dt.insert(Point2::new(spade_safe(p[0]), spade_safe(p[1]))) {
            Ok(h) => {
                let k = h.index();
                if k >= ours.len() {
                    ours.resize(k + 1, u32::MAX);
                }
                if ours[k] == u32::MAX {
                    ours[k] = i as u32;
                }
            }
            // Finite coordinates in [-1, 1] are always accepted; a rejected
            // point simply gets no weight.
            Err(_) => continue,
        }
    }
    let map = |k: usize| ours.get(k).copied().filter(|&v| v != u32::MAX);
    let mut tris = Vec::with_capacity(dt.num_inner_faces());
    for f in dt.inner_faces() {
        let v = f.vertices();
        let (Some(a), Some(b), Some(c)) = (
            map(v[0].fix().index()),
            map(v[1].fix().index()),
            map(v[2].fix().index()),
        ) else {
            continue;
        };
        // Counter-clockwise in our coordinates.
        if cross(pts[a as usize], pts[b as usize], pts[c as usize]) > 0.0 {
            tris.push([a, b, c]);
        } else {
            tris.push([a, c, b]);
        }
    }
    let tris = remove_slivers(pts, tris);
    if tris.is_empty() {
        // Collinear: order along the line through the two farthest-apart
        // points' direction (the first and the farthest from it).
        let a = pts[0];
        let far = pts
            .iter()
            .max_by(|p, q| {
                let dp = (p[0] - a[0]).hypot(p[1] - a[1]);
                let dq = (q[0] - a[0]).hypot(q[1] - a[1]);
                dp.total_cmp(&dq)
            })
            .copied()
            .unwrap_or(a);
        let dir = [far[0] - a[0], far[1] - a[1]];
        let mut order: Vec<u32> = (0..pts.len() as u32).collect();
        order.sort_by(|&i, &j| {
            let s = |k: u32| {
                let p = pts[k as usize];
                (p[0] - a[0]) * dir[0] + (p[1] - a[1]) * dir[1]
            };
            s(i).total_cmp(&s(j))
        });
        let hull = order.windows(2).map(|w| [w[0], w[1]]).collect();
        return (Vec::new(), hull);
    }
    // The boundary: edges of exactly one triangle, in that triangle's
    // (counter-clockwise) direction.
    let mut count: HashMap<(u32, u32), u32> = HashMap::new();
    for t in &tris {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            *count.entry((a.min(b), a.max(b))).or_default() += 1;
        }
    }
    let mut hull = Vec::new();
    for t in &tris {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            if count.get(&(a.min(b), a.max(b))) == Some(&1) {
                hull.push([a, b]);
            }
        }
    }
    (tris, hull)
}

/// Height of triangle `t` over its longest edge, and that edge's position
/// (0: v0-v1, 1: v1-v2, 2: v2-v0).
fn height(pts: &[[f64; 2]], t: [u32; 3]) -> (f64, usize) {
    let p = t.map(|v| pts[v as usize]);
    let len = |i: usize| {
        let (a, b) = (p[i], p[(i + 1) % 3]);
        (b[0] - a[0]).hypot(b[1] - a[1])
    };
    let (k, longest) = (0..3)
        .map(|i| (i, len(i)))
        .fold((0, 0.0), |acc, x| if x.1 > acc.1 { x } else { acc });
    let area2 = cross(p[0], p[1], p[2]).abs();
    (if longest > 0.0 { area2 / longest } else { 0.0 }, k)
}

/// Removes slivers: triangles whose vertex opposite the longest edge lies
/// within [`SLIVER_TOL`] of it. They appear on the hull where points are
/// collinear but for rounding (a θ column of a partial grid, a line of
/// lights), and their barycentric weights would swing from one vertex to
/// another across a width of rounding error. A sliver (a, b, c) with b near
/// edge a-c is dropped and the triangle across a-c, (a, c, x), is split into
/// (a, b, x) and (b, c, x), so b becomes a vertex on the edge and the union
/// of the triangles is unchanged up to the sliver's width. Without a triangle
/// across a-c (a-c on the hull), the sliver is simply dropped; its edges a-b
/// and b-c become the boundary.
fn remove_slivers(pts: &[[f64; 2]], tris: Vec<[u32; 3]>) -> Vec<[u32; 3]> {
    let mut tris: Vec<Option<[u32; 3]>> = tris.into_iter().map(Some).collect();
    let ccw = |a: u32, b: u32, c: u32| {
        if cross(pts[a as usize], pts[b as usize], pts[c as usize]) >= 0.0 {
            [a, b, c]
        } else {
            [a, c, b]
        }
    };
    let cap = 4 * tris.len() + 16;
    for _ in 0..cap {
        let Some((i, t, k)) = tris.iter().enumerate().find_map(|(i, t)| {
            let t = (*t)?;
            let (h, k) = height(pts, t);
            (h < SLIVER_TOL).then_some((i, t, k))
        }) else {
            break;
        };
        let (a, c, b) = (t[k], t[(k + 1) % 3], t[(k + 2) % 3]);
        tris[i] = None;
        let across = tris
            .iter()
            .position(|u| u.is_some_and(|u| u.contains(&a) && u.contains(&c) && !u.contains(&b)));
        if let Some(j) = across
            && let Some(u) = tris[j]
            && let Some(&x) = u.iter().find(|&&v| v != a && v != c)
        {
            tris[j] = Some(ccw(a, b, x));
            tris.push(Some(ccw(b, c, x)));
        }
    }
    // Whatever the cap left is dropped: a sliver's weights are meaningless.
    tris.into_iter()
        .flatten()
        .filter(|&t| height(pts, t).0 >= SLIVER_TOL)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lighting::{Situation, dir_from_angles};
    use proptest::prelude::*;

    /// A dome: rings of lights at a few θ with staggered φ, no zenith light.
    fn dome() -> Vec<Situation> {
        let mut s = Vec::new();
        for (k, &theta) in [15.0, 35.0, 55.0, 75.0].iter().enumerate() {
            let n = 6 + 4 * k;
            for j in 0..n {
                let phi = 360.0 * (j as f64 + 0.5 * (k % 2) as f64) / n as f64;
                s.push(Situation::from_angles(theta, phi));
            }
        }
        s
    }

    /// The 12 light directions of samples/psm-cat (a sparse one-sided dome).
    fn cat() -> Vec<Situation> {
        [
            [0.403259, 0.480808, 0.778592],
            [0.098227, 0.163712, 0.981606],
            [-0.065483, 0.180077, 0.981470],
            [-0.127999, 0.431998, 0.892745],
            [-0.328606, 0.485085, 0.810377],
            [-0.110339, 0.535930, 0.837021],
            [0.239071, 0.414390, 0.878138],
            [0.064230, 0.417497, 0.906406],
            [0.129310, 0.339438, 0.931698],
            [0.032395, 0.340151, 0.939813],
            [0.098532, 0.049266, 0.993914],
            [-0.161190, 0.354617, 0.921013],
        ]
        .iter()
        .filter_map(|d| Situation::from_dir(DVec3::from_array(*d)))
        .collect()
    }

    /// A dome with near-duplicates: each of a few lights doubled at tiny offsets.
    fn with_duplicates() -> Vec<Situation> {
        let mut s = dome();
        let extra: Vec<Situation> = s
            .iter()
            .step_by(5)
            .enumerate()
            .map(|(k, x)| Situation::from_angles(x.theta_deg + 1e-7 * (k + 1) as f64, x.phi_deg))
            .collect();
        s.extend(extra);
        // And a pair closer than the triangle scale but above the merge tolerance.
        s.push(Situation::from_angles(45.0, 100.0));
        s.push(Situation::from_angles(45.02, 100.0));
        s
    }

    fn collinear() -> Vec<Situation> {
        [10.0, 30.0, 60.0]
            .iter()
            .map(|&t| Situation::from_angles(t, 40.0))
            .collect()
    }

    /// A grid over a quarter of φ in θ-major order (not the grid layout):
    /// collinear columns on the hull, where rounding makes slivers.
    fn partial_grid() -> Vec<Situation> {
        let mut s = Vec::new();
        for i in 0..6 {
            for j in 0..4 {
                s.push(Situation::from_angles(
                    10.0 + 15.0 * i as f64,
                    30.0 * j as f64,
                ));
            }
        }
        s
    }

    fn sets() -> Vec<(&'static str, Vec<Situation>)> {
        vec![
            ("dome", dome()),
            ("partial grid", partial_grid()),
            ("cat", cat()),
            ("duplicates", with_duplicates()),
            ("collinear", collinear()),
            ("single", vec![Situation::from_angles(30.0, 10.0)]),
            (
                "two",
                vec![
                    Situation::from_angles(30.0, 10.0),
                    Situation::from_angles(50.0, 200.0),
                ],
            ),
        ]
    }

    fn dense(t: &Triangulation, w: &ScatteredWeights) -> Vec<f64> {
        let mut d = vec![0.0; t.situation_count()];
        for (i, x) in w.expand(t) {
            d[i] += x;
        }
        d
    }

    fn check_valid(name: &str, t: &Triangulation, w: &ScatteredWeights, what: &str) {
        let mut sum = 0.0;
        for (i, x) in w.expand(t) {
            assert!(
                i < t.situation_count(),
                "{name}: {what}: index {i} out of range"
            );
            assert!(
                x.is_finite() && x >= 0.0,
                "{name}: {what}: situation {i} weight {x}"
            );
            sum += x;
        }
        assert!(
            (sum - 1.0).abs() < 1e-9,
            "{name}: {what}: weights sum to {sum}, expected 1 ({w:?})"
        );
    }

    fn any_dir() -> impl Strategy<Value = DVec3> {
        prop_oneof![
            (-1.0f64..=1.0, 0.0f64..360.0).prop_map(|(z, phi)| {
                let r = (1.0 - z * z).max(0.0).sqrt();
                let (s, c) = phi.to_radians().sin_cos();
                DVec3::new(r * c, r * s, z)
            }),
            (-10.0f64..10.0, -10.0f64..10.0, -10.0f64..10.0)
                .prop_map(|(x, y, z)| DVec3::new(x, y, z)),
            Just(DVec3::Z),
            Just(DVec3::NEG_Z),
            Just(DVec3::ZERO),
            Just(DVec3::new(f64::NAN, 0.0, 1.0)),
            (0.0f64..360.0).prop_map(|p| dir_from_angles(90.0, p)),
            (0.0f64..360.0).prop_map(|p| dir_from_angles(1e-7, p)),
            (90.0f64..=180.0, 0.0f64..360.0).prop_map(|(t, p)| dir_from_angles(t, p)),
        ]
    }

    proptest! {
        #[test]
        fn weights_valid_on_whole_sphere(dir in any_dir()) {
            for (name, s) in sets() {
                let t = Triangulation::new(&s);
                let w = t.weights_dir(dir);
                check_valid(name, &t, &w, &format!("dir {dir:?}"));
            }
        }

        /// Moving the light by ε moves every weight by O(ε): inside
        /// triangles (Lipschitz with the inverse triangle height), across
        /// edges, across the hull boundary and outside it.
        #[test]
        fn continuous(theta in 0.0f64..100.0, phi in 0.0f64..360.0, dt in -1.0f64..1.0, dp in -1.0f64..1.0) {
            let eps = 1e-7;
            for (name, s) in sets() {
                let t = Triangulation::new(&s);
                let a = dense(&t, &t.weights(theta, phi));
                let b = dense(&t, &t.weights(theta + eps * dt, phi + eps * dp));
                let d = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                // Smallest triangle height in the sets ≈ 2e-4 (the 0.02° pair):
                // 1e-7° / 90° / 2e-4 ≈ 1e-5.
                prop_assert!(d < 1e-3, "{}: θ={} φ={}: weights jump by {}", name, theta, phi, d);
            }
        }
    }

    #[test]
    fn exact_at_the_vertices() {
        for (name, s) in sets() {
            let t = Triangulation::new(&s);
            for (i, x) in s.iter().enumerate() {
                let d = dense(&t, &t.weights_dir(x.dir));
                // Merged duplicates share the weight of their vertex.
                let v = (0..t.vertex_count())
                    .find(|&v| t.members(v).contains(&(i as u32)))
                    .expect("every situation has a vertex");
                let share: f64 = t.members(v).iter().map(|&m| d[m as usize]).sum();
                // A merged copy sits within MERGE_TOL of its vertex's position.
                let tol = if t.members(v)[0] == i as u32 {
                    1e-12
                } else {
                    1e-6
                };
                assert!(
                    (share - 1.0).abs() < tol,
                    "{name}: at situation {i} (θ={}, φ={}) its vertex has weight {share}",
                    x.theta_deg,
                    x.phi_deg
                );
            }
        }
    }

    #[test]
    fn near_duplicates_merge_and_stay_finite() {
        let s = with_duplicates();
        let t = Triangulation::new(&s);
        let n = dome().len();
        assert_eq!(
            t.vertex_count(),
            n + 2,
            "the 1e-7° copies merge, the 0.02° pair does not"
        );
        // A copy and its original share the weight equally.
        let d = dense(&t, &t.weights_dir(s[0].dir));
        assert!(
            (d[0] - 0.5).abs() < 1e-12 && (d[n] - 0.5).abs() < 1e-12,
            "{:?}",
            &d[..]
        );
        // Between the close pair: finite, sums to 1.
        for k in 0..=20 {
            let w = t.weights(45.0 + 0.001 * k as f64, 100.0 + 1e-4);
            check_valid("duplicates", &t, &w, &format!("step {k}"));
        }
    }

    #[test]
    fn outside_the_hull_takes_the_nearest_boundary_point() {
        let s = cat();
        let t = Triangulation::new(&s);
        assert!(!t.triangles().is_empty() && t.hull().len() >= 3);
        // Far outside (θ = 80° on the side away from all lights): on the hull.
        let w = t.weights(80.0, 270.0);
        assert!(w.w[2] == 0.0, "at most two hull vertices: {w:?}");
        check_valid("cat", &t, &w, "outside");
        // On the way out along a ray, the weights stop changing once the
        // nearest point is a hull vertex, and below the horizon equal the
        // horizon's.
        let h = dense(&t, &t.weights(90.0, 250.0));
        let b = dense(&t, &t.weights(130.0, 250.0));
        assert_eq!(h, b, "below the horizon clamps to it");
        // Inside: three vertices, barycentric.
        let c = s.iter().fold(DVec3::ZERO, |a, x| a + x.dir);
        let p = project(c).expect("finite");
        assert!(t.contains(p), "the mean direction is inside the hull");
    }

    #[test]
    fn slivers_are_split_and_every_situation_stays_a_vertex() {
        let s = partial_grid();
        let t = Triangulation::new(&s);
        for tri in t.triangles() {
            let (h, _) = height(&t.verts, *tri);
            assert!(h >= SLIVER_TOL, "sliver {tri:?} of height {h}");
        }
        for v in 0..t.vertex_count() as u32 {
            assert!(
                t.triangles().iter().any(|x| x.contains(&v)),
                "vertex {v} ({:?}) is in no triangle",
                t.vertex(v as usize)
            );
        }
        // The union is the quarter annulus' hull: its area is that of the
        // polygon of the boundary.
        let area: f64 = t
            .triangles()
            .iter()
            .map(|x| {
                0.5 * cross(
                    t.verts[x[0] as usize],
                    t.verts[x[1] as usize],
                    t.verts[x[2] as usize],
                )
            })
            .sum();
        let boundary: f64 = t
            .hull()
            .iter()
            .map(|e| {
                let (a, b) = (t.verts[e[0] as usize], t.verts[e[1] as usize]);
                0.5 * (a[0] * b[1] - a[1] * b[0])
            })
            .sum();
        assert!(
            (area - boundary).abs() < 1e-9,
            "triangles {area} vs boundary {boundary}"
        );
    }

    #[test]
    fn degenerate_sets() {
        let t = Triangulation::new(&[]);
        assert_eq!(t.weights(10.0, 10.0), ScatteredWeights::NONE);
        let t = Triangulation::new(&collinear());
        assert!(t.triangles().is_empty(), "{:?}", t.triangles());
        assert_eq!(t.hull().len(), 2);
        // Halfway between θ 10 and 30 on their line.
        let d = dense(&t, &t.weights(20.0, 40.0));
        assert!(
            (d[0] - 0.5).abs() < 1e-9 && (d[1] - 0.5).abs() < 1e-9,
            "{d:?}"
        );
        // A NaN direction gives no weight to it and does not poison the rest.
        let mut s = collinear();
        s.push(Situation {
            theta_deg: f64::NAN,
            phi_deg: 0.0,
            dir: DVec3::new(f64::NAN, 0.0, 1.0),
        });
        let t = Triangulation::new(&s);
        let d = dense(&t, &t.weights(20.0, 40.0));
        assert_eq!(d[3], 0.0);
        check_valid("nan member", &t, &t.weights(20.0, 40.0), "θ=20");
    }

    #[test]
    fn needed_covers_weights_with_margin() {
        for (name, s) in sets() {
            let t = Triangulation::new(&s);
            for theta in [0.0, 5.0, 20.0, 44.0, 70.0, 89.0, 120.0] {
                for phi in [0.0, 33.0, 100.0, 250.0, 359.9] {
                    let mut need = vec![false; s.len()];
                    t.mark_needed(dir_from_angles(theta, phi), 1f64.to_radians(), &mut need);
                    for dt in [-0.9, 0.0, 0.9] {
                        for dp in [-0.9, 0.0, 0.9] {
                            // A direction within 1° (the φ step is ≤ 0.9° of arc only
                            // where sin θ ≤ 1; scale it).
                            let st = theta.to_radians().sin().max(0.05);
                            let w = t.weights(theta + dt * 0.7, phi + dp * 0.7 / st);
                            for (i, x) in w.expand(&t) {
                                assert!(
                                    x <= 0.0 || need[i],
                                    "{name}: θ={theta} φ={phi} (+{dt}, +{dp}): situation {i} not marked"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn gpu_words_layout() {
        let s = dome();
        let t = Triangulation::new(&s);
        let w = t.gpu_words(16);
        assert_eq!(w[0] as usize, t.vertex_count());
        assert_eq!(w[1], 16 + GPU_HEADER_WORDS);
        // The last bucket start is the end of the items: the buffer's end.
        let last = (w[8] - 16) as usize + t.bucket_n * t.bucket_n;
        assert_eq!(w[last] as usize, 16 + w.len());
        // Vertex 0's members are where its entry says.
        let (ms, mc) = (w[(w[1] - 16) as usize + 2], w[(w[1] - 16) as usize + 3]);
        assert_eq!(mc, 1);
        assert_eq!(w[(ms - 16) as usize], t.members(0)[0]);
    }
}
