//! Defects the virtual rig can put on a part, with their ground truth.
//!
//! A defect is given in part pixels (the ABTF pixels of a perfectly placed
//! part), so benchmarks can compare detections against [`DefectSpec`]s and
//! the truth mask directly. Each kind changes what a real one changes:
//! a scratch and a dent change the geometry (normals), a stain the diffuse
//! albedo and the roughness, a coating fault only the specular layer (F0 and
//! roughness), which diffuse light barely shows.
//!
//! CLI form (`--defect`): `KIND[:key=val,...]`, e.g.
//! `scratch:x=100,y=80,length=60,angle=30,width=1.5,depth=1` or
//! `stain:x=40,y=90,radius=10,strength=0.3`. Every key is optional; a
//! missing position (or scratch direction) is drawn from the part seed
//! inside the ROI when the rig is made.

use super::noise::{Fbm, mix64, smoothstep};
use rand::Rng;
use std::fmt;
use std::str::FromStr;

/// What kind of damage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DefectKind {
    /// A narrow groove: its walls tilt the normal across its direction.
    Scratch,
    /// A smooth bowl in the surface.
    Dent,
    /// A change of diffuse albedo and roughness (residue, discolouration).
    Stain,
    /// A fault of the specular layer (missing or dull coat): F0 and roughness.
    Coating,
}

impl DefectKind {
    pub const ALL: [DefectKind; 4] = [
        DefectKind::Scratch,
        DefectKind::Dent,
        DefectKind::Stain,
        DefectKind::Coating,
    ];

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            DefectKind::Scratch => "scratch",
            DefectKind::Dent => "dent",
            DefectKind::Stain => "stain",
            DefectKind::Coating => "coating",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// Whether the defect is round (given by `radius`) rather than a line.
    fn is_round(self) -> bool {
        !matches!(self, DefectKind::Scratch)
    }

    /// The magnitude key: depth (px of height) for geometric defects,
    /// strength (0..=1) for the others.
    fn magnitude_key(self) -> &'static str {
        match self {
            DefectKind::Scratch | DefectKind::Dent => "depth",
            DefectKind::Stain | DefectKind::Coating => "strength",
        }
    }

    fn keys(self) -> &'static str {
        match self {
            DefectKind::Scratch => "x, y, length, width, angle, depth",
            DefectKind::Dent => "x, y, radius, length, width, angle, depth",
            DefectKind::Stain | DefectKind::Coating => {
                "x, y, radius, length, width, angle, strength"
            }
        }
    }
}

impl fmt::Display for DefectKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// How pronounced a random defect is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Severity {
    Mild,
    Moderate,
    Strong,
}

/// One defect, in part pixels (ABTF pixels of a perfectly placed part).
#[derive(Debug, Clone, PartialEq)]
pub struct DefectSpec {
    pub kind: DefectKind,
    /// Centre (part pixels, y down); `None`: drawn inside the ROI from the
    /// part seed when the rig is made.
    pub x_px: Option<f64>,
    pub y_px: Option<f64>,
    /// Extent along `angle_deg`: the scratch length, or the diameter of the
    /// round kinds.
    pub length_px: f64,
    /// Extent across: the scratch (groove) width, or the diameter across of
    /// the round kinds (equal to `length_px` for a circle).
    pub width_px: f64,
    /// Direction of the length, degrees counter-clockwise on screen from +u
    /// (like φ); `None`: drawn from the part seed (scratches only; round
    /// kinds use 0).
    pub angle_deg: Option<f64>,
    /// Scratch and dent: depth in pixels of height (slope = depth / half
    /// width); stain and coating: strength in [0, 1].
    pub strength: f64,
}

impl DefectSpec {
    /// A defect of `kind` with the default size and magnitude at a position
    /// drawn later from the part seed.
    pub fn new(kind: DefectKind) -> Self {
        let (length, width, strength) = match kind {
            DefectKind::Scratch => (40.0, 1.5, 0.4),
            DefectKind::Dent => (12.0, 12.0, 0.6),
            DefectKind::Stain => (16.0, 16.0, 0.3),
            DefectKind::Coating => (20.0, 20.0, 0.8),
        };
        Self {
            kind,
            x_px: None,
            y_px: None,
            length_px: length,
            width_px: width,
            angle_deg: None,
            strength,
        }
    }

