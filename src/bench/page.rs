//! The bench page (`index.html`) and its Markdown summary.
//!
//! Self-contained HTML: inline CSS and SVG, no script, a Content Security
//! Policy that forbids loading anything. Every text that comes from a
//! setting, a path or a measurement goes through
//! [`crate::report::html::esc`].

use super::BenchConfig;
use super::numpy::NumpyOutcome;
use super::plot::scatter;
use super::table::{KnobTable, display_cell};
use crate::report::html::esc;
use std::fmt::Write as _;

/// The speed target of the peer baseline (issue 8): ours at least this many
/// times faster than NumPy.
pub const NUMPY_TARGET: f64 = 10.0;

const CSS: &str = "body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1200px;color:#222;padding:0 1em}\
h1{font-size:1.6em}h2{font-size:1.25em;margin-top:2em;border-bottom:1px solid #ccc}\
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}td,th{border:1px solid #ccc;padding:.25em .5em;text-align:right}\
td:first-child,th:first-child{text-align:left}th{background:#f0f0f0}tr.front td:first-child{font-weight:bold}\
.note{background:#fff6d6;border-left:4px solid #e0b000;padding:.4em .8em;margin:.5em 0}\
.bad{background:#fde2e1;border-left:4px solid #c0392b;padding:.4em .8em;margin:.5em 0}\
.good{background:#e3f6e5;border-left:4px solid #2e8b3a;padding:.4em .8em;margin:.5em 0}\
.plots{display:flex;flex-wrap:wrap;gap:1em}.wrap{overflow-x:auto}p.desc{max-width:60em}code{background:#f4f4f4;padding:0 .2em}";

/// The 1-minute load average (`/proc/loadavg`), where there is one: the
/// machine is shared, and timings are only comparable at a similar load.
pub fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

fn load_note() -> String {
    match load_average() {
        Some(l) => format!("load average {l:.2} at the end"),
        None => "load average unknown".into(),
    }
}

fn build_kind() -> &'static str {
    if cfg!(debug_assertions) {
        "debug build (timings are not representative; run the release build)"
    } else {
        "release build"
    }
}

/// The whole page.
pub fn page(
    cfg: &BenchConfig,
    tables: &[KnobTable],
    numpy: Option<&NumpyOutcome>,
    total_s: f64,
    now: chrono::DateTime<chrono::Utc>,
) -> String {
    let mut o = String::with_capacity(64 * 1024);
    let _ = write!(
        o,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; style-src 'unsafe-inline'\">\
<title>abtf-inspect bench — {}</title><style>{CSS}</style></head><body>",
        esc(&now.format("%Y-%m-%d %H:%M:%S UTC").to_string())
    );
    let _ = write!(
        o,
        "<h1>abtf-inspect bench: run time against error</h1><p>{} plan, profile <code>{}</code>, materials {}, seed {}, {} golden candidates, {} test parts per material; {} rayon threads; {}; {:.1} s in all ({}); written {}.</p>",
        if cfg.quick { "Quick" } else { "Full" },
        esc(&cfg.profile.name),
        esc(&cfg.materials.join(", ")),
        cfg.seed,
        cfg.counts.golden,
        cfg.counts.classes.len() * cfg.counts.severities.len() * cfg.counts.per_cell
            + cfg.counts.good,
        rayon::current_num_threads(),
        esc(build_kind()),
        total_s,
        esc(&load_note()),
        esc(&now.format("%Y-%m-%d %H:%M:%S UTC").to_string())
    );
    o.push_str("<p class=\"desc\">Every plot is lower-is-better on both axes. Filled points joined by the dashed staircase are the Pareto front: no other setting is at most as slow and at most as wrong. Each table is also in a CSV file beside this page, with one <code>pareto_*</code> column per plot.</p>");
    if let Some(n) = numpy {
        numpy_box(&mut o, n);
    }
    o.push_str("<ul>");
    for t in tables {
        let _ = write!(
            o,
            "<li><a href=\"#{}\">{}</a></li>",
            esc(&t.name),
            esc(&t.title)
        );
    }
    o.push_str("</ul>");
    for t in tables {
        section(&mut o, t);
    }
    o.push_str("</body></html>\n");
    o
}

fn numpy_box(o: &mut String, n: &NumpyOutcome) {
    match (n.ratio(), &n.skipped) {
        (Some(r), _) => {
            let met = r >= NUMPY_TARGET;
            let agreed = n.agreement.as_ref().is_some_and(|a| a.passed);
            let _ = write!(
                o,
                "<div class=\"{}\"><b>Peer baseline:</b> NumPy {} s against our scoring stage {} s on the same {} data: ours is <b>{:.1}× faster</b> ({:.1}× on one thread; target ≥ {NUMPY_TARGET}×: {}). The whole compare takes {} s. Results {}.</div>",
                if met && agreed { "good" } else { "bad" },
                esc(&short(n.numpy_compute_s.unwrap_or(f64::NAN))),
                esc(&short(n.ours_stage_s)),
                esc(&n.profile),
                r,
                n.ratio_1t().unwrap_or(f64::NAN),
                if met { "met" } else { "missed" },
                esc(&short(n.compare_s)),
                if agreed {
                    "agree (same per-pixel largest |z|, same over-threshold counts)"
                } else {
                    "DIFFER (see the table)"
                }
            );
        }
        (None, Some(why)) => {
            let _ = write!(
                o,
                "<div class=\"note\"><b>Peer baseline skipped:</b> {}. Our side was still measured (table below).</div>",
                esc(why)
            );
        }
        (None, None) => {}
    }
}

