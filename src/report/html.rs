//! The report page (`index.html`) and the files beside it.
//!
//! The page is assembled from strings here rather than with a template
//! engine: the set of sections is fixed, and building it in code keeps one
//! rule easy to check, that every string from a file, a profile or an
//! operator passes through [`esc`] on its way into the markup. Numbers are
//! formatted by the report itself. Styles and scripts are embedded from
//! `style.css` and `viewer.js` (no network: a line PC opens the page from
//! disk).

use super::inputs::CompareFolder;
use super::svg::{self, GridCell, Scale, fmt_num};
use super::viewer::ViewerData;
use super::views::{self, Views};
use super::{ReportError, ReportOptions, ReportTimings, io_err, write_atomic};
use crate::abtf::AbtfReader;
use crate::golden::GoldenModel;
use crate::profile::Resample;
use serde_json::Value;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

/// The page's style sheet.
pub const STYLE_CSS: &str = include_str!("style.css");
/// The relighting viewer (WebGL2).
pub const VIEWER_JS: &str = include_str!("viewer.js");

/// Escape text for HTML element content and quoted attribute values.
pub fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            // Control characters other than tab and newlines are dropped:
            // they have no business in a report and some break parsers.
            c if c.is_control() && c != '\t' && c != '\n' && c != '\r' => {}
            c => out.push(c),
        }
    }
    out
}