    /// The default defect of `kind` centred at (x, y) part pixels.
    pub fn at(kind: DefectKind, x_px: f64, y_px: f64) -> Self {
        Self {
            x_px: Some(x_px),
            y_px: Some(y_px),
            ..Self::new(kind)
        }
    }

    /// The centre, once resolved.
    pub fn center(&self) -> Option<[f64; 2]> {
        Some([self.x_px?, self.y_px?])
    }

    /// Radius of a circle around the centre that holds the whole defect.
    pub fn reach_px(&self) -> f64 {
        0.5 * self.length_px.max(self.width_px)
    }
}

/// A `--defect` spec that cannot be parsed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DefectSpecError {
    #[error("defect `{spec}`: unknown kind `{kind}` (expected scratch, dent, stain or coating)")]
    UnknownKind { spec: String, kind: String },
    #[error("defect `{spec}`: `{item}` is not key=value")]
    Malformed { spec: String, item: String },
    #[error("defect `{spec}`: unknown key `{key}` for {kind} (expected {expected})")]
    UnknownKey {
        spec: String,
        key: String,
        kind: &'static str,
        expected: &'static str,
    },
    #[error("defect `{spec}`: key `{key}` given twice")]
    Duplicate { spec: String, key: String },
    #[error("defect `{spec}`: invalid value for `{key}` ({value}): {why}")]
    InvalidValue {
        spec: String,
        key: String,
        value: String,
        why: &'static str,
    },
    #[error("defect `{spec}`: `radius` and `{key}` both set the size; give one")]
    Conflict { spec: String, key: String },
}

impl FromStr for DefectSpec {
    type Err = DefectSpecError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let spec = s.trim();
        let (kind_str, rest) = match spec.split_once(':') {
            Some((k, r)) => (k.trim(), Some(r)),
            None => (spec, None),
        };
        let kind = DefectKind::from_name(kind_str).ok_or_else(|| DefectSpecError::UnknownKind {
            spec: spec.to_string(),
            kind: kind_str.to_string(),
        })?;
        let mut d = DefectSpec::new(kind);
        let mut seen: Vec<&str> = Vec::new();
        let mut radius = None;
        for item in rest.unwrap_or("").split(',') {
            let item = item.trim();
            if item.is_empty() {
                continue;
            }
            let (key, value) = item
                .split_once('=')
                .ok_or_else(|| DefectSpecError::Malformed {
                    spec: spec.to_string(),
                    item: item.to_string(),
                })?;
            let (key, value) = (key.trim(), value.trim());
            let known = match key {
                "x" | "y" | "length" | "width" | "angle" => true,
                "radius" => kind.is_round(),
                k => k == kind.magnitude_key(),
            };
            if !known {
                return Err(DefectSpecError::UnknownKey {
                    spec: spec.to_string(),
                    key: key.to_string(),
                    kind: kind.name(),
                    expected: kind.keys(),
                });
            }
            if seen.contains(&key) {
                return Err(DefectSpecError::Duplicate {
                    spec: spec.to_string(),
                    key: key.to_string(),
                });
            }
            seen.push(key);
            let invalid = |why| DefectSpecError::InvalidValue {
                spec: spec.to_string(),
                key: key.to_string(),
                value: value.to_string(),
                why,
            };
            let v: f64 = value.parse().map_err(|_| invalid("not a number"))?;
            if !v.is_finite() {
                return Err(invalid("not finite"));
            }
            match key {
                "x" => d.x_px = Some(v),
                "y" => d.y_px = Some(v),
                "angle" => d.angle_deg = Some(v),
                "length" | "width" | "radius" => {
                    if v <= 0.0 {
                        return Err(invalid("must be > 0"));
                    }
                    match key {
                        "length" => d.length_px = v,
                        "width" => d.width_px = v,
                        _ => radius = Some(v),
                    }
                }
                _ => {
                    if v < 0.0 {
                        return Err(invalid("must be >= 0"));
                    }
                    if kind.magnitude_key() == "strength" && v > 1.0 {
                        return Err(invalid("must be in [0, 1]"));
                    }
                    d.strength = v;
                }
            }
        }
        if let Some(r) = radius {
            if let Some(k) = seen.iter().find(|k| **k == "length" || **k == "width") {
                return Err(DefectSpecError::Conflict {
                    spec: spec.to_string(),
                    key: k.to_string(),
                });
            }
            d.length_px = 2.0 * r;
            d.width_px = 2.0 * r;
        } else if kind.is_round() {
            // A round defect given one diameter only stays round.
            match (seen.contains(&"length"), seen.contains(&"width")) {
                (true, false) => d.width_px = d.length_px,
                (false, true) => d.length_px = d.width_px,
                _ => {}
            }
        }
        Ok(d)
    }
}