fn short(v: f64) -> String {
    super::table::short_number(v)
}

fn section(o: &mut String, t: &KnobTable) {
    let _ = write!(o, "<h2 id=\"{}\">{}</h2>", esc(&t.name), esc(&t.title));
    for d in &t.description {
        let _ = write!(o, "<p class=\"desc\">{}</p>", esc(d));
    }
    for n in &t.notes {
        let _ = write!(o, "<div class=\"note\">{}</div>", esc(n));
    }
    let fronts: Vec<Vec<bool>> = t.plots.iter().map(|p| t.pareto(p)).collect();
    o.push_str("<div class=\"wrap\"><table><tr>");
    for c in &t.columns {
        let _ = write!(o, "<th>{}</th>", esc(c));
    }
    if !t.plots.is_empty() {
        o.push_str("<th>on the front of</th>");
    }
    o.push_str("</tr>");
    for (i, row) in t.rows.iter().enumerate() {
        let on: Vec<String> = t
            .plots
            .iter()
            .zip(&fronts)
            .enumerate()
            .filter(|(_, (_, f))| f[i])
            .map(|(k, _)| format!("plot {}", k + 1))
            .collect();
        let _ = write!(
            o,
            "<tr{}>",
            if on.is_empty() {
                ""
            } else {
                " class=\"front\""
            }
        );
        for c in row {
            let _ = write!(o, "<td>{}</td>", esc(&display_cell(c)));
        }
        if !t.plots.is_empty() {
            let _ = write!(o, "<td>{}</td>", esc(&on.join(", ")));
        }
        o.push_str("</tr>");
    }
    o.push_str("</table></div>");
    let _ = write!(
        o,
        "<p><a href=\"{}.csv\">{}.csv</a></p>",
        esc(&t.name),
        esc(&t.name)
    );
    if !t.plots.is_empty() {
        o.push_str("<div class=\"plots\">");
        for (k, p) in t.plots.iter().enumerate() {
            let _ = write!(o, "<figure><figcaption>plot {}</figcaption>", k + 1);
            o.push_str(&scatter(t, p));
            o.push_str("</figure>");
        }
        o.push_str("</div>");
    }
}

/// The Markdown summary: configuration, the NumPy ratio, every table.
pub fn summary_markdown(
    cfg: &BenchConfig,
    tables: &[KnobTable],
    numpy: Option<&NumpyOutcome>,
    total_s: f64,
) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "# abtf-inspect bench ({} plan)\n\nProfile {}, materials {}, seed {}; {} rayon threads; {}; {:.1} s ({}).\n",
        if cfg.quick { "quick" } else { "full" },
        cfg.profile.name,
        cfg.materials.join(", "),
        cfg.seed,
        rayon::current_num_threads(),
        build_kind(),
        total_s,
        load_note()
    );
    if let Some(n) = numpy {
        match (n.ratio(), &n.skipped) {
            (Some(r), _) => {
                let _ = writeln!(
                    o,
                    "Peer baseline ({} data, {:?}): NumPy {} s, our scoring stage {} s: **{r:.1}×** ({:.1}× on one thread; target ≥ {NUMPY_TARGET}×: {}); whole compare {} s; results {}.\n",
                    n.profile,
                    n.shape,
                    short(n.numpy_compute_s.unwrap_or(f64::NAN)),
                    short(n.ours_stage_s),
                    n.ratio_1t().unwrap_or(f64::NAN),
                    if r >= NUMPY_TARGET { "met" } else { "missed" },
                    short(n.compare_s),
                    if n.agreement.as_ref().is_some_and(|a| a.passed) {
                        "agree"
                    } else {
                        "DIFFER"
                    }
                );
            }
            (None, Some(why)) => {
                let _ = writeln!(o, "Peer baseline skipped: {why}\n");
            }
            (None, None) => {}
        }
    }
    for t in tables {
        let _ = writeln!(o, "## {}\n", t.title);
        for n in &t.notes {
            let _ = writeln!(o, "> {n}\n");
        }
        o.push_str(&t.to_markdown());
        o.push('\n');
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::table::KnobTable;

    #[test]
    fn page_escapes_everything_from_the_tables() {
        let p = crate::profile::Profile::builtin("quick").unwrap();
        let cfg = BenchConfig::quick(p, 1, "x".into()).unwrap();
        let mut t = KnobTable::new("k<1>", "Title <script>", &["s", "t", "e"]);
        t.description.push("desc & <i>".into());
        t.notes.push("note \"quoted\"".into());
        t.push(vec!["<img src=x>".into(), 1.0.into(), 2.0.into()]);
        t.plot("t", "e", "p <b>");
        let html = page(&cfg, &[t], None, 1.0, chrono::Utc::now());
        for bad in ["<script>", "<img", "<i>", "<b>", "\"quoted\""] {
            assert!(!html.contains(bad), "{bad} unescaped");
        }
        assert!(html.contains("&lt;img src=x&gt;"));
        assert!(html.contains("k&lt;1&gt;.csv"));
    }
}