/// A number as exact as it needs to be for traceability (up to 6 decimals,
/// trailing zeros dropped).
pub fn fmt_exact(v: f64) -> String {
    if !v.is_finite() {
        return "–".into();
    }
    if v == v.trunc() && v.abs() < 1e15 {
        return format!("{v:.0}");
    }
    let s = format!("{v:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.').to_string();
    if s == "-0" { "0".into() } else { s }
}

/// Any JSON value as short escaped text.
fn json_text(v: &Value) -> String {
    match v {
        Value::Null => "–".into(),
        Value::Bool(b) => if *b { "yes" } else { "no" }.into(),
        Value::Number(n) => n.as_f64().map(fmt_exact).unwrap_or_default(),
        Value::String(s) => esc(s),
        Value::Array(a) => {
            let parts: Vec<String> = a.iter().map(json_text).collect();
            if parts.len() > 12 {
                format!("{} values", parts.len())
            } else {
                parts.join(", ")
            }
        }
        Value::Object(o) => o
            .iter()
            .map(|(k, v)| format!("{}: {}", esc(k), json_text(v)))
            .collect::<Vec<_>>()
            .join("; "),
    }
}

fn row(out: &mut String, key: &str, value_html: &str) {
    let _ = write!(out, "<tr><th>{}</th><td>{value_html}</td></tr>", esc(key));
}

fn resample_of(folder: &CompareFolder) -> Resample {
    match folder.summary_str("/resample") {
        "nearest" => Resample::Nearest,
        "bicubic" => Resample::Bicubic,
        _ => Resample::Bilinear,
    }
}

fn angle(theta: f64, phi: f64) -> String {
    format!("θ {}° φ {}°", fmt_num(theta), fmt_num(phi))
}

/// Write every file of the report into `dir` (a fresh folder); returns the
/// warnings (parts of the report left out, and why).
pub fn build_report(
    folder: &CompareFolder,
    dir: &Path,
    batch_link: Option<&str>,
    opts: &ReportOptions,
    now: chrono::DateTime<chrono::Utc>,
    timings: &mut ReportTimings,
) -> Result<Vec<String>, ReportError> {
    let t_write = Instant::now();
    let mut warnings = folder.warnings.clone();

    // The compare folder's files, as they are (line software reads them).
    for name in ["defects.csv", "situations.csv", "summary.json"] {
        let from = folder.dir.join(name);
        let bytes = std::fs::read(&from).map_err(|e| io_err(&from, e))?;
        write_atomic(&dir.join(name), &bytes)?;
    }
    let resp_dir = dir.join("defects");
    std::fs::create_dir_all(&resp_dir).map_err(|e| io_err(&resp_dir, e))?;
    for (id, _) in &folder.responses {
        let from = folder.dir.join("defects").join(format!("{id}.csv"));
        let bytes = std::fs::read(&from).map_err(|e| io_err(&from, e))?;
        write_atomic(&resp_dir.join(format!("{id}.csv")), &bytes)?;
    }

    // The inputs of the viewer and the relit views.
    let opened = match (&folder.golden_dir, &folder.sample_path) {
        (Some(g), Some(s)) => match (GoldenModel::open(g), AbtfReader::open(s)) {
            (Ok(g), Ok(s)) => Some((g, s)),
            (Err(e), _) => {
                warnings.push(format!("cannot open golden model {}: {e}", g.display()));
                None
            }
            (_, Err(e)) => {
                warnings.push(format!("cannot open sample {}: {e}", s.display()));
                None
            }
        },
        _ => None,
    };
    // The viewer's data and the relit views are independent: build them at
    // once (the renderer has serial stretches the viewer's workers fill).
    let t_parallel = Instant::now();
    let lights = views::overview_lights(folder, opts.overview_lights);
    let (viewer, views) = std::thread::scope(|scope| {
        let viewer_job = scope.spawn(|| {
            let t = Instant::now();
            let r = build_viewer(folder, opened.as_ref(), dir, opts);
            (r, t.elapsed().as_secs_f64())
        });
        let t = Instant::now();
        let mut relit_warning = None;
        let mut relit = match (&opened, &folder.golden_dir, &folder.sample_path) {
            (Some(_), Some(g), Some(s)) => match super::relit::Relit::new(folder, g, s) {
                Ok(r) => Some(r),
                Err(e) => {
                    relit_warning = Some(format!("no rendered views: {e}"));
                    None
                }
            },
            _ => None,
        };
        let views = views::write_views(
            folder,
            dir,
            opts.thumbnail_px,
            relit.as_mut().map(|r| r as &mut dyn views::RelitSource),
            &lights,
        );
        let views_s = t.elapsed().as_secs_f64();
        let (viewer, viewer_s) = match viewer_job.join() {
            Ok(v) => v,
            Err(_) => (
                Err(ReportError::Data {
                    path: dir.join("viewer-data.js"),
                    message: "the viewer's worker panicked".into(),
                }),
                0.0,
            ),
        };
        timings.viewer_s = viewer_s;
        timings.views_s = views_s;
        (viewer.map(|v| (v, relit_warning)), views)
    });
    let (viewer, relit_warning) = viewer?;
    let viewer = match viewer {
        Ok(v) => Some(v),
        Err(w) => {
            if let Some(w) = w {
                warnings.push(w);
            }
            None
        }
    };
    warnings.extend(relit_warning);
    let views = views?;
    warnings.extend(views.warnings.iter().cloned());
    write_atomic(&dir.join("viewer.js"), VIEWER_JS.as_bytes())?;
    let parallel_s = t_parallel.elapsed().as_secs_f64();

    let page = page(folder, &views, viewer.as_ref(), batch_link, &warnings, now);
    write_atomic(&dir.join("index.html"), page.as_bytes())?;

    let manifest = serde_json::json!({
        "format": "abtf-inspect-report",
        "version": 1,
        "created_utc": now.to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        "part_id": folder.part_id,
        "verdict": folder.verdict,
        "defect_count": folder.defect_count,
        "compare": folder.dir.display().to_string(),
        "viewer": viewer.as_ref().map(|v| serde_json::json!({
            "width": v.width, "height": v.height, "situations": v.situations,
            "bytes": v.golden.len() + v.sample.len() + v.mask.len(),
        })),
        "warnings": warnings,
        "timings_s": {
            "read_s": timings.read_s,
            "viewer_s": timings.viewer_s,
            "views_s": timings.views_s,
            "write_s": t_write.elapsed().as_secs_f64() - parallel_s,
        },
    });
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| ReportError::Json {
        path: dir.join("report.json"),
        message: e.to_string(),
    })?;
    write_atomic(&dir.join("report.json"), format!("{text}\n").as_bytes())?;
    timings.write_s = t_write.elapsed().as_secs_f64() - parallel_s;
    Ok(warnings)
}

/// The viewer's data, written to `viewer-data.js`: `Ok(Ok(data))`, or
/// `Ok(Err(note))` when the report goes without a viewer (and why, `None`
/// when the inputs were missing, already noted); `Err` when writing failed.
fn build_viewer(
    folder: &CompareFolder,
    opened: Option<&(GoldenModel, AbtfReader)>,
    dir: &Path,
    opts: &ReportOptions,
) -> Result<Result<ViewerData, Option<String>>, ReportError> {
    let Some((g, s)) = opened else {
        return Ok(Err(None));
    };
    let mut v = match ViewerData::build(
        g,
        s,
        &folder.golden_from_sample,
        &folder.gains,
        resample_of(folder),
        &opts.viewer,
    ) {
        Ok(v) => v,
        Err(e) => return Ok(Err(Some(format!("no relighting viewer: {e}")))),
    };
    v.sample_phi_offset_deg = -folder
        .summary_f64("/azimuth_compensation_deg")
        .filter(|x| x.is_finite())
        .unwrap_or(0.0);
    write_atomic(&dir.join("viewer-data.js"), v.to_script().as_bytes())?;
    Ok(Ok(v))
}

