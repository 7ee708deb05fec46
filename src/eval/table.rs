//! The benchmark's numbers: metrics rows pooled over parts, and the files
//! they are written to (`metrics.csv`, `parts.csv`, `summary.md`).
//!
//! Pooling (MVTec AD style, per method):
//!
//! - a row is a material ("all" pools every material), a class and a
//!   severity ("all" pools); its **defective parts** are the parts with a
//!   defect of that class and severity on that material, its **good parts**
//!   all good test parts of the material(s);
//! - **image AUROC**: the part's largest anomaly score, defective parts
//!   positive, good parts negative;
//! - **pixel AUROC** and **PRO**: the anomaly score of every golden-frame
//!   pixel of the row's defective and good parts; truth pixels are
//!   positive, every other pixel (of defective and good parts alike)
//!   negative; PRO's regions are the connected truth regions;
//! - **recall**: defective parts whose defect was found, over all the row's
//!   defective parts; **reject rate**: defective parts not passed;
//!   **false defects** per defective or good part; **false-reject rate**:
//!   good parts not passed;
//! - a part `compare` could not register has no anomaly map: it is left out
//!   of the AUROCs, PRO and false-defect counts, counts as not found and as
//!   rejected (it is not passed), and is counted in `errors`.

use super::metrics::{auroc, auroc_sorted, pro_sorted, sorted};
use super::plan::severity_name;
use super::{EvalConfig, EvalError, EvalReport, Method, PartPixels, PartRecord};
use crate::inspect::Verdict;
use crate::rig::sim::{DefectKind, Severity};
use rayon::prelude::*;
use std::fmt::Write as _;
use std::path::Path;

/// PRO is integrated up to this false-positive rate (MVTec AD: 30 %).
pub const PRO_MAX_FPR: f64 = 0.3;

/// One method's metrics over one pool of parts.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricsRow {
    pub method: Method,
    /// A material or "all".
    pub material: String,
    /// A defect class or "all".
    pub class: String,
    /// A severity or "all".
    pub severity: String,
    /// Defective parts in the pool (errors included).
    pub defective_parts: usize,
    /// Good parts in the pool (errors included).
    pub good_parts: usize,
    /// Parts of the pool `compare` could not inspect.
    pub errors: usize,
    pub image_auroc: Option<f64>,
    pub pixel_auroc: Option<f64>,
    /// PRO integrated to [`PRO_MAX_FPR`], divided by it.
    pub pro: Option<f64>,
    /// Defective parts whose defect was found.
    pub found: usize,
    pub recall: Option<f64>,
    /// Defective parts not passed (failed or error) / defective parts.
    pub reject_rate: Option<f64>,
    pub false_defects_per_defective_part: Option<f64>,
    pub false_defects_per_good_part: Option<f64>,
    /// Good parts not passed (failed or error) / good parts.
    pub false_reject_rate: Option<f64>,
    pub truth_regions: usize,
    pub positive_px: usize,
    pub negative_px: usize,
}

/// A pool's selectors; `None` = all.
#[derive(Debug, Clone, Copy)]
struct Pool<'a> {
    method: Method,
    material: Option<&'a str>,
    class: Option<DefectKind>,
    severity: Option<Severity>,
}

/// (method index, material, class, severity) of a cell of defective parts.
type CellKey = (usize, String, DefectKind, Severity);

/// Sorted negative pixel scores, per method: per (material, class,
/// severity) cell of defective parts, and per (method index, material) of
/// good parts.
struct Negatives {
    cells: Vec<(CellKey, Vec<f32>)>,
    good: Vec<((usize, String), Vec<f32>)>,
}

