//! SVG scatter plots of one knob: run time (or size) against error, one
//! point per setting, the Pareto front filled and joined by its staircase.
//!
//! Why hand-written SVG: the page must open anywhere without a script or a
//! plotting library, and stay sharp when zoomed. Every text that reaches the
//! markup (labels, settings, tooltips) goes through
//! [`crate::report::html::esc`]; numbers are formatted here.

use super::table::{KnobTable, PlotSpec, display_cell, short_number};
use crate::report::html::esc;
use std::fmt::Write as _;

const W: f64 = 560.0;
const H: f64 = 360.0;
const LEFT: f64 = 78.0;
const RIGHT: f64 = 24.0;
const TOP: f64 = 34.0;
const BOTTOM: f64 = 52.0;

/// How one axis maps values to pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
}

impl Axis {
    /// An axis covering `values` (finite), logarithmic when they are all
    /// positive and span at least a factor of 20.
    fn covering(values: &[f64]) -> Axis {
        let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if !(lo.is_finite() && hi.is_finite()) {
            return Axis {
                lo: 0.0,
                hi: 1.0,
                log: false,
            };
        }
        if lo > 0.0 && hi / lo >= 20.0 {
            let (a, b) = (lo.log10(), hi.log10());
            let pad = 0.06 * (b - a);
            return Axis {
                lo: a - pad,
                hi: b + pad,
                log: true,
            };
        }
        let (lo, hi) = if hi > lo {
            let pad = 0.08 * (hi - lo);
            // Keep a non-negative quantity's axis at or above zero unless
            // the padding alone would cross it.
            let lo2 = if lo >= 0.0 {
                (lo - pad).max(0.0)
            } else {
                lo - pad
            };
            (lo2, hi + pad)
        } else if lo == 0.0 {
            (0.0, 1.0)
        } else {
            let d = 0.1 * lo.abs();
            (lo - d, hi + d)
        };
        Axis { lo, hi, log: false }
    }

    fn t(&self, v: f64) -> f64 {
        let v = if self.log { v.max(1e-300).log10() } else { v };
        ((v - self.lo) / (self.hi - self.lo)).clamp(-0.05, 1.05)
    }

    /// Tick values (in data units) inside the axis.
    fn ticks(&self) -> Vec<f64> {
        if self.log {
            let (a, b) = (self.lo.ceil() as i32, self.hi.floor() as i32);
            let mut t: Vec<f64> = (a..=b).map(|k| 10f64.powi(k)).collect();
            if t.len() < 3 {
                // Less than two decades: 2 and 5 as well.
                let (lo, hi) = (10f64.powf(self.lo), 10f64.powf(self.hi));
                t = (a - 1..=b)
                    .flat_map(|k| [1.0, 2.0, 5.0].map(|m| m * 10f64.powi(k)))
                    .filter(|v| *v >= lo && *v <= hi)
                    .collect();
            }
            t
        } else {
            let span = self.hi - self.lo;
            let raw = span / 5.0;
            let mag = 10f64.powf(raw.log10().floor());
            let step = [1.0, 2.0, 5.0, 10.0]
                .iter()
                .map(|m| m * mag)
                .find(|s| span / s <= 6.0)
                .unwrap_or(10.0 * mag);
            let first = (self.lo / step).ceil() as i64;
            let last = (self.hi / step).floor() as i64;
            (first..=last).map(|k| k as f64 * step).collect()
        }
    }
}