fn img(src: &str, alt: &str, class: &str) -> String {
    format!(
        "<img src=\"{}\" alt=\"{}\" class=\"{}\" loading=\"lazy\">",
        esc(src),
        esc(alt),
        esc(class)
    )
}

/// The whole page.
pub fn page(
    folder: &CompareFolder,
    views: &Views,
    viewer: Option<&ViewerData>,
    batch_link: Option<&str>,
    warnings: &[String],
    now: chrono::DateTime<chrono::Utc>,
) -> String {
    let s = &folder.summary;
    let part = if folder.part_id.is_empty() {
        "(no part id)".to_string()
    } else {
        folder.part_id.clone()
    };
    let pass = folder.verdict == "pass";
    let invalid = folder.verdict == "invalid";
    let mut o = String::with_capacity(64 * 1024);
    let _ = write!(
        o,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src 'self' data:; style-src 'unsafe-inline'; script-src 'self' 'unsafe-inline'\">\
<title>{} — {} — abtf-inspect report</title><style>{}</style>\
<script>window.__reportErrors=[];\
window.addEventListener('error',function(e){{var t=e.target;window.__reportErrors.push(t&&t!==window&&(t.src||t.href)?'failed to load '+(t.src||t.href):'error: '+(e.message||String(e)));}},true);\
window.addEventListener('load',function(){{setTimeout(function(){{var el=document.getElementById('report-errors');if(el){{el.textContent=JSON.stringify(window.__reportErrors);}}}},300);}});\
window.addEventListener('unhandledrejection',function(e){{window.__reportErrors.push('unhandled rejection: '+String(e.reason));}});\
(function(){{var ce=console.error;console.error=function(){{window.__reportErrors.push('console.error: '+Array.prototype.join.call(arguments,' '));return ce.apply(console,arguments);}};}})();\
</script></head><body>",
        esc(&part),
        esc(&folder.verdict.to_uppercase()),
        STYLE_CSS
    );

    // Verdict banner.
    let failed: Vec<String> = s
        .get("rules")
        .and_then(Value::as_array)
        .map(|rules| {
            rules
                .iter()
                .filter(|r| r.get("passed").and_then(Value::as_bool) == Some(false))
                .map(|r| {
                    rule_in_words(
                        r.get("rule").and_then(Value::as_str).unwrap_or("?"),
                        r.get("value").and_then(Value::as_f64).unwrap_or(f64::NAN),
                        r.get("limit").and_then(Value::as_f64).unwrap_or(f64::NAN),
                    )
                })
                .collect()
        })
        .unwrap_or_default();
    let _ = write!(
        o,
        "<header class=\"banner {}\" id=\"verdict\"><div class=\"verdict\">{}</div><div><div class=\"part\">Part <b>{}</b></div><div>{} defect{}{}</div></div></header>",
        if pass { "pass" } else { "fail" },
        if pass {
            "PASS"
        } else if invalid {
            "INVALID"
        } else {
            "FAIL"
        },
        esc(&part),
        folder.defect_count,
        if folder.defect_count == 1 { "" } else { "s" },
        if invalid {
            format!(
                " — no verdict: {}",
                esc(folder.summary_str("/invalid_cause"))
            )
        } else if failed.is_empty() {
            String::new()
        } else {
            format!(" — {}", failed.join("; "))
        }
    );
    o.push_str("<nav><a href=\"#defects\">Defects</a> <a href=\"#viewer\">Relighting</a> <a href=\"#overview\">Views</a> <a href=\"#inspection\">Inspection</a> <a href=\"#rules\">Verdict rules</a> <a href=\"#scores\">Scores</a> <a href=\"#files\">Files</a>");
    if let Some(link) = batch_link {
        let _ = write!(
            o,
            " <a href=\"{}\">All reports</a>",
            esc(&super::index::href(link))
        );
    }
    o.push_str("</nav><main>");

    if !warnings.is_empty() {
        o.push_str("<section class=\"warnings\"><h2>Notes</h2><ul>");
        for w in warnings {
            let _ = write!(o, "<li>{}</li>", esc(w));
        }
        o.push_str("</ul></section>");
    }

    // First screen: the defects (table beside the part overview), then
    // the viewer and views; the facts and rules below, folded.
    defects_section(&mut o, folder, views, viewer.is_some());
    viewer_section(&mut o, folder, viewer);
    overview_section(&mut o, views);

    // Inspection facts.
    o.push_str(
        "<section id=\"inspection\"><details><summary><h2>Inspection</h2> <span class=\"muted\">part, profile, golden model and version, registration</span></summary><div class=\"cols\"><table class=\"kv\">",
    );
    row(&mut o, "part id", &esc(&part));
    row(
        &mut o,
        "scanned (UTC)",
        &esc(folder.summary_str("/sample/created_utc")),
    );
    row(
        &mut o,
        "compared (UTC)",
        &esc(folder.summary_str("/created_utc")),
    );
    row(
        &mut o,
        "report (UTC)",
        &esc(&now.to_rfc3339_opts(chrono::SecondsFormat::Secs, true)),
    );
    let profile_source = folder.summary_str("/profile/source");
    row(
        &mut o,
        "profile",
        &format!(
            "{}{}",
            esc(folder.summary_str("/profile/name")),
            if profile_source.is_empty() {
                String::new()
            } else {
                format!(" <span class=\"muted\">({})</span>", esc(profile_source))
            }
        ),
    );
    row(&mut o, "rig", &esc(folder.summary_str("/sample/rig")));
    row(&mut o, "sample", &esc(folder.summary_str("/sample/path")));
    row(
        &mut o,
        "sample type",
        &esc(folder.summary_str("/sample/sample_type")),
    );
    row(
        &mut o,
        "golden model",
        &esc(folder.summary_str("/golden/path")),
    );
    row(
        &mut o,
        "golden version",
        &format!(
            "{} <span class=\"muted\">({} audit log entries; the model's content hash)</span>",
            esc(folder.summary_str("/golden/version")),
            s.pointer("/golden/audit_entries")
                .map(json_text)
                .unwrap_or_else(|| "0".into())
        ),
    );
    row(
        &mut o,
        "golden parts",
        &format!(
            "{} ({})",
            s.pointer("/golden/part_count")
                .map(json_text)
                .unwrap_or_default(),
            s.pointer("/golden/part_ids")
                .map(json_text)
                .unwrap_or_default()
        ),
    );
    row(
        &mut o,
        "golden frame",
        &format!(
            "{} × {} px, {} channel(s), {} situations, {} mm/px",
            s.pointer("/golden/width")
                .map(json_text)
                .unwrap_or_default(),
            s.pointer("/golden/height")
                .map(json_text)
                .unwrap_or_default(),
            s.pointer("/golden/channels")
                .map(json_text)
                .unwrap_or_default(),
            s.pointer("/golden/situations")
                .map(json_text)
                .unwrap_or_default(),
            s.pointer("/golden/mm_per_px")
                .map(json_text)
                .unwrap_or_default()
        ),
    );
    o.push_str("</table><table class=\"kv\" id=\"registration\"><caption>Registration (golden_from_sample)</caption>");
    for (k, label) in [
        ("dx_px", "dx (px)"),
        ("dy_px", "dy (px)"),
        ("rotation_deg", "rotation (°)"),
        ("residual", "residual"),
        ("ncc", "NCC"),
        ("overlap_fraction", "overlap"),
        ("conditioning", "conditioning"),
        ("iterations", "iterations"),
    ] {
        row(
            &mut o,
            label,
            &s.pointer(&format!("/registration/{k}"))
                .map(json_text)
                .unwrap_or_else(|| "–".into()),
        );
    }
    if let Some(az) = s.get("azimuth_compensation") {
        row(
            &mut o,
            "azimuth compensation",
            &format!(
                "{} ({}°)",
                az.get("applied").map(json_text).unwrap_or_default(),
                az.get("shift_deg").map(json_text).unwrap_or_default()
            ),
        );
        if let Some(note) = az
            .get("note")
            .and_then(Value::as_str)
            .filter(|n| !n.is_empty())
        {
            row(&mut o, "note", &esc(note));
        }
    }
    o.push_str("</table></div></details></section>");

    // Verdict rules and thresholds.
    o.push_str("<section id=\"rules\"><details><summary><h2>Verdict rules</h2> <span class=\"muted\">every rule with its limit, the thresholds, the classification</span></summary><p>The part passes when every rule passes. Values come from this inspection, limits from the profile.</p><table class=\"grid\"><thead><tr><th>rule</th><th>in words</th><th>limit</th><th>value</th><th>outcome</th></tr></thead><tbody>");
    if let Some(rules) = s.get("rules").and_then(Value::as_array) {
        for r in rules {
            let passed = r.get("passed").and_then(Value::as_bool).unwrap_or(false);
            let _ = write!(
                o,
                "<tr class=\"{}\"><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                if passed { "ok" } else { "failed" },
                esc(r.get("rule").and_then(Value::as_str).unwrap_or("?")),
                rule_in_words(
                    r.get("rule").and_then(Value::as_str).unwrap_or("?"),
                    r.get("value").and_then(Value::as_f64).unwrap_or(f64::NAN),
                    r.get("limit").and_then(Value::as_f64).unwrap_or(f64::NAN),
                ),
                r.get("limit").map(json_text).unwrap_or_default(),
                r.get("value").map(json_text).unwrap_or_default(),
                if passed { "pass" } else { "FAIL" }
            );
        }
    }
    o.push_str(
        "</tbody></table><details open><summary>Thresholds used</summary><table class=\"kv\">",
    );
    if let Some(t) = s.get("thresholds").and_then(Value::as_object) {
        for (k, v) in t {
            row(&mut o, k, &json_text(v));
        }
    }
    o.push_str(
        "</table></details><details><summary>Classification rules</summary><table class=\"kv\">",
    );
    if let Some(t) = s.get("classification").and_then(Value::as_object) {
        for (k, v) in t {
            row(&mut o, k, &json_text(v));
        }
    }
    o.push_str("</table></details></details></section>");

    // Scores.
    o.push_str("<section id=\"scores\"><h2>Scores</h2><div class=\"cols\">");
    o.push_str(&svg::score_histogram(
        &folder.anomaly.data,
        &[
            ("low", folder.threshold_low),
            ("high", folder.threshold_high),
        ],
        "Anomaly score per pixel",
    ));
    let cells: Vec<GridCell> = folder
        .situations
        .iter()
        .map(|r| GridCell {
            theta_deg: r.theta_deg,
            phi_deg: r.phi_deg,
            value: r.max_score,
            tooltip: format!(
                "{}: max |z| {}, mean |z| {}, {} defect px",
                angle(r.theta_deg, r.phi_deg),
                fmt_num(r.max_score),
                fmt_num(r.mean_score),
                r.defect_px
            ),
        })
        .collect();
    let smax = folder
        .situations
        .iter()
        .map(|r| r.max_score)
        .fold(0.0, f64::max);
    o.push_str(&svg::heat_grid(
        &cells,
        Scale::Sequential { max: smax },
        None,
        "Largest |z| per lighting situation",
    ));
    o.push_str("</div></section>");

    // Files.
    o.push_str("<section id=\"files\"><h2>Files</h2><ul>");
    for (f, what) in [
        ("defects.csv", "defects (contract columns)"),
        ("situations.csv", "per lighting situation"),
        ("summary.json", "the comparison's summary"),
        ("report.json", "what this report holds"),
    ] {
        let _ = write!(o, "<li><a href=\"{f}\">{f}</a> — {what}</li>");
    }
    for (id, _) in &folder.responses {
        let _ = write!(
            o,
            "<li><a href=\"defects/{id}.csv\">defects/{id}.csv</a> — angular response of defect {id}</li>"
        );
    }
    o.push_str("</ul></section></main>");
    let _ = write!(
        o,
        "<footer>abtf-inspect {} · report written {}</footer>",
        env!("CARGO_PKG_VERSION"),
        esc(&now.to_rfc3339_opts(chrono::SecondsFormat::Secs, true))
    );
    if viewer.is_some() {
        o.push_str("<script src=\"viewer-data.js\"></script>");
    }
    o.push_str("<pre id=\"report-errors\" hidden></pre><pre id=\"layout\" hidden></pre><script src=\"viewer.js\"></script></body></html>\n");
    o
}