impl fmt::Display for DefectSpec {
    /// The CLI form, which [`DefectSpec::from_str`] reads back.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut items = Vec::new();
        if let Some(x) = self.x_px {
            items.push(format!("x={x}"));
        }
        if let Some(y) = self.y_px {
            items.push(format!("y={y}"));
        }
        if self.kind.is_round() && self.length_px == self.width_px {
            items.push(format!("radius={}", 0.5 * self.length_px));
        } else {
            items.push(format!("length={}", self.length_px));
            items.push(format!("width={}", self.width_px));
        }
        if let Some(a) = self.angle_deg {
            items.push(format!("angle={a}"));
        }
        items.push(format!("{}={}", self.kind.magnitude_key(), self.strength));
        write!(f, "{}:{}", self.kind, items.join(","))
    }
}

/// A random defect of `kind` and `severity`, placed wholly inside an ROI of
/// `roi` = [width, height] part pixels (for benchmarks).
pub fn random_defect<R: Rng + ?Sized>(
    kind: DefectKind,
    severity: Severity,
    roi: [u32; 2],
    rng: &mut R,
) -> DefectSpec {
    let level = match severity {
        Severity::Mild => 0.0,
        Severity::Moderate => 1.0,
        Severity::Strong => 2.0,
    };
    // Lerp inside the severity's band of [lo, hi] (three equal bands).
    let mut pick = |lo: f64, hi: f64| {
        let t = (level + rng.random::<f64>()) / 3.0;
        lo + (hi - lo) * t
    };
    let mut d = DefectSpec::new(kind);
    match kind {
        DefectKind::Scratch => {
            d.length_px = pick(15.0, 90.0);
            d.width_px = pick(0.8, 3.0);
            d.strength = pick(0.12, 1.0);
        }
        DefectKind::Dent => {
            let r = pick(3.0, 14.0);
            d.length_px = 2.0 * r;
            d.width_px = 2.0 * r;
            d.strength = pick(0.2, 1.4);
        }
        DefectKind::Stain => {
            let r = pick(4.0, 18.0);
            d.length_px = 2.0 * r;
            d.width_px = 2.0 * r * pick(0.6, 1.0);
            d.strength = pick(0.08, 0.5);
        }
        DefectKind::Coating => {
            let r = pick(5.0, 20.0);
            d.length_px = 2.0 * r;
            d.width_px = 2.0 * r * pick(0.6, 1.0);
            d.strength = pick(0.3, 1.0);
        }
    }
    let angle = rng.random::<f64>() * 180.0;
    d.angle_deg = Some(angle);
    let u = [rng.random::<f64>(), rng.random::<f64>()];
    let c = place_inside(&d, angle, roi, u);
    d.x_px = Some(c[0]);
    d.y_px = Some(c[1]);
    d
}

/// A centre that keeps the defect inside the ROI where it fits (else the ROI
/// centre on that axis); `u` are two uniforms in [0, 1).
fn place_inside(d: &DefectSpec, angle_deg: f64, roi: [u32; 2], u: [f64; 2]) -> [f64; 2] {
    let (s, c) = angle_deg.to_radians().sin_cos();
    let hl = 0.5 * d.length_px;
    let hw = 0.5 * d.width_px;
    // Half extents of the rotated box, plus a pixel of margin.
    let ex = (hl * c).abs() + (hw * s).abs() + 1.0;
    let ey = (hl * s).abs() + (hw * c).abs() + 1.0;
    let axis = |size: u32, e: f64, u: f64| {
        let size = f64::from(size);
        let span = size - 1.0 - 2.0 * e;
        if span > 0.0 {
            e + u * span
        } else {
            0.5 * (size - 1.0)
        }
    };
    [axis(roi[0], ex, u[0]), axis(roi[1], ey, u[1])]
}