fn negatives(records: &[PartRecord], pixels: &[PartPixels], cfg: &EvalConfig) -> Negatives {
    let mut keys_cells = Vec::new();
    let mut keys_good = Vec::new();
    for m in Method::ALL {
        for mat in &cfg.materials {
            keys_good.push((m.index(), mat.clone()));
            for &k in &cfg.classes {
                for &s in &cfg.severities {
                    keys_cells.push((m.index(), mat.clone(), k, s));
                }
            }
        }
    }
    let cells = keys_cells
        .into_par_iter()
        .map(|key| {
            let (mi, ref mat, k, s) = key;
            let mut v = Vec::new();
            for (r, px) in records.iter().zip(pixels) {
                if r.error.is_none()
                    && r.material == *mat
                    && r.kind == Some(k)
                    && r.severity == Some(s)
                {
                    let truth = px.truth.as_raw();
                    v.extend(
                        px.anomaly[mi]
                            .iter()
                            .zip(truth)
                            .filter(|(_, t)| **t == 0)
                            .map(|(a, _)| *a),
                    );
                }
            }
            let v = sorted(&v);
            (key, v)
        })
        .collect();
    let good = keys_good
        .into_par_iter()
        .map(|key| {
            let (mi, ref mat) = key;
            let mut v = Vec::new();
            for (r, px) in records.iter().zip(pixels) {
                if r.error.is_none() && r.material == *mat && r.kind.is_none() {
                    v.extend_from_slice(&px.anomaly[mi]);
                }
            }
            let v = sorted(&v);
            (key, v)
        })
        .collect();
    Negatives { cells, good }
}

/// Every metrics row: methods × (all + each material) × (all + each class)
/// × (all + each severity).
pub(crate) fn compute_rows(
    cfg: &EvalConfig,
    records: &[PartRecord],
    pixels: &[PartPixels],
) -> Vec<MetricsRow> {
    let neg = negatives(records, pixels, cfg);
    let mut pools = Vec::new();
    let mats: Vec<Option<&str>> = std::iter::once(None)
        .chain(cfg.materials.iter().map(|m| Some(m.as_str())))
        .collect();
    let classes: Vec<Option<DefectKind>> = std::iter::once(None)
        .chain(cfg.classes.iter().copied().map(Some))
        .collect();
    let sevs: Vec<Option<Severity>> = std::iter::once(None)
        .chain(cfg.severities.iter().copied().map(Some))
        .collect();
    for m in Method::ALL {
        for &material in &mats {
            for &class in &classes {
                for &severity in &sevs {
                    pools.push(Pool {
                        method: m,
                        material,
                        class,
                        severity,
                    });
                }
            }
        }
    }
    pools
        .par_iter()
        .map(|p| row(p, records, pixels, &neg))
        .collect()
}

fn ratio(a: usize, b: usize) -> Option<f64> {
    (b > 0).then(|| a as f64 / b as f64)
}