/// A verdict rule as a sentence (escaped HTML): what was found against
/// what is allowed.
fn rule_in_words(rule: &str, value: f64, limit: f64) -> String {
    let n = |v: f64| fmt_num(v);
    let count = |v: f64| format!("{}", v.round() as i64);
    let plural = if value.round() == 1.0 { "" } else { "s" };
    // "none allowed" for a zero limit, else "at most LIMIT allowed".
    let allowed = |shown: String| {
        if limit <= 0.0 {
            "none".to_string()
        } else {
            format!("at most {shown}")
        }
    };
    let text = match rule {
        "max_defect_count" => format!(
            "{} defect{plural} found, {} allowed",
            count(value),
            allowed(count(limit))
        ),
        "max_defect_area_mm2" => format!(
            "defect area {} mm² in all, {} allowed",
            n(value),
            allowed(format!("{} mm²", n(limit)))
        ),
        "max_invalid_fraction" => format!(
            "{} % of the part could not be inspected, at most {} % allowed",
            n(100.0 * value),
            n(100.0 * limit)
        ),
        r => match r.strip_prefix("max_count_per_class.") {
            Some(class) => format!(
                "{} {class} defect{plural}, at most {} allowed",
                count(value),
                count(limit)
            ),
            None => format!("{r}: {} against the limit {}", n(value), n(limit)),
        },
    };
    esc(&text)
}

