//! The verdict: pass or fail from explicit rules, each reported with its
//! limit and measured value so that a failed part says *which* rule failed.
//!
//! Rules, all from the profile's `[inspection]`:
//!
//! | rule                             | fails when |
//! |----------------------------------|------------|
//! | `max_defect_count`               | more defects than the limit |
//! | `max_defect_area_mm2`            | total defect area above the limit (mm²) |
//! | `max_count_per_class.<class>`    | more defects of that class than its limit (only classes given) |
//! | `max_invalid_fraction`           | more of the sample's values than this fraction were unusable data (NaN/∞, or a situation whose gain was implausible) |
//!
//! Before any rule, the evidence: when fewer than
//! `inspection.min_scored_fraction` of the part's pixels were scored in at
//! least one lighting situation (a model of dimmed or saturated parts, a
//! noise model that makes every pixel "dark", a sample outside the frame),
//! nothing was inspected and the verdict is [`Verdict::Invalid`]: exit 2,
//! never pass ([`Evidence`]).
//!
//! The part passes when every rule passes. The last rule is what keeps bad
//! data from passing silently: values that cannot be scored are never
//! counted as good, and when too many of them come from broken data (rather
//! than from the physics of the rig, like saturation, which the golden parts
//! share) the part fails for that reason, and the summary says so.

use super::defects::{Defect, DefectClass};
use crate::profile::InspectionSettings;
use serde::Serialize;

/// Pass, fail, or invalid (too little of the part was scored to say).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    Pass,
    Fail,
    /// No verdict: too little evidence ([`Evidence`]).
    Invalid,
}

impl Verdict {
    pub fn name(self) -> &'static str {
        match self {
            Verdict::Pass => "pass",
            Verdict::Fail => "fail",
            Verdict::Invalid => "invalid",
        }
    }

    /// The value of `summary.json` → `verdict` (contract: "pass" or
    /// "fail"): an invalid verdict is written as "fail", so that software
    /// reading only the contract never accepts the part; `verdict_status`
    /// says "invalid".
    pub fn contract_name(self) -> &'static str {
        match self {
            Verdict::Pass => "pass",
            Verdict::Fail | Verdict::Invalid => "fail",
        }
    }

    /// The command-line exit status of DESIGN.md: 0 pass, 1 fail, 2 (an
    /// error: no verdict) invalid.
    pub fn exit_code(self) -> u8 {
        match self {
            Verdict::Pass => 0,
            Verdict::Fail => 1,
            Verdict::Invalid => 2,
        }
    }
}

/// How much of the part was inspected, and whether that is enough for a
/// verdict (`inspection.min_scored_fraction`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Evidence {
    /// Pixels of the golden frame.
    pub pixels: u64,
    /// Pixels scored in at least one situation.
    pub scored_px: u64,
    /// `scored_px / pixels`.
    pub scored_fraction: f64,
    /// (pixel, situation) values scored, of those looked at.
    pub scored_value_fraction: f64,
    /// The rule's limit.
    pub min_scored_fraction: f64,
    /// Enough evidence for a verdict.
    pub valid: bool,
    /// Why not, naming the rule and the main reason the values were not
    /// scored; `None` when valid (then absent from `summary.json`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cause: Option<String>,
}

/// What kept (pixel, situation) values from being scored, for the cause of
/// an invalid verdict: (name, count) pairs.
pub fn evidence(
    pixels: u64,
    scored_px: u64,
    scored_values: u64,
    looked_at_values: u64,
    min_scored_fraction: f64,
    reasons: &[(&str, u64)],
) -> Evidence {
    let scored_fraction = if pixels == 0 {
        0.0
    } else {
        scored_px as f64 / pixels as f64
    };
    let scored_value_fraction = if looked_at_values == 0 {
        0.0
    } else {
        scored_values as f64 / looked_at_values as f64
    };
    let valid =
        scored_fraction >= min_scored_fraction && (pixels > 0 || min_scored_fraction == 0.0);
    let cause = (!valid).then(|| {
        let lost: u64 = reasons.iter().map(|r| r.1).sum();
        let main = reasons
            .iter()
            .filter(|r| r.1 > 0)
            .max_by_key(|r| r.1)
            .map(|(name, n)| {
                format!(
                    "; most unscored values were {name} ({:.1} % of those not scored)",
                    100.0 * *n as f64 / lost.max(1) as f64
                )
            })
            .unwrap_or_default();
        format!(
            "only {:.2} % of the part's pixels were scored in any lighting situation, below inspection.min_scored_fraction = {}{main}",
            100.0 * scored_fraction,
            min_scored_fraction
        )
    });
    Evidence {
        pixels,
        scored_px,
        scored_fraction,
        scored_value_fraction,
        min_scored_fraction,
        valid,
        cause,
    }
}

/// One rule, evaluated.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RuleOutcome {
    /// The profile key of the rule, e.g. `max_defect_count` or
    /// `max_count_per_class.scratch`.
    pub rule: String,
    pub limit: f64,
    pub value: f64,
    pub passed: bool,
}