fn row(p: &Pool<'_>, records: &[PartRecord], pixels: &[PartPixels], neg: &Negatives) -> MetricsRow {
    let mi = p.method.index();
    let in_material = |r: &PartRecord| p.material.is_none_or(|m| r.material == m);
    let defective: Vec<usize> = (0..records.len())
        .filter(|&i| {
            let r = &records[i];
            in_material(r)
                && r.kind.is_some()
                && p.class.is_none_or(|c| r.kind == Some(c))
                && p.severity.is_none_or(|s| r.severity == Some(s))
        })
        .collect();
    let good: Vec<usize> = (0..records.len())
        .filter(|&i| in_material(&records[i]) && records[i].kind.is_none())
        .collect();
    let ok = |i: &&usize| records[**i].error.is_none();
    let d_ok: Vec<usize> = defective.iter().filter(ok).copied().collect();
    let g_ok: Vec<usize> = good.iter().filter(ok).copied().collect();
    let rec = |i: usize| &records[i].methods[mi];

    let image_auroc = auroc(
        &d_ok.iter().map(|&i| rec(i).image_score).collect::<Vec<_>>(),
        &g_ok.iter().map(|&i| rec(i).image_score).collect::<Vec<_>>(),
    );
    // Pixels: positives and regions from the defective parts; negatives
    // from the precomputed cells and good runs of the pool.
    let mut pos = Vec::new();
    let mut regions: Vec<Vec<f32>> = Vec::new();
    for &i in &d_ok {
        let a = &pixels[i].anomaly[mi];
        for reg in &pixels[i].regions {
            let s: Vec<f32> = reg.iter().map(|&q| a[q as usize]).collect();
            pos.extend_from_slice(&s);
            regions.push(s);
        }
    }
    let pos = sorted(&pos);
    let mut runs: Vec<&[f32]> = Vec::new();
    for ((m, mat, k, s), v) in &neg.cells {
        if *m == mi
            && p.material.is_none_or(|x| x == mat)
            && p.class.is_none_or(|c| c == *k)
            && p.severity.is_none_or(|x| x == *s)
        {
            runs.push(v);
        }
    }
    for ((m, mat), v) in &neg.good {
        if *m == mi && p.material.is_none_or(|x| x == mat) {
            runs.push(v);
        }
    }
    let negative_px = runs.iter().map(|r| r.len()).sum();
    let pixel_auroc = auroc_sorted(&pos, &runs);
    let region_refs: Vec<&[f32]> = regions.iter().map(|r| r.as_slice()).collect();
    let pro = pro_sorted(&region_refs, &runs, PRO_MAX_FPR);

    let found = d_ok.iter().filter(|&&i| rec(i).found).count();
    let not_passed = |ids: &[usize]| {
        ids.iter()
            .filter(|&&i| records[i].error.is_some() || rec(i).verdict == Verdict::Fail)
            .count()
    };
    let false_on = |ids: &[usize]| ids.iter().map(|&i| rec(i).false_detections).sum::<usize>();
    MetricsRow {
        method: p.method,
        material: p.material.unwrap_or("all").to_string(),
        class: p.class.map_or("all", |c| c.name()).to_string(),
        severity: p.severity.map_or("all", severity_name).to_string(),
        defective_parts: defective.len(),
        good_parts: good.len(),
        errors: (defective.len() - d_ok.len()) + (good.len() - g_ok.len()),
        image_auroc,
        pixel_auroc,
        pro,
        found,
        recall: ratio(found, defective.len()),
        reject_rate: ratio(not_passed(&defective), defective.len()),
        false_defects_per_defective_part: ratio(false_on(&d_ok), d_ok.len()),
        false_defects_per_good_part: ratio(false_on(&g_ok), g_ok.len()),
        false_reject_rate: ratio(not_passed(&good), good.len()),
        truth_regions: regions.len(),
        positive_px: pos.len(),
        negative_px,
    }
}

/// Header of `metrics.csv`.
pub const METRICS_HEADER: [&str; 20] = [
    "method",
    "material",
    "class",
    "severity",
    "defective_parts",
    "good_parts",
    "errors",
    "image_auroc",
    "pixel_auroc",
    "pro_30",
    "found",
    "recall",
    "reject_rate",
    "false_defects_per_defective_part",
    "false_defects_per_good_part",
    "false_reject_rate",
    "truth_regions",
    "positive_px",
    "negative_px",
    "pro_max_fpr",
];

fn opt(x: Option<f64>) -> String {
    x.map_or(String::new(), |v| format!("{v:.6}"))
}

fn csv_err(path: &Path) -> impl Fn(csv::Error) -> EvalError + '_ {
    move |e| EvalError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// One `metrics.csv` row, in [`METRICS_HEADER`] order.
pub(crate) fn metrics_record(r: &MetricsRow) -> Vec<String> {
    vec![
        r.method.name().to_string(),
        r.material.clone(),
        r.class.clone(),
        r.severity.clone(),
        r.defective_parts.to_string(),
        r.good_parts.to_string(),
        r.errors.to_string(),
        opt(r.image_auroc),
        opt(r.pixel_auroc),
        opt(r.pro),
        r.found.to_string(),
        opt(r.recall),
        opt(r.reject_rate),
        opt(r.false_defects_per_defective_part),
        opt(r.false_defects_per_good_part),
        opt(r.false_reject_rate),
        r.truth_regions.to_string(),
        r.positive_px.to_string(),
        r.negative_px.to_string(),
        PRO_MAX_FPR.to_string(),
    ]
}