fn defects_section(o: &mut String, folder: &CompareFolder, views: &Views, has_viewer: bool) {
    let _ = write!(
        o,
        "<section id=\"defects\"><h2>Defects ({})</h2><div class=\"cols first\">",
        folder.defects.len()
    );
    // The whole part beside the table: outlines and numbers.
    if let Some(a) = &views.anomaly {
        let _ = write!(
            o,
            "<figure class=\"anomaly\">{}<figcaption>The whole part: anomaly score, golden frame (0 → {}); cyan: defect outlines and numbers</figcaption></figure>",
            img(
                a,
                "anomaly score map with the defects outlined and numbered",
                "view"
            ),
            fmt_num(views::anomaly_color_max(folder))
        );
    }
    o.push_str("<div class=\"defect-list\">");
    if folder.defects.is_empty() {
        o.push_str("<p>No defects found.</p>");
    } else {
        let mm = folder
            .summary
            .pointer("/golden/mm_per_px")
            .and_then(Value::as_f64)
            .unwrap_or(0.0);
        let high = folder.threshold_high;
        o.push_str("<table class=\"grid defects\"><thead><tr><th>#</th><th>class</th><th>position x, y (mm)</th><th>size (mm)</th><th>area (mm²)</th><th title=\"peak anomaly score over the threshold that seeds a defect\">score × threshold</th><th>shows best at light θ, φ</th><th>golden</th><th>sample</th><th>score</th></tr></thead><tbody>");
        for d in &folder.defects {
            let t = views.thumbs_of(d.id);
            let cell = |p: Option<&String>, alt: &str| match p {
                Some(p) => img(p, alt, "thumb"),
                None => "<span class=\"muted\">–</span>".into(),
            };
            let light = angle(d.theta_deg, d.phi_deg);
            let light_html = if has_viewer {
                format!(
                    "<button class=\"light\" data-theta=\"{}\" data-phi=\"{}\" title=\"show in the relighting viewer\">{}</button>",
                    fmt_exact(d.theta_deg),
                    fmt_exact(d.phi_deg),
                    esc(&light)
                )
            } else {
                esc(&light)
            };
            let _ = write!(
                o,
                "<tr id=\"defect-{id}\"><td><a href=\"#detail-{id}\">{id}</a></td><td class=\"class\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{light_html}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                esc(&d.class),
                if mm > 0.0 {
                    format!("{:.1}, {:.1}", d.centroid_x * mm, d.centroid_y * mm)
                } else {
                    format!("{}, {} px", fmt_num(d.centroid_x), fmt_num(d.centroid_y))
                },
                if mm > 0.0 {
                    format!(
                        "{:.1} × {:.1}",
                        f64::from(d.width) * mm,
                        f64::from(d.height) * mm
                    )
                } else {
                    format!("{} × {} px", d.width, d.height)
                },
                fmt_exact(d.area_mm2),
                if high > 0.0 {
                    format!(
                        "<b>{:.1}×</b> <span class=\"muted\">(z {} / {})</span>",
                        d.peak_score / high,
                        fmt_num(d.peak_score),
                        fmt_num(high)
                    )
                } else {
                    format!("z {}", fmt_num(d.peak_score))
                },
                cell(
                    t.and_then(|t| t.golden.as_ref()),
                    &format!("golden, defect {}", d.id)
                ),
                cell(
                    t.and_then(|t| t.sample.as_ref()),
                    &format!("sample, defect {}", d.id)
                ),
                cell(
                    t.map(|t| &t.heat),
                    &format!("anomaly score, defect {}", d.id)
                ),
                id = d.id,
            );
        }
        o.push_str("</tbody></table>");
        let vmax = views::anomaly_color_max(folder);
        let _ = write!(
            o,
            "<p class=\"muted\">Position: centroid, size: bounding box, in the golden frame. Score × threshold: the peak anomaly score over `threshold_high` ({}). Thumbnails: golden and sample (sample warped into the golden frame) under the defect's most revealing light, and the anomaly score (0 → {}, cyan: defect outline), same crop.</p>",
            fmt_num(folder.threshold_high),
            fmt_num(vmax)
        );
    }
    o.push_str("</div></div>");
    // Per defect: features and angular response.
    let features: Vec<Value> = folder
        .summary
        .get("defects")
        .and_then(Value::as_array)
        .cloned()
        .unwrap_or_default();
    for d in &folder.defects {
        let _ = write!(
            o,
            "<article class=\"defect\" id=\"detail-{}\"><h3>Defect {} — {} — {} mm², peak {}</h3><div class=\"cols\">",
            d.id,
            d.id,
            esc(&d.class),
            fmt_exact(d.area_mm2),
            fmt_num(d.peak_score)
        );
        match folder.response(d.id) {
            Some(rows) => {
                let cells: Vec<GridCell> = rows
                    .iter()
                    .map(|r| GridCell {
                        theta_deg: r.theta_deg,
                        phi_deg: r.phi_deg,
                        value: r.mean_z,
                        tooltip: format!(
                            "{}: mean z {}, mean |z| {}, dipole {}, {} of {} px above low",
                            angle(r.theta_deg, r.phi_deg),
                            fmt_num(r.mean_z),
                            fmt_num(r.mean_abs_z),
                            fmt_num(r.dipole_z),
                            r.over_low_px,
                            r.scored_px
                        ),
                    })
                    .collect();
                let zmax = rows.iter().map(|r| r.mean_z.abs()).fold(0.0, f64::max);
                o.push_str(&svg::heat_grid(
                    &cells,
                    Scale::Diverging { max: zmax },
                    Some((d.theta_deg, d.phi_deg)),
                    &format!(
                        "Defect {}: mean z per light (red brighter, blue darker than golden)",
                        d.id
                    ),
                ));
            }
            None => o.push_str("<p class=\"muted\">No angular response file.</p>"),
        }
        o.push_str("<table class=\"kv\"><caption>Shape and response</caption>");
        row(
            o,
            "bounding box (px)",
            &format!("{}, {} — {} × {}", d.x, d.y, d.width, d.height),
        );
        row(o, "area (px)", &d.area_px.to_string());
        row(
            o,
            "most revealing light",
            &esc(&angle(d.theta_deg, d.phi_deg)),
        );
        if let Some(f) = features
            .iter()
            .find(|f| f.get("id").and_then(Value::as_u64) == Some(u64::from(d.id)))
            .and_then(|f| f.get("features"))
            .and_then(Value::as_object)
        {
            for (k, v) in f {
                row(o, k, &json_text(v));
            }
        }
        o.push_str("</table></div></article>");
    }
    o.push_str("</section>");
}

