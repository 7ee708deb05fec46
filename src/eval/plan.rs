//! Which parts the benchmark scans, and with which seeds and defects.
//!
//! Why a plan computed up front: the benchmark must be reproducible from
//! one seed whatever runs in parallel and whichever subset of materials,
//! classes or severities is asked for. So every part's seed is a hash of
//! (benchmark seed, material name, role, class, severity, index), never a
//! position in a sequence: `--materials brushed-steel` scans exactly the
//! brushed-steel parts of the full run.
//!
//! Defects come from `rig::sim::random_defect` (size and magnitude drawn
//! inside the severity's band), placed wholly inside the part at least
//! [`defect_margin_px`] from its edge: the golden frame is the reference
//! part's ABTF frame and a sample lies shifted and turned within the
//! placement tolerance, so a point nearer the edge than the largest
//! placement displacement may fall outside one of the two frames, and no
//! method can see it there.

use crate::profile::Profile;
use crate::rig::sim::{DefectKind, DefectSpec, Severity, random_defect};
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

/// The three severities, mild first.
pub const SEVERITIES: [Severity; 3] = [Severity::Mild, Severity::Moderate, Severity::Strong];

/// The name of a severity in reports and on the command line.
pub fn severity_name(s: Severity) -> &'static str {
    match s {
        Severity::Mild => "mild",
        Severity::Moderate => "moderate",
        Severity::Strong => "strong",
    }
}

/// The severity called `name`.
pub fn severity_from_name(name: &str) -> Option<Severity> {
    SEVERITIES.into_iter().find(|s| severity_name(*s) == name)
}

/// What a part is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// One of the good parts the golden model is built from (index).
    Golden(usize),
    /// A good test part (index).
    Good(usize),
    /// A test part with one defect.
    Defective {
        kind: DefectKind,
        severity: Severity,
        index: usize,
    },
}

/// One part to scan.
#[derive(Debug, Clone, PartialEq)]
pub struct PartPlan {
    pub id: String,
    pub material: String,
    pub role: Role,
    /// The virtual rig's part seed (placement, drift, noise, defect outline).
    pub seed: u64,
    /// The defect, fully resolved (position, size, angle, magnitude).
    pub defect: Option<DefectSpec>,
}

impl PartPlan {
    pub fn kind(&self) -> Option<DefectKind> {
        match self.role {
            Role::Defective { kind, .. } => Some(kind),
            _ => None,
        }
    }

    pub fn severity(&self) -> Option<Severity> {
        match self.role {
            Role::Defective { severity, .. } => Some(severity),
            _ => None,
        }
    }
}

/// The parts of one material: golden parts first (the first is the
/// reference), then the test parts (defective in class, severity, index
/// order, then good).
#[derive(Debug, Clone, PartialEq)]
pub struct MaterialPlan {
    pub material: String,
    pub golden: Vec<PartPlan>,
    pub tests: Vec<PartPlan>,
}

/// SplitMix64 finalizer.
fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// FNV-1a of a string.
fn fnv(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// The seed of a part: a hash of the benchmark seed and what the part is.
pub fn part_seed(seed: u64, material: &str, role: &str, index: usize) -> u64 {
    let mut h = mix64(seed);
    for x in [fnv(material), fnv(role), index as u64] {
        h = mix64(h ^ x);
    }
    h
}

/// Distance (part pixels) defects keep from the part's edge: the largest
/// displacement a placement within the profile's tolerance causes (shift
/// plus the rotation's displacement at the corner), plus 2 px.
pub fn defect_margin_px(profile: &Profile) -> f64 {
    let (w, h) = (
        f64::from(profile.rig.roi.width),
        f64::from(profile.rig.roi.height),
    );
    let half_diag = 0.5 * w.hypot(h);
    let rot = profile.sim.placement_rotation_deg.to_radians().sin().abs();
    (profile.sim.placement_shift_px + half_diag * rot).ceil() + 2.0
}

/// A random defect of `kind` and `severity` drawn from `seed`, wholly
/// inside the `roi` = [width, height] part at least `margin` px from its
/// edge (if the part is too small for the margin, the margin shrinks).
pub fn defect_for(
    kind: DefectKind,
    severity: Severity,
    roi: [u32; 2],
    margin: f64,
    seed: u64,
) -> DefectSpec {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(mix64(seed ^ 0x6576_616c_6465_6600));
    let m = margin
        .min(0.25 * f64::from(roi[0].min(roi[1])))
        .max(0.0)
        .floor();
    let inner = [
        (f64::from(roi[0]) - 2.0 * m).max(1.0) as u32,
        (f64::from(roi[1]) - 2.0 * m).max(1.0) as u32,
    ];
    let mut d = random_defect(kind, severity, inner, &mut rng);
    d.x_px = d.x_px.map(|x| x + m);
    d.y_px = d.y_px.map(|y| y + m);
    d
}

/// How many parts of each role a material gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlanCounts {
    /// Defective parts per class and severity.
    pub per_cell: usize,
    /// Good test parts.
    pub good: usize,
    /// Good parts for the golden model.
    pub golden: usize,
}