/// Evaluate every rule; the verdict is fail if any rule fails.
pub fn evaluate(
    defects: &[Defect],
    settings: &InspectionSettings,
    invalid_fraction: f64,
) -> (Verdict, Vec<RuleOutcome>) {
    let mut rules = Vec::new();
    let mut rule = |rule: String, limit: f64, value: f64| {
        rules.push(RuleOutcome {
            rule,
            limit,
            value,
            passed: value <= limit,
        });
    };
    rule(
        "max_defect_count".into(),
        f64::from(settings.max_defect_count),
        defects.len() as f64,
    );
    // Summing from +0: an empty f64 sum is −0, which summary.json would print as -0.0.
    let area: f64 = defects.iter().map(|d| d.area_mm2).fold(0.0, |a, b| a + b);
    rule(
        "max_defect_area_mm2".into(),
        settings.max_defect_area_mm2,
        area,
    );
    for class in DefectClass::ALL {
        if let Some(limit) = settings.max_count_per_class.get(class.name()) {
            let n = defects.iter().filter(|d| d.class == class).count();
            rule(
                format!("max_count_per_class.{}", class.name()),
                f64::from(limit),
                n as f64,
            );
        }
    }
    rule(
        "max_invalid_fraction".into(),
        settings.max_invalid_fraction,
        invalid_fraction,
    );
    let verdict = if rules.iter().all(|r| r.passed) {
        Verdict::Pass
    } else {
        Verdict::Fail
    };
    (verdict, rules)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inspect::defects::ClassFeatures;
    use crate::profile::{ClassLimits, Profile};

    fn defect(class: DefectClass, area_mm2: f64) -> Defect {
        Defect {
            id: 1,
            x: 0,
            y: 0,
            width: 1,
            height: 1,
            area_px: 1,
            area_mm2,
            centroid_x: 0.0,
            centroid_y: 0.0,
            peak_score: 7.0,
            mean_score: 7.0,
            situation: 0,
            theta_deg: 0.0,
            phi_deg: 0.0,
            class,
            features: ClassFeatures {
                elongation: 1.0,
                orientation_deg: 0.0,
                cross_fraction: 0.5,
                specular_fraction: 0.0,
                grazing_fraction: 0.0,
                dipole_fraction: 0.0,
                active_fraction: 0.0,
                zenith_score: 0.0,
            },
            response: Vec::new(),
            pixels: Vec::new(),
        }
    }

    fn settings() -> InspectionSettings {
        Profile::builtin("quick").expect("quick").inspection
    }

    #[test]
    fn no_defects_pass_and_any_defect_fails_by_default() {
        let (v, rules) = evaluate(&[], &settings(), 0.0);
        assert_eq!(v, Verdict::Pass);
        assert!(rules.iter().all(|r| r.passed), "{rules:?}");
        let (v, rules) = evaluate(&[defect(DefectClass::Stain, 0.5)], &settings(), 0.0);
        assert_eq!(v, Verdict::Fail);
        let failed: Vec<&str> = rules
            .iter()
            .filter(|r| !r.passed)
            .map(|r| r.rule.as_str())
            .collect();
        assert_eq!(failed, ["max_defect_count", "max_defect_area_mm2"]);
    }

    #[test]
    fn too_little_evidence_is_no_verdict_and_names_the_cause() {
        let reasons = [
            ("dark", 900u64),
            ("saturated", 50),
            ("outside the sample", 50),
        ];
        let e = evidence(1000, 400, 400, 20_000, 0.5, &reasons);
        assert!(!e.valid);
        let cause = e.cause.unwrap();
        assert!(cause.contains("inspection.min_scored_fraction"), "{cause}");
        assert!(
            cause.contains("40.00 %") && cause.contains("dark (90.0 %"),
            "{cause}"
        );
        let e = evidence(1000, 500, 500, 20_000, 0.5, &reasons);
        assert!(e.valid && e.cause.is_none());
        // Nothing at all: invalid even with no reasons recorded.
        assert!(!evidence(0, 0, 0, 0, 0.5, &[]).valid);
        assert!(evidence(1000, 0, 0, 0, 0.0, &[]).valid);
        assert_eq!(Verdict::Invalid.exit_code(), 2);
        assert_eq!(Verdict::Invalid.contract_name(), "fail");
    }

    #[test]
    fn per_class_limits_and_invalid_data() {
        let mut s = settings();
        s.max_defect_count = 10;
        s.max_defect_area_mm2 = 100.0;
        s.max_count_per_class = ClassLimits {
            scratch: Some(0),
            stain: Some(2),
            ..ClassLimits::default()
        };
        let stains = [
            defect(DefectClass::Stain, 1.0),
            defect(DefectClass::Stain, 1.0),
        ];
        let (v, rules) = evaluate(&stains, &s, 0.0);
        assert_eq!(v, Verdict::Pass, "{rules:?}");
        assert_eq!(rules.len(), 5);
        let mixed = [
            defect(DefectClass::Stain, 1.0),
            defect(DefectClass::Scratch, 0.1),
        ];
        let (v, rules) = evaluate(&mixed, &s, 0.0);
        assert_eq!(v, Verdict::Fail);
        let failed: Vec<&str> = rules
            .iter()
            .filter(|r| !r.passed)
            .map(|r| r.rule.as_str())
            .collect();
        assert_eq!(failed, ["max_count_per_class.scratch"]);
        let (v, rules) = evaluate(&[], &s, 0.01);
        assert_eq!(v, Verdict::Fail);
        assert!(
            rules
                .iter()
                .any(|r| r.rule == "max_invalid_fraction" && !r.passed && r.value == 0.01)
        );
    }
}