/// Write `metrics.csv`, `parts.csv` and `summary.md` into the report's folder.
pub(crate) fn write_outputs(report: &EvalReport) -> Result<(), EvalError> {
    let dir = &report.out_dir;
    let path = dir.join("metrics.csv");
    let err = csv_err(&path);
    let mut w = csv::Writer::from_path(&path).map_err(&err)?;
    w.write_record(METRICS_HEADER).map_err(&err)?;
    for r in &report.metrics {
        w.write_record(metrics_record(r)).map_err(&err)?;
    }
    w.flush().map_err(|e| EvalError::Io {
        path: path.clone(),
        source: e,
    })?;

    let path = dir.join("parts.csv");
    let err = csv_err(&path);
    let mut w = csv::Writer::from_path(&path).map_err(&err)?;
    w.write_record(parts_header()).map_err(&err)?;
    for r in &report.parts {
        let mut row = vec![
            r.id.clone(),
            r.material.clone(),
            super::class_label(r.kind).to_string(),
            super::severity_label(r.severity).to_string(),
            r.seed.to_string(),
            r.defect.clone().unwrap_or_default(),
            r.truth_px.to_string(),
            format!("{:.4}", r.true_transform.dx_px),
            format!("{:.4}", r.true_transform.dy_px),
            format!("{:.4}", r.true_transform.rotation_deg),
            r.registered_transform
                .map_or(String::new(), |t| format!("{:.4}", t.dx_px)),
            r.registered_transform
                .map_or(String::new(), |t| format!("{:.4}", t.dy_px)),
            r.registered_transform
                .map_or(String::new(), |t| format!("{:.4}", t.rotation_deg)),
            r.registration_error_px
                .map_or(String::new(), |e| format!("{e:.4}")),
            r.error.clone().unwrap_or_default(),
            format!("{:.3}", r.seconds),
        ];
        for k in 0..Method::ALL.len() {
            match r.methods.get(k) {
                Some(m) => row.extend([
                    format!("{:.4}", m.image_score),
                    m.verdict.name().to_string(),
                    m.detections.to_string(),
                    if r.kind.is_some() {
                        m.found.to_string()
                    } else {
                        String::new()
                    },
                    format!("{:.4}", m.best_overlap),
                    m.false_detections.to_string(),
                ]),
                None => row.extend(["", "error", "", "", "", ""].map(String::from)),
            }
        }
        w.write_record(&row).map_err(&err)?;
    }
    w.flush().map_err(|e| EvalError::Io {
        path: path.clone(),
        source: e,
    })?;

    let path = dir.join("summary.md");
    std::fs::write(&path, &report.summary).map_err(|source| EvalError::Io { path, source })
}

/// Header of `parts.csv`: the part, then per method score, verdict,
/// detections, found, best overlap and false detections.
pub fn parts_header() -> Vec<String> {
    let mut h: Vec<String> = [
        "id",
        "material",
        "class",
        "severity",
        "seed",
        "defect",
        "truth_px",
        "true_dx_px",
        "true_dy_px",
        "true_rotation_deg",
        "registered_dx_px",
        "registered_dy_px",
        "registered_rotation_deg",
        "registration_error_px",
        "error",
        "seconds",
    ]
    .map(String::from)
    .to_vec();
    for m in Method::ALL {
        for f in [
            "score",
            "verdict",
            "detections",
            "found",
            "overlap",
            "false_detections",
        ] {
            h.push(format!("{}_{f}", m.name().replace('-', "_")));
        }
    }
    h
}