/// The SVG of `plot` of `table`: one point per row with both numbers.
pub fn scatter(table: &KnobTable, plot: &PlotSpec) -> String {
    let pts = table.points(plot.x, plot.y);
    let front = table.pareto(plot);
    let xs: Vec<f64> = pts.iter().flatten().map(|p| p.0).collect();
    let ys: Vec<f64> = pts.iter().flatten().map(|p| p.1).collect();
    let (ax, ay) = (Axis::covering(&xs), Axis::covering(&ys));
    let (pw, ph) = (W - LEFT - RIGHT, H - TOP - BOTTOM);
    let px = |v: f64| LEFT + ax.t(v) * pw;
    let py = |v: f64| TOP + (1.0 - ay.t(v)) * ph;
    let xname = &table.columns[plot.x];
    let yname = &table.columns[plot.y];
    let mut s = String::with_capacity(8 * 1024);
    let _ = write!(
        s,
        "<svg class=\"bench-plot\" xmlns=\"http://www.w3.org/2000/svg\" viewBox=\"0 0 {W} {H}\" width=\"{W}\" height=\"{H}\" role=\"img\" aria-label=\"{}\">",
        esc(&plot.title)
    );
    let _ = write!(
        s,
        "<rect x=\"{LEFT}\" y=\"{TOP}\" width=\"{pw}\" height=\"{ph}\" fill=\"#fbfbfb\" stroke=\"#888\"/>"
    );
    let _ = write!(
        s,
        "<text x=\"{}\" y=\"20\" font-size=\"13\" text-anchor=\"middle\" font-weight=\"bold\">{}</text>",
        LEFT + pw / 2.0,
        esc(&plot.title)
    );
    for t in ax.ticks() {
        let x = px(t);
        let _ = write!(
            s,
            "<line x1=\"{x:.1}\" y1=\"{TOP}\" x2=\"{x:.1}\" y2=\"{:.1}\" stroke=\"#e4e4e4\"/><text x=\"{x:.1}\" y=\"{:.1}\" font-size=\"11\" text-anchor=\"middle\">{}</text>",
            TOP + ph,
            TOP + ph + 15.0,
            esc(&short_number(t))
        );
    }
    for t in ay.ticks() {
        let y = py(t);
        let _ = write!(
            s,
            "<line x1=\"{LEFT}\" y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\" stroke=\"#e4e4e4\"/><text x=\"{:.1}\" y=\"{:.1}\" font-size=\"11\" text-anchor=\"end\">{}</text>",
            LEFT + pw,
            LEFT - 5.0,
            y + 4.0,
            esc(&short_number(t))
        );
    }
    let scale_note = |a: &Axis| if a.log { " (log scale)" } else { "" };
    let _ = write!(
        s,
        "<text x=\"{:.1}\" y=\"{:.1}\" font-size=\"12\" text-anchor=\"middle\">{}{}</text>",
        LEFT + pw / 2.0,
        H - 12.0,
        esc(xname),
        scale_note(&ax)
    );
    let _ = write!(
        s,
        "<text transform=\"translate(16 {:.1}) rotate(-90)\" font-size=\"12\" text-anchor=\"middle\">{}{}</text>",
        TOP + ph / 2.0,
        esc(yname),
        scale_note(&ay)
    );
    // The front's staircase, x ascending.
    let mut fp: Vec<(f64, f64)> = pts
        .iter()
        .zip(&front)
        .filter_map(|(p, &f)| if f { *p } else { None })
        .collect();
    fp.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.total_cmp(&a.1)));
    if fp.len() > 1 {
        let mut d = format!("M{:.1},{:.1}", px(fp[0].0), py(fp[0].1));
        for w in fp.windows(2) {
            let _ = write!(d, " H{:.1} V{:.1}", px(w[1].0), py(w[1].1));
        }
        let _ = write!(
            s,
            "<path d=\"{d}\" fill=\"none\" stroke=\"#c0392b\" stroke-width=\"1.5\" stroke-dasharray=\"5 3\"/>"
        );
    }
    for (i, (p, &on)) in pts.iter().zip(&front).enumerate() {
        let Some((x, y)) = *p else {
            continue;
        };
        let label = table.rows[i].first().map(display_cell).unwrap_or_default();
        let (cx, cy) = (px(x), py(y));
        let (fill, stroke) = if on {
            ("#c0392b", "#7b241c")
        } else {
            ("#ffffff", "#666666")
        };
        let tip = format!(
            "{label}: {xname} = {}, {yname} = {}{}",
            short_number(x),
            short_number(y),
            if on { " (Pareto front)" } else { "" }
        );
        // Labels of points in the right third go to their left, so they
        // stay inside the plot.
        let (lx, anchor) = if cx > LEFT + 0.66 * pw {
            (cx - 7.0, "end")
        } else {
            (cx + 7.0, "start")
        };
        let ly = if cy < TOP + 14.0 { cy + 16.0 } else { cy - 6.0 };
        let _ = write!(
            s,
            "<g><title>{}</title><circle cx=\"{cx:.1}\" cy=\"{cy:.1}\" r=\"5\" fill=\"{fill}\" stroke=\"{stroke}\" stroke-width=\"1.5\"/><text x=\"{lx:.1}\" y=\"{ly:.1}\" font-size=\"11\" text-anchor=\"{anchor}\">{}</text></g>",
            esc(&tip),
            esc(&label)
        );
    }
    if xs.is_empty() {
        let _ = write!(
            s,
            "<text x=\"{:.1}\" y=\"{:.1}\" font-size=\"13\" text-anchor=\"middle\">no measurements</text>",
            LEFT + pw / 2.0,
            TOP + ph / 2.0
        );
    }
    s.push_str("</svg>");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_escape_labels_and_mark_the_front() {
        let mut t = KnobTable::new("k", "K <knob>", &["setting", "s", "err"]);
        t.push(vec!["<b>fast</b>".into(), 1.0.into(), 0.5.into()]);
        t.push(vec!["slow & \"bad\"".into(), 3.0.into(), 0.6.into()]);
        t.push(vec!["slow & good".into(), 3.0.into(), 0.1.into()]);
        t.plot("s", "err", "time <vs> error");
        let svg = scatter(&t, &t.plots[0]);
        assert!(!svg.contains("<b>"), "{svg}");
        assert!(svg.contains("&lt;b&gt;fast&lt;/b&gt;"));
        assert!(svg.contains("slow &amp; &quot;bad&quot;"));
        assert!(svg.contains("time &lt;vs&gt; error"));
        assert_eq!(svg.matches("(Pareto front)").count(), 2, "{svg}");
        assert!(svg.contains("<path"), "the front's staircase");
    }

    #[test]
    fn axes_pick_log_for_wide_positive_ranges() {
        assert!(Axis::covering(&[0.001, 1.0]).log);
        assert!(!Axis::covering(&[0.0, 1.0]).log);
        assert!(!Axis::covering(&[1.0, 2.0]).log);
        let a = Axis::covering(&[5.0, 5.0]);
        assert!(a.hi > a.lo, "{a:?}");
        assert!(!Axis::covering(&[1.0, 2.0]).ticks().is_empty());
        assert!(!Axis::covering(&[0.01, 100.0]).ticks().is_empty());
        assert!(!Axis::covering(&[0.3, 9.0]).ticks().is_empty());
    }
}