/// Fill in what a spec left to chance (position, scratch direction).
pub(crate) fn resolve<R: Rng + ?Sized>(d: &DefectSpec, roi: [u32; 2], rng: &mut R) -> DefectSpec {
    let mut out = d.clone();
    // Draw in a fixed order whatever is given, so one defect's keys do not
    // shift the next defect's random values.
    let angle = rng.random::<f64>() * 180.0;
    let ux = rng.random::<f64>();
    let uy = rng.random::<f64>();
    let angle = match (d.angle_deg, d.kind) {
        (Some(a), _) => a,
        (None, DefectKind::Scratch) => angle,
        (None, _) => 0.0,
    };
    out.angle_deg = Some(angle);
    if d.x_px.is_none() || d.y_px.is_none() {
        let c = place_inside(d, angle, roi, [ux, uy]);
        out.x_px = Some(d.x_px.unwrap_or(c[0]));
        out.y_px = Some(d.y_px.unwrap_or(c[1]));
    }
    out
}

/// How a defect changes the material at a point (all factors 1 / terms 0
/// outside it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Effect {
    /// Added height gradient (part frame, y up).
    pub grad: [f64; 2],
    pub albedo_mul: [f64; 3],
    pub alpha_mul: f64,
    pub f0_mul: f64,
}

impl Effect {
    pub const NONE: Effect = Effect {
        grad: [0.0, 0.0],
        albedo_mul: [1.0; 3],
        alpha_mul: 1.0,
        f0_mul: 1.0,
    };
}

/// A resolved defect ready to evaluate: local frame precomputed.
#[derive(Debug, Clone)]
pub(crate) struct Shape {
    kind: DefectKind,
    centre: [f64; 2],
    /// Unit direction of the length, y up.
    dir: [f64; 2],
    half_len: f64,
    half_wid: f64,
    strength: f64,
    reach: f64,
    seed: u64,
}

/// Depth at which a dent counts as defect in the truth: 10 % of its depth.
const DENT_TRUTH_FRACTION: f64 = 0.1;
/// Stain and coating weights at and above this count as defect.
const PATCH_TRUTH_WEIGHT: f64 = 0.5;

impl Shape {
    /// `d` must be resolved (centre and angle known); `seed` shapes the
    /// irregular outline of stains and coating faults.
    pub fn new(d: &DefectSpec, seed: u64) -> Self {
        let angle = d.angle_deg.unwrap_or(0.0).to_radians();
        let (s, c) = angle.sin_cos();
        let half_len = 0.5 * d.length_px;
        let half_wid = 0.5 * d.width_px;
        let reach = match d.kind {
            DefectKind::Scratch => half_len.hypot(half_wid) + 2.0,
            DefectKind::Dent => half_len.max(half_wid) + 1.0,
            // The outline wanders up to 30 % outwards.
            DefectKind::Stain | DefectKind::Coating => 1.35 * half_len.max(half_wid) + 1.0,
        };
        Self {
            kind: d.kind,
            centre: [d.x_px.unwrap_or(0.0), d.y_px.unwrap_or(0.0)],
            dir: [c, s],
            half_len,
            half_wid,
            strength: d.strength,
            reach,
            seed: mix64(seed),
        }
    }

    /// Coordinates along and across the defect (y up) of part point (x, y).
    #[inline]
    fn local(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let dx = x - self.centre[0];
        let dy = self.centre[1] - y;
        if dx * dx + dy * dy > self.reach * self.reach {
            return None;
        }
        let s = dx * self.dir[0] + dy * self.dir[1];
        let r = -dx * self.dir[1] + dy * self.dir[0];
        Some((s, r))
    }