fn f3(x: Option<f64>) -> String {
    x.map_or("–".into(), |v| format!("{v:.3}"))
}

fn f2(x: Option<f64>) -> String {
    x.map_or("–".into(), |v| format!("{v:.2}"))
}

/// Recall over several severities of one class (material "all" or one),
/// from the part records: (found, total).
fn recall_over(
    parts: &[PartRecord],
    method: Method,
    material: Option<&str>,
    class: Option<DefectKind>,
    severities: &[Severity],
) -> (usize, usize) {
    let sel: Vec<&PartRecord> = parts
        .iter()
        .filter(|r| {
            material.is_none_or(|m| r.material == m)
                && r.kind.is_some()
                && class.is_none_or(|c| r.kind == Some(c))
                && r.severity.is_some_and(|s| severities.contains(&s))
        })
        .collect();
    let found = sel
        .iter()
        .filter(|r| r.methods.get(method.index()).is_some_and(|m| m.found))
        .count();
    (found, sel.len())
}

fn delta(a: Option<f64>, b: Option<f64>) -> String {
    match (a, b) {
        (Some(a), Some(b)) => format!("{:+.3}", a - b),
        _ => "–".into(),
    }
}

/// `summary.md`: the configuration, the accuracy table (all materials),
/// the wins of multi-light over each baseline, the targets and a table per
/// material.
pub(crate) fn summary_markdown(cfg: &EvalConfig, rep: &EvalReport) -> String {
    let mut s = String::new();
    let p = &cfg.profile;
    let defective = rep.parts.iter().filter(|r| r.kind.is_some()).count();
    let good = rep.parts.len() - defective;
    let errors: Vec<&PartRecord> = rep.parts.iter().filter(|r| r.error.is_some()).collect();
    let _ = writeln!(s, "# Accuracy benchmark (`abtf-inspect eval`)\n");
    let _ = writeln!(
        s,
        "Virtual rig, profile `{}` ({} situations, {}×{} px ABTF) with the material replaced by each of {}; seed {}. Per material a golden model of {} good parts, {} defective part(s) per class and severity ({} defective parts in all) and {} good test parts ({} in all). Nuisances of the profile: placement ±{} px and ±{}°, LED drift {} %, sensor noise {}. Baseline (a) `top-light`: the situation θ {}°, φ {}°; baseline (b) `mean-image`: the mean over all {} situations. Run time {:.0} s (golden models {:.0} s; summed over parts: scan {:.0} s, compare {:.0} s, baselines {:.0} s; metrics {:.1} s) on {} threads.\n",
        p.name,
        rep.situations,
        p.rig.roi.width,
        p.rig.roi.height,
        cfg.materials.join(", "),
        cfg.seed,
        cfg.golden_parts,
        cfg.parts_per_cell,
        defective,
        cfg.good_parts,
        good,
        p.sim.placement_shift_px,
        p.sim.placement_rotation_deg,
        p.sim.led_drift * 100.0,
        if p.sim.noise { "on" } else { "off" },
        rep.top_light_deg[0],
        rep.top_light_deg[1],
        rep.situations,
        rep.timings.total_s,
        rep.timings.golden_s,
        rep.timings.scan_s,
        rep.timings.compare_s,
        rep.timings.baselines_s,
        rep.timings.metrics_s,
        rayon::current_num_threads(),
    );
    if let Some(v) = cfg.min_ncc {
        let _ = writeln!(
            s,
            "**Diagnostic run:** registrations accepted down to a normalized correlation of {v} (the inspection's `min_ncc` is 0.5).\n"
        );
    }
    let _ = writeln!(
        s,
        "Image AUROC: largest anomaly score per part, defective parts of the class vs all good parts. Pixel AUROC and PRO (integrated to {:.0} % FPR, divided by {PRO_MAX_FPR}) over all pixels of those parts. Recall: a detection covers the defect (≥ 30 % of its pixels within 1 px of the truth). Truth mapped into the golden frame by the true placement. Details: `docs/eval.md`.\n",
        PRO_MAX_FPR * 100.0
    );

    let sev_cols: Vec<&str> = cfg.severities.iter().map(|&x| severity_name(x)).collect();
    let _ = writeln!(s, "## All materials\n");
    let mut head = String::from("| class | method | image AUROC | pixel AUROC | PRO@30% |");
    let mut rule = String::from("|---|---|---|---|---|");
    for c in &sev_cols {
        let _ = write!(head, " recall {c} |");
        rule.push_str("---|");
    }
    head.push_str(" false defects / defective part |");
    rule.push_str("---|");
    let _ = writeln!(s, "{head}\n{rule}");
    let classes: Vec<Option<DefectKind>> = cfg
        .classes
        .iter()
        .copied()
        .map(Some)
        .chain(std::iter::once(None))
        .collect();
    for &c in &classes {
        let cname = c.map_or("all", |k| k.name());
        for m in Method::ALL {
            let Some(r) = rep.row(m, "all", cname, "all") else {
                continue;
            };
            let label = if m == Method::MultiLight { cname } else { "" };
            let _ = write!(
                s,
                "| {label} | {} | {} | {} | {} |",
                m.name(),
                f3(r.image_auroc),
                f3(r.pixel_auroc),
                f3(r.pro)
            );
            for sev in &sev_cols {
                let v = rep.row(m, "all", cname, sev);
                let _ = write!(
                    s,
                    " {} |",
                    v.map_or("–".into(), |v| format!(
                        "{} ({}/{})",
                        f2(v.recall),
                        v.found,
                        v.defective_parts
                    ))
                );
            }
            let _ = writeln!(s, " {} |", f2(r.false_defects_per_defective_part));
        }
    }
    let _ = writeln!(
        s,
        "\n| good parts | false defects / good part | false-reject rate |\n|---|---|---|"
    );
    for m in Method::ALL {
        if let Some(r) = rep.row(m, "all", "all", "all") {
            let rejected = r
                .false_reject_rate
                .map_or(0, |x| (x * r.good_parts as f64).round() as usize);
            let _ = writeln!(
                s,
                "| {} | {} | {} ({rejected}/{}) |",
                m.name(),
                f2(r.false_defects_per_good_part),
                f3(r.false_reject_rate),
                r.good_parts
            );
        }
    }

    let modstrong: Vec<Severity> = cfg
        .severities
        .iter()
        .copied()
        .filter(|x| *x != Severity::Mild)
        .collect();
    let _ = writeln!(
        s,
        "\n## Where multi-light wins (all materials; multi-light minus baseline)\n"
    );
    let _ = writeln!(
        s,
        "| class | baseline | Δ image AUROC | Δ pixel AUROC | Δ PRO@30% | Δ recall (moderate+strong) | Δ recall (mild) |\n|---|---|---|---|---|---|---|"
    );
    for &c in &classes {
        let cname = c.map_or("all", |k| k.name());
        let ours = rep.row(Method::MultiLight, "all", cname, "all");
        for b in [Method::TopLight, Method::MeanImage] {
            let base = rep.row(b, "all", cname, "all");
            let rec = |m: Method, sevs: &[Severity]| {
                let (f, n) = recall_over(&rep.parts, m, None, c, sevs);
                ratio(f, n)
            };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} |",
                if b == Method::TopLight { cname } else { "" },
                b.name(),
                delta(
                    ours.and_then(|r| r.image_auroc),
                    base.and_then(|r| r.image_auroc)
                ),
                delta(
                    ours.and_then(|r| r.pixel_auroc),
                    base.and_then(|r| r.pixel_auroc)
                ),
                delta(ours.and_then(|r| r.pro), base.and_then(|r| r.pro)),
                delta(rec(Method::MultiLight, &modstrong), rec(b, &modstrong)),
                delta(
                    rec(Method::MultiLight, &[Severity::Mild]),
                    rec(b, &[Severity::Mild])
                ),
            );
        }
    }

    let _ = writeln!(s, "\n## Targets (multi-light)\n");
    let mut pix = Vec::new();
    let mut rec = Vec::new();
    for &k in &cfg.classes {
        if let Some(r) = rep.row(Method::MultiLight, "all", k.name(), "all") {
            let ok = r.pixel_auroc.is_some_and(|v| v >= 0.99);
            pix.push(format!(
                "{} {} {}",
                k.name(),
                f3(r.pixel_auroc),
                if ok { "met" } else { "**missed**" }
            ));
        }
        let (f, n) = recall_over(&rep.parts, Method::MultiLight, None, Some(k), &modstrong);
        if n > 0 {
            let v = f as f64 / n as f64;
            rec.push(format!(
                "{} {:.2} ({f}/{n}) {}",
                k.name(),
                v,
                if v >= 0.95 { "met" } else { "**missed**" }
            ));
        }
    }
    let _ = writeln!(s, "- pixel AUROC ≥ 0.99: {}", pix.join("; "));
    let _ = writeln!(
        s,
        "- recall ≥ 0.95 at moderate and strong severity: {}",
        if rec.is_empty() {
            "no moderate or strong parts in this run".to_string()
        } else {
            rec.join("; ")
        }
    );
    if let Some(r) = rep.row(Method::MultiLight, "all", "all", "all") {
        let rejected = r
            .false_reject_rate
            .map_or(0, |x| (x * r.good_parts as f64).round() as usize);
        let _ = writeln!(
            s,
            "- no false rejects among the good parts: {rejected} of {} rejected, {}",
            r.good_parts,
            if rejected == 0 { "met" } else { "**missed**" }
        );
    }
    if !errors.is_empty() {
        let _ = writeln!(
            s,
            "\n{} part(s) could not be inspected (counted as rejected and not found for every method): {}",
            errors.len(),
            errors
                .iter()
                .map(|r| format!("{} ({})", r.id, r.error.as_deref().unwrap_or("")))
                .collect::<Vec<_>>()
                .join("; ")
        );
    }

    let _ = writeln!(
        s,
        "\n## Per material (multi-light / top-light / mean-image)\n"
    );
    let _ = writeln!(
        s,
        "| material | class | image AUROC | pixel AUROC | PRO@30% | recall moderate+strong | recall mild | false defects / good part | false rejects |\n|---|---|---|---|---|---|---|---|---|"
    );
    for mat in &cfg.materials {
        for &c in &classes {
            let cname = c.map_or("all", |k| k.name());
            let three = |f: &dyn Fn(&MetricsRow) -> Option<f64>| {
                Method::ALL
                    .iter()
                    .map(|&m| f3(rep.row(m, mat, cname, "all").and_then(f)))
                    .collect::<Vec<_>>()
                    .join(" / ")
            };
            let recall3 = |sevs: &[Severity]| {
                Method::ALL
                    .iter()
                    .map(|&m| {
                        let (f, n) = recall_over(&rep.parts, m, Some(mat), c, sevs);
                        f2(ratio(f, n))
                    })
                    .collect::<Vec<_>>()
                    .join(" / ")
            };
            let good_cols = if c.is_none() {
                (
                    three(&|r| r.false_defects_per_good_part),
                    three(&|r| r.false_reject_rate),
                )
            } else {
                (String::new(), String::new())
            };
            let _ = writeln!(
                s,
                "| {} | {cname} | {} | {} | {} | {} | {} | {} | {} |",
                if c == cfg.classes.first().copied() {
                    mat.as_str()
                } else {
                    ""
                },
                three(&|r| r.image_auroc),
                three(&|r| r.pixel_auroc),
                three(&|r| r.pro),
                recall3(&modstrong),
                recall3(&[Severity::Mild]),
                good_cols.0,
                good_cols.1,
            );
        }
    }
    s
}