fn overview_section(o: &mut String, views: &Views) {
    o.push_str("<section id=\"overview\"><h2>Views</h2>");
    if views.overview.is_empty() {
        o.push_str("<p class=\"muted\">No rendered views (see the notes above).</p>");
    } else {
        o.push_str("<table class=\"views\"><thead><tr><th>light</th><th>golden</th><th>sample</th><th>difference</th></tr></thead><tbody>");
        for v in &views.overview {
            let light = angle(v.theta_deg, v.phi_deg);
            let _ = write!(
                o,
                "<tr><th>{}<br><span class=\"muted\">{}</span></th><td>{}</td><td>{}</td><td>{}</td></tr>",
                esc(&light),
                esc(&v.why),
                img(&v.golden, &format!("golden, {light}"), "view"),
                img(&v.sample, &format!("sample, {light}"), "view"),
                img(&v.difference, &format!("difference, {light}"), "view")
            );
        }
        let _ = write!(
            o,
            "</tbody></table><p class=\"muted\">Difference: sample (warped into the golden frame, divided by its gain) minus golden over the golden parts' spread under the same light, in z, at ±threshold_high in every row (where the model has no spread: exposed linear, scaled to its 99th percentile); red brighter, blue darker. Golden and sample of a row share one automatic exposure. Rendered by: {}.</p>",
            esc(views.renderer.as_deref().unwrap_or("?"))
        );
    }
    o.push_str("</section>");
}