    /// A gradient given along / across back in the part frame.
    #[inline]
    fn to_part(&self, gs: f64, gr: f64) -> [f64; 2] {
        [
            gs * self.dir[0] - gr * self.dir[1],
            gs * self.dir[1] + gr * self.dir[0],
        ]
    }

    /// Weight in [0, 1] of a stain or coating fault: an ellipse whose outline
    /// wanders by up to ±30 % (seeded noise), with a soft rim.
    fn patch_weight(&self, x: f64, y: f64, s: f64, r: f64) -> f64 {
        let rho = ((s / self.half_len).powi(2) + (r / self.half_wid).powi(2)).sqrt();
        if rho > 1.35 {
            return 0.0;
        }
        // Lobes of about the radius around the outline (circumference 2πR).
        let wl = (0.8 * self.half_len.min(self.half_wid)).max(3.0);
        let wobble = Fbm::iso(wl, 2).eval(self.seed, x, y);
        let edge = 1.0 + 0.3 * (wobble / 0.35).clamp(-1.0, 1.0);
        1.0 - smoothstep(0.8, 1.0, rho / edge)
    }

    /// Accumulate this defect's change of the material at part point (x, y).
    pub fn apply(&self, x: f64, y: f64, e: &mut Effect) {
        let Some((s, r)) = self.local(x, y) else {
            return;
        };
        match self.kind {
            DefectKind::Scratch => {
                if s.abs() > self.half_len || r.abs() >= self.half_wid {
                    return;
                }
                // Rounded (parabolic) groove h = −d (1 − (r/w)²) · taper(s),
                // the taper easing the depth to zero over the last groove
                // width at either end.
                let w = self.half_wid;
                let prof = 1.0 - (r / w).powi(2);
                let tl = (2.0 * w).max(2.0).min(self.half_len);
                let t = ((self.half_len - s.abs()) / tl).clamp(0.0, 1.0);
                let taper = t * t * (3.0 - 2.0 * t);
                let dtaper = if t > 0.0 && t < 1.0 {
                    6.0 * t * (1.0 - t) / tl * -s.signum()
                } else {
                    0.0
                };
                let d = self.strength;
                let gr = d * taper * 2.0 * r / (w * w);
                let gs = -d * prof * dtaper;
                let g = self.to_part(gs, gr);
                e.grad[0] += g[0];
                e.grad[1] += g[1];
                // The groove floor is torn and rougher than the surface.
                e.alpha_mul *= 1.0 + 0.8 * prof * taper;
            }
            DefectKind::Dent => {
                // Bowl h = −d (1 − ρ²)², ρ the elliptic radius: C¹ at the rim.
                let (a, b) = (self.half_len, self.half_wid);
                let rho2 = (s / a).powi(2) + (r / b).powi(2);
                if rho2 >= 1.0 {
                    return;
                }
                let k = 1.0 - rho2;
                let d = self.strength;
                let gs = 4.0 * d * k * s / (a * a);
                let gr = 4.0 * d * k * r / (b * b);
                let g = self.to_part(gs, gr);
                e.grad[0] += g[0];
                e.grad[1] += g[1];
            }
            DefectKind::Stain => {
                let w = self.patch_weight(x, y, s, r) * self.strength;
                if w <= 0.0 {
                    return;
                }
                // A brownish residue: absorbs blue most; it also dulls the gloss.
                let tint = [0.85, 1.0, 1.25];
                for (m, t) in e.albedo_mul.iter_mut().zip(tint) {
                    *m *= (1.0 - w * t).max(0.0);
                }
                e.alpha_mul *= 1.0 + 1.2 * w;
            }
            DefectKind::Coating => {
                let w = self.patch_weight(x, y, s, r) * self.strength;
                if w <= 0.0 {
                    return;
                }
                // A dull, thin spot of the top layer; the diffuse is unchanged.
                e.f0_mul *= 1.0 - 0.6 * w;
                e.alpha_mul *= 1.0 + 2.5 * w;
            }
        }
    }