/// The plan of one material.
pub fn plan_material(
    profile: &Profile,
    material: &str,
    seed: u64,
    classes: &[DefectKind],
    severities: &[Severity],
    counts: PlanCounts,
) -> MaterialPlan {
    let PlanCounts {
        per_cell,
        good,
        golden,
    } = counts;
    let roi = [profile.rig.roi.width, profile.rig.roi.height];
    let margin = defect_margin_px(profile);
    let golden = (0..golden)
        .map(|k| PartPlan {
            id: format!("{material}-golden-{k}"),
            material: material.to_string(),
            role: Role::Golden(k),
            seed: part_seed(seed, material, "golden", k),
            defect: None,
        })
        .collect();
    let mut tests = Vec::new();
    for &kind in classes {
        for &severity in severities {
            for k in 0..per_cell {
                let role = format!("{}-{}", kind.name(), severity_name(severity));
                let s = part_seed(seed, material, &role, k);
                tests.push(PartPlan {
                    id: format!("{material}-{role}-{k}"),
                    material: material.to_string(),
                    role: Role::Defective {
                        kind,
                        severity,
                        index: k,
                    },
                    seed: s,
                    defect: Some(defect_for(kind, severity, roi, margin, s)),
                });
            }
        }
    }
    for k in 0..good {
        tests.push(PartPlan {
            id: format!("{material}-good-{k}"),
            material: material.to_string(),
            role: Role::Good(k),
            seed: part_seed(seed, material, "good", k),
            defect: None,
        });
    }
    MaterialPlan {
        material: material.to_string(),
        golden,
        tests,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quick() -> Profile {
        Profile::builtin("quick").expect("quick profile")
    }

    #[test]
    fn seeds_depend_on_what_a_part_is_not_on_the_plan() {
        let p = quick();
        let n = PlanCounts {
            per_cell: 2,
            good: 3,
            golden: 2,
        };
        let all = plan_material(&p, "brushed-steel", 1, &DefectKind::ALL, &SEVERITIES, n);
        let one = plan_material(
            &p,
            "brushed-steel",
            1,
            &[DefectKind::Stain],
            &[Severity::Strong],
            n,
        );
        assert_eq!(all.tests.len(), 4 * 3 * 2 + 3);
        for part in &one.tests {
            let same = all.tests.iter().find(|q| q.id == part.id).expect("in both");
            assert_eq!(same, part, "{}", part.id);
        }
        let other = plan_material(&p, "brushed-steel", 2, &DefectKind::ALL, &SEVERITIES, n);
        assert_ne!(all.tests[0].seed, other.tests[0].seed);
        let mut seeds: Vec<u64> = all
            .tests
            .iter()
            .chain(&all.golden)
            .map(|q| q.seed)
            .collect();
        seeds.sort_unstable();
        seeds.dedup();
        assert_eq!(
            seeds.len(),
            all.tests.len() + all.golden.len(),
            "distinct seeds"
        );
    }

    #[test]
    fn defects_keep_the_margin() {
        let p = quick();
        let m = defect_margin_px(&p);
        // quick: 4 px shift + 90.5 px · sin 3° = 8.74 → 9, + 2.
        assert_eq!(m, 11.0);
        for kind in DefectKind::ALL {
            for sev in SEVERITIES {
                for s in 0..20 {
                    let d = defect_for(kind, sev, [128, 128], m, s);
                    let [x, y] = d.center().expect("resolved");
                    // The rotated box of length × width, as `random_defect`
                    // places it.
                    let (sa, ca) = d.angle_deg.unwrap_or(0.0).to_radians().sin_cos();
                    let (hl, hw) = (0.5 * d.length_px, 0.5 * d.width_px);
                    let ex = (hl * ca).abs() + (hw * sa).abs();
                    let ey = (hl * sa).abs() + (hw * ca).abs();
                    assert!(x - ex >= m && x + ex <= 127.0 - m, "{d}: x {x} extent {ex}");
                    assert!(y - ey >= m && y + ey <= 127.0 - m, "{d}: y {y} extent {ey}");
                }
            }
        }
    }
}