fn viewer_section(o: &mut String, folder: &CompareFolder, viewer: Option<&ViewerData>) {
    o.push_str("<section id=\"viewer\"><h2>Relighting</h2>");
    let Some(v) = viewer else {
        o.push_str("<p class=\"muted\">The relighting viewer is not available for this report (see the notes above).</p><pre id=\"selftest\" hidden></pre></section>");
        return;
    };
    let _ = write!(
        o,
        "<p>Drag on the dome (or use the sliders) to move the light. Golden, sample and their difference are relit from {} lighting situations downsampled to {} × {} px, with the renderer's interpolation.</p>\
<div class=\"viewer\"><div class=\"panels\"><div class=\"labels\"><span>golden</span><span>sample</span><span>difference</span></div>\
<canvas id=\"gl\" width=\"{}\" height=\"{}\" style=\"width: {}px\"></canvas></div>\
<div class=\"controls\"><canvas id=\"dome\" width=\"220\" height=\"220\" title=\"light direction: centre = zenith, rim = horizon, right = φ 0°, up = φ 90°\"></canvas>\
<label>θ <input type=\"range\" id=\"theta\" min=\"0\" max=\"90\" step=\"0.05\" value=\"30\"> <output id=\"theta-out\"></output>°</label>\
<label>φ <input type=\"range\" id=\"phi\" min=\"0\" max=\"360\" step=\"0.1\" value=\"0\"> <output id=\"phi-out\"></output>°</label>\
<label>exposure <input type=\"range\" id=\"ev\" min=\"-4\" max=\"4\" step=\"0.25\" value=\"0\"> <output id=\"ev-out\"></output> EV</label>\
<label>difference range <input type=\"range\" id=\"drange\" min=\"0.01\" max=\"1\" step=\"0.01\" value=\"0.25\"> <output id=\"drange-out\"></output></label>\
<div class=\"jump\">",
        v.situations,
        v.width,
        v.height,
        3 * v.width + 2 * VIEWER_GAP_PX,
        v.height,
        (3 * v.width + 2 * VIEWER_GAP_PX) * (256 / v.width.max(v.height).max(1)).max(1)
    );
    for d in &folder.defects {
        let _ = write!(
            o,
            "<button class=\"light\" data-theta=\"{}\" data-phi=\"{}\">defect {} light</button>",
            fmt_exact(d.theta_deg),
            fmt_exact(d.phi_deg),
            d.id
        );
    }
    o.push_str(
        "</div><pre id=\"weights\" class=\"muted\"></pre></div></div>\
<p id=\"viewer-status\" class=\"muted\">Loading the viewer…</p>\
<noscript><p>The relighting viewer needs JavaScript.</p></noscript>\
<pre id=\"selftest\" hidden></pre></section>",
    );
}