    /// Whether part point (x, y) is defect in the ground truth.
    pub fn covers(&self, x: f64, y: f64) -> bool {
        let Some((s, r)) = self.local(x, y) else {
            return false;
        };
        match self.kind {
            // A pixel whose footprint reaches the groove.
            DefectKind::Scratch => s.abs() <= self.half_len && r.abs() <= self.half_wid + 0.5,
            DefectKind::Dent => {
                let rho2 = (s / self.half_len).powi(2) + (r / self.half_wid).powi(2);
                rho2 < 1.0 && (1.0 - rho2).powi(2) >= DENT_TRUTH_FRACTION
            }
            DefectKind::Stain | DefectKind::Coating => {
                self.patch_weight(x, y, s, r) >= PATCH_TRUTH_WEIGHT
            }
        }
    }

    /// Whether a pixel centred at part point (x, y) holds detail finer than a
    /// pixel (a narrow groove, a tiny dent), so it must be supersampled.
    pub fn needs_supersampling(&self, x: f64, y: f64) -> bool {
        let Some((s, r)) = self.local(x, y) else {
            return false;
        };
        match self.kind {
            DefectKind::Scratch => s.abs() <= self.half_len + 1.5 && r.abs() <= self.half_wid + 1.5,
            DefectKind::Dent if self.half_len.min(self.half_wid) < 4.0 => {
                (s / (self.half_len + 1.5)).powi(2) + (r / (self.half_wid + 1.5)).powi(2) <= 1.0
            }
            _ => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    #[test]
    fn parses_full_specs() {
        let d: DefectSpec = "scratch:x=100,y=80,length=60,angle=30,width=1.5,depth=1"
            .parse()
            .unwrap();
        assert_eq!(d.kind, DefectKind::Scratch);
        assert_eq!(d.center(), Some([100.0, 80.0]));
        assert_eq!(
            (d.length_px, d.width_px, d.angle_deg),
            (60.0, 1.5, Some(30.0))
        );
        assert_eq!(d.strength, 1.0);

        let d: DefectSpec = "dent:x=60,y=60,radius=8,depth=1".parse().unwrap();
        assert_eq!(
            (d.kind, d.length_px, d.width_px, d.strength),
            (DefectKind::Dent, 16.0, 16.0, 1.0)
        );
        let d: DefectSpec = "stain:x=40,y=90,radius=10,strength=0.3".parse().unwrap();
        assert_eq!(
            (d.kind, d.length_px, d.strength),
            (DefectKind::Stain, 20.0, 0.3)
        );
        let d: DefectSpec = " coating : x=90 , y=40,radius=12,strength=1 "
            .parse()
            .unwrap();
        assert_eq!(
            (d.kind, d.center(), d.length_px),
            (DefectKind::Coating, Some([90.0, 40.0]), 24.0)
        );
    }

    #[test]
    fn bare_kind_takes_defaults_and_a_random_position() {
        let d: DefectSpec = "scratch".parse().unwrap();
        assert_eq!(d, DefectSpec::new(DefectKind::Scratch));
        assert_eq!(d.center(), None);
        let e: DefectSpec = "dent:".parse().unwrap();
        assert_eq!(e, DefectSpec::new(DefectKind::Dent));
        // One diameter keeps a round defect round.
        let f: DefectSpec = "stain:length=30".parse().unwrap();
        assert_eq!((f.length_px, f.width_px), (30.0, 30.0));
    }

    #[test]
    fn display_round_trips() {
        for s in [
            "scratch:x=100,y=80,length=60,angle=30,width=1.5,depth=1",
            "dent:x=60,y=60,radius=8,depth=1",
            "stain:y=9,length=20,width=10,angle=45,strength=0.25",
            "coating",
        ] {
            let d: DefectSpec = s.parse().unwrap();
            let again: DefectSpec = d.to_string().parse().unwrap();
            assert_eq!(d, again, "{s} -> {d}");
        }
    }

    #[test]
    fn bad_specs_name_the_fault() {
        let err = |s: &str| s.parse::<DefectSpec>().unwrap_err().to_string();
        let e = err("crack:x=1");
        assert!(e.contains("unknown kind `crack`"), "{e}");
        let e = err("scratch:x=1,radius=3");
        assert!(
            e.contains("unknown key `radius`") && e.contains("scratch"),
            "{e}"
        );
        let e = err("stain:depth=1");
        assert!(
            e.contains("unknown key `depth`") && e.contains("strength"),
            "{e}"
        );
        let e = err("dent:x=abc");
        assert!(e.contains("invalid value for `x` (abc)"), "{e}");
        let e = err("dent:radius=-2");
        assert!(e.contains("`radius` (-2)") && e.contains("> 0"), "{e}");
        let e = err("coating:strength=1.5");
        assert!(e.contains("`strength` (1.5)"), "{e}");
        let e = err("scratch:x=1,x=2");
        assert!(e.contains("`x` given twice"), "{e}");
        let e = err("scratch:length");
        assert!(e.contains("`length` is not key=value"), "{e}");
        let e = err("dent:radius=3,width=2");
        assert!(e.contains("`radius` and `width`"), "{e}");
        let e = err("scratch:angle=inf");
        assert!(e.contains("`angle` (inf)"), "{e}");
    }

    #[test]
    fn random_defects_fit_and_scale_with_severity() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
        for kind in DefectKind::ALL {
            let mild = random_defect(kind, Severity::Mild, [128, 128], &mut rng);
            let strong = random_defect(kind, Severity::Strong, [128, 128], &mut rng);
            assert!(
                mild.strength < strong.strength,
                "{kind}: {mild} vs {strong}"
            );
            for d in [&mild, &strong] {
                let [x, y] = d.center().unwrap();
                let (s, c) = d.angle_deg.unwrap().to_radians().sin_cos();
                let (hl, hw) = (0.5 * d.length_px, 0.5 * d.width_px);
                for (a, b) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
                    // Corners of the defect's box (y down on screen).
                    let px = x + a * hl * c - b * hw * s;
                    let py = y - a * hl * s - b * hw * c;
                    assert!(
                        (0.0..=127.0).contains(&px) && (0.0..=127.0).contains(&py),
                        "{d} leaves the ROI at ({px:.1}, {py:.1})"
                    );
                }
            }
        }
    }

    #[test]
    fn resolve_keeps_given_values_and_draws_the_rest() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let given: DefectSpec = "scratch:x=10,angle=20".parse().unwrap();
        let r = resolve(&given, [128, 128], &mut rng);
        assert_eq!((r.x_px, r.angle_deg), (Some(10.0), Some(20.0)));
        let y = r.y_px.unwrap();
        assert!((0.0..128.0).contains(&y), "y {y}");
        let dent = resolve(&DefectSpec::new(DefectKind::Dent), [128, 128], &mut rng);
        assert_eq!(dent.angle_deg, Some(0.0));
    }

    #[test]
    fn scratch_walls_slope_across_its_direction() {
        let d: DefectSpec = "scratch:x=0,y=0,length=20,width=2,angle=0,depth=0.5"
            .parse()
            .unwrap();
        let sh = Shape::new(&d, 0);
        // Above the centre line (y up = pixel y negative) the wall rises
        // upward: ∂h/∂y > 0 there.
        let mut e = Effect::NONE;
        sh.apply(0.0, -0.5, &mut e);
        assert!(e.grad[0].abs() < 1e-12 && e.grad[1] > 0.2, "{:?}", e.grad);
        let mut e = Effect::NONE;
        sh.apply(0.0, 0.5, &mut e);
        assert!(e.grad[1] < -0.2, "{:?}", e.grad);
        assert!(sh.covers(5.0, 1.4) && !sh.covers(5.0, 1.6) && !sh.covers(10.5, 0.0));
        assert!(sh.needs_supersampling(11.0, 2.0) && !sh.needs_supersampling(0.0, 3.0));
    }

    #[test]
    fn dent_truth_is_its_deep_part() {
        let mut d = DefectSpec::at(DefectKind::Dent, 0.0, 0.0);
        d.angle_deg = Some(0.0);
        // Radius 6: the truth ends where the bowl is 10 % deep, ρ = 0.83 · 6.
        let sh = Shape::new(&d, 0);
        assert!(sh.covers(0.0, 0.0) && sh.covers(4.8, 0.0) && !sh.covers(5.2, 0.0));
    }
}