/// Pixels between the viewer's three panels (mirrored in `viewer.js`).
pub const VIEWER_GAP_PX: u32 = 4;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn esc_neutralizes_markup() {
        assert_eq!(
            esc("<script>alert(1)</script>"),
            "&lt;script&gt;alert(1)&lt;/script&gt;"
        );
        assert_eq!(esc("a&b\"c'd"), "a&amp;b&quot;c&#39;d");
        assert_eq!(esc("x\u{0}y\u{1b}z"), "xyz");
        assert_eq!(esc("θ φ ü"), "θ φ ü");
    }

    #[test]
    fn exact_numbers() {
        assert_eq!(fmt_exact(2.0), "2");
        assert_eq!(fmt_exact(0.001), "0.001");
        assert_eq!(fmt_exact(2.2200000000000006), "2.22");
        assert_eq!(fmt_exact(-0.0000001), "0");
        assert_eq!(fmt_exact(f64::INFINITY), "–");
    }

    #[test]
    fn json_text_escapes_strings_and_keys() {
        let v = serde_json::json!({"<k>": "<v>", "n": 1.5, "b": true});
        let t = json_text(&v);
        assert!(
            t.contains("&lt;k&gt;: &lt;v&gt;") && !t.contains('<'),
            "{t}"
        );
    }
}
