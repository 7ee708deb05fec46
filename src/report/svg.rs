//! Inline SVG plots of the report: the angular response of a defect as a
//! θ × φ heat grid, the per-situation scores on the same grid, and the
//! histogram of the anomaly score.
//!
//! Why inline SVG and not images: the plots stay sharp at any zoom, carry a
//! `<title>` tooltip per cell with the exact numbers (so the operator can
//! read a value without a legend lookup), and need no file beside the page.
//! Every text in them goes through [`super::html::esc`]; numbers are
//! formatted here, so nothing read from a file reaches the markup unescaped.

use super::html::esc;

/// One colour, 8-bit sRGB.
pub type Rgb = [u8; 3];

fn to_u8(v: f64) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Perceptually ordered dark-to-bright colour map (a degree-6 polynomial fit
/// of matplotlib's "inferno"), `t` in [0, 1] (clamped; NaN is black).
pub fn inferno(t: f64) -> Rgb {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    const C: [[f64; 3]; 7] = [
        [
            0.000_218_940_369_119_226_5,
            0.001_651_004_631_001_012,
            -0.019_480_898_437_091_84,
        ],
        [
            0.106_513_419_485_611_6,
            0.563_956_436_788_409_1,
            3.932_712_388_889_277,
        ],
        [
            11.602_493_082_471_87,
            -3.972_853_965_665_698,
            -15.942_394_106_291_4,
        ],
        [
            -41.703_996_131_394_59,
            17.436_398_882_053_13,
            44.354_145_198_728_13,
        ],
        [
            77.162_935_699_427,
            -33.402_358_942_100_92,
            -81.807_309_257_389_93,
        ],
        [
            -71.319_428_244_992_14,
            32.626_064_263_977_23,
            73.209_519_858_032_02,
        ],
        [
            25.131_126_224_773_41,
            -12.242_668_952_385_67,
            -23.070_325_002_871_72,
        ],
    ];
    let mut rgb = [0.0f64; 3];
    for (ch, out) in rgb.iter_mut().enumerate() {
        let mut v = 0.0;
        for c in C.iter().rev() {
            v = v * t + c[ch];
        }
        *out = v;
    }
    rgb.map(to_u8)
}

/// Diverging colour map for signed values, `t` in [−1, 1] (clamped): blue
/// for negative (darker than golden), white at 0, red for positive
/// (brighter). NaN is mid grey.
pub fn diverging(t: f64) -> Rgb {
    if t.is_nan() {
        return [128, 128, 128];
    }
    let t = t.clamp(-1.0, 1.0);
    const NEG: [f64; 3] = [0.02, 0.19, 0.38];
    const POS: [f64; 3] = [0.40, 0.0, 0.05];
    let (end, a) = if t < 0.0 { (NEG, -t) } else { (POS, t) };
    [0, 1, 2].map(|c| to_u8(1.0 + (end[c] - 1.0) * a))
}

fn hex(c: Rgb) -> String {
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

/// A short number for labels and tooltips.
pub fn fmt_num(v: f64) -> String {
    if !v.is_finite() {
        return "–".into();
    }
    // −0 prints as 0.
    let v = v + 0.0;
    let a = v.abs();
    let s = if a >= 1000.0 {
        format!("{v:.0}")
    } else if a >= 100.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else if a == 0.0 {
        "0".into()
    } else {
        format!("{v:.3}")
    };
    if s == "-0" || s == "-0.000" {
        "0".into()
    } else {
        s
    }
}

/// One cell of a θ × φ heat grid.
#[derive(Debug, Clone, PartialEq)]
pub struct GridCell {
    pub theta_deg: f64,
    pub phi_deg: f64,
    /// What the colour shows.
    pub value: f64,
    /// Tooltip lines (plain text, escaped here).
    pub tooltip: String,
}

/// How a heat grid colours its cells.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scale {
    /// [0, max] on [`inferno`].
    Sequential { max: f64 },
    /// [−max, max] on [`diverging`].
    Diverging { max: f64 },
}

impl Scale {
    fn color(&self, v: f64) -> Rgb {
        match *self {
            Scale::Sequential { max } => inferno(if max > 0.0 { v / max } else { 0.0 }),
            Scale::Diverging { max } => diverging(if max > 0.0 { v / max } else { 0.0 }),
        }
    }
}

/// Distinct sorted values (within 1e-6°), the axis of a grid.
fn axis(values: impl Iterator<Item = f64>) -> Vec<f64> {
    let mut v: Vec<f64> = values.filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    v.dedup_by(|a, b| (*a - *b).abs() < 1e-6);
    v
}

fn position(axis: &[f64], v: f64) -> Option<usize> {
    axis.iter().position(|a| (a - v).abs() < 1e-6)
}

/// A θ × φ heat grid: φ along x (0 → 360, left to right), θ down the rows
/// (zenith at the top, grazing at the bottom), one rectangle per situation,
/// each with its tooltip; `highlight` (θ, φ) gets a cyan outline (the most
/// revealing light of a defect). Situations off the grid (scattered tables)
/// still get a cell at the nearest axis position, so nothing is dropped.
pub fn heat_grid(
    cells: &[GridCell],
    scale: Scale,
    highlight: Option<(f64, f64)>,
    caption: &str,
) -> String {
    let thetas = axis(cells.iter().map(|c| c.theta_deg));
    let phis = axis(cells.iter().map(|c| c.phi_deg));
    if thetas.is_empty() || phis.is_empty() {
        return format!("<p class=\"muted\">{}: no situations</p>", esc(caption));
    }
    let (nt, np) = (thetas.len(), phis.len());
    let cw = (360.0 / np as f64).clamp(8.0, 40.0);
    let ch = (240.0 / nt as f64).clamp(8.0, 28.0);
    let (left, top, bottom, legend_w) = (46.0, 22.0, 34.0, 70.0);
    let gw = cw * np as f64;
    let gh = ch * nt as f64;
    // Wide enough for the caption (about 7 px per character at 12 px).
    let width = (left + gw + legend_w).max(left + 7.2 * caption.chars().count() as f64);
    let height = top + gh + bottom;
    let mut s = format!(
        "<svg class=\"plot\" xmlns=\"http://www.w3.org/2000/svg\" width=\"{width:.0}\" height=\"{height:.0}\" viewBox=\"0 0 {width:.0} {height:.0}\" role=\"img\"><title>{}</title>",
        esc(caption)
    );
    s.push_str(&format!(
        "<text x=\"{left}\" y=\"14\" class=\"cap\">{}</text>",
        esc(caption)
    ));
    for c in cells {
        let (Some(it), Some(ip)) = (position(&thetas, c.theta_deg), position(&phis, c.phi_deg))
        else {
            continue;
        };
        let x = left + ip as f64 * cw;
        let y = top + it as f64 * ch;
        s.push_str(&format!(
            "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{cw:.1}\" height=\"{ch:.1}\" fill=\"{}\"><title>{}</title></rect>",
            hex(scale.color(c.value)),
            esc(&c.tooltip)
        ));
    }
    if let Some((t, p)) = highlight
        && let (Some(it), Some(ip)) = (position(&thetas, t), position(&phis, p))
    {
        s.push_str(&format!(
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{cw:.1}\" height=\"{ch:.1}\" fill=\"none\" stroke=\"#00e5ff\" stroke-width=\"2\"/>",
            left + ip as f64 * cw,
            top + it as f64 * ch
        ));
    }
    // Axes: a few θ labels on the left, φ labels below.
    let every_t = nt.div_ceil(6).max(1);
    for (i, t) in thetas.iter().enumerate() {
        if i % every_t == 0 || i + 1 == nt {
            s.push_str(&format!(
                "<text x=\"{:.1}\" y=\"{:.1}\" class=\"tick\" text-anchor=\"end\">{}°</text>",
                left - 4.0,
                top + (i as f64 + 0.5) * ch + 3.5,
                fmt_num(*t)
            ));
        }
    }
    let every_p = np.div_ceil(8).max(1);
    for (i, p) in phis.iter().enumerate() {
        if i % every_p == 0 {
            s.push_str(&format!(
                "<text x=\"{:.1}\" y=\"{:.1}\" class=\"tick\" text-anchor=\"middle\">{}°</text>",
                left + (i as f64 + 0.5) * cw,
                top + gh + 13.0,
                fmt_num(*p)
            ));
        }
    }
    s.push_str(&format!(
        "<text x=\"{:.1}\" y=\"{:.1}\" class=\"tick\" text-anchor=\"middle\">φ (light azimuth)</text>",
        left + gw / 2.0,
        top + gh + 28.0
    ));
    s.push_str(&format!(
        "<text x=\"12\" y=\"{:.1}\" class=\"tick\" text-anchor=\"middle\" transform=\"rotate(-90 12 {:.1})\">θ</text>",
        top + gh / 2.0,
        top + gh / 2.0
    ));
    // Legend: a vertical colour bar.
    let lx = left + gw + 14.0;
    let steps = 24;
    let lh = gh.max(60.0);
    let (lo, hi) = match scale {
        Scale::Sequential { max } => (0.0, max),
        Scale::Diverging { max } => (-max, max),
    };
    for k in 0..steps {
        let f = 1.0 - (k as f64 + 0.5) / steps as f64;
        let v = lo + (hi - lo) * f;
        s.push_str(&format!(
            "<rect x=\"{lx:.1}\" y=\"{:.1}\" width=\"12\" height=\"{:.2}\" fill=\"{}\"/>",
            top + k as f64 * lh / steps as f64,
            lh / steps as f64 + 0.3,
            hex(scale.color(v))
        ));
    }
    s.push_str(&format!(
        "<text x=\"{:.1}\" y=\"{:.1}\" class=\"tick\">{}</text><text x=\"{:.1}\" y=\"{:.1}\" class=\"tick\">{}</text>",
        lx + 15.0,
        top + 8.0,
        fmt_num(hi),
        lx + 15.0,
        top + lh,
        fmt_num(lo)
    ));
    s.push_str("</svg>");
    s
}

/// A histogram of scores on log-log axes: score on a log x axis from
/// `x_min` (everything below it lands in the first bin) to the largest
/// score, pixel count on a log y axis, with vertical lines at the given
/// thresholds (label, value).
pub fn score_histogram(scores: &[f32], thresholds: &[(&str, f64)], caption: &str) -> String {
    const BINS: usize = 64;
    let x_min = 0.1f64;
    let max = scores
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0f32, f32::max) as f64;
    let thr_max = thresholds.iter().map(|t| t.1).fold(0.0, f64::max);
    let x_max = (max.max(thr_max * 1.5).max(10.0)) * 1.05;
    let (l0, l1) = (x_min.log10(), x_max.log10());
    let mut counts = [0u64; BINS];
    let mut scored = 0u64;
    for &v in scores {
        if !(v.is_finite() && v > 0.0) {
            continue;
        }
        scored += 1;
        let f = ((f64::from(v).log10() - l0) / (l1 - l0)).clamp(0.0, 0.999_999);
        counts[(f * BINS as f64) as usize] += 1;
    }
    let (w, h, left, top, bottom, right) = (560.0, 220.0, 54.0, 22.0, 36.0, 12.0);
    let pw = w - left - right;
    let ph = h - top - bottom;
    let cmax = counts.iter().copied().max().unwrap_or(0).max(1) as f64;
    let ymax = cmax.log10().ceil().max(1.0);
    let ypos = |c: f64| top + ph - ph * ((c.max(1.0)).log10() / ymax);
    let xpos = |x: f64| left + pw * ((x.max(x_min).log10() - l0) / (l1 - l0));
    let mut s = format!(
        "<svg class=\"plot\" xmlns=\"http://www.w3.org/2000/svg\" width=\"{w:.0}\" height=\"{h:.0}\" viewBox=\"0 0 {w:.0} {h:.0}\" role=\"img\"><title>{}</title>",
        esc(caption)
    );
    s.push_str(&format!(
        "<text x=\"{left}\" y=\"14\" class=\"cap\">{} ({} scored pixels)</text>",
        esc(caption),
        scored
    ));
    s.push_str(&format!(
        "<rect x=\"{left}\" y=\"{top}\" width=\"{pw:.1}\" height=\"{ph:.1}\" class=\"frame\"/>"
    ));
    let bw = pw / BINS as f64;
    for (i, &c) in counts.iter().enumerate() {
        if c == 0 {
            continue;
        }
        let lo = 10f64.powf(l0 + (l1 - l0) * i as f64 / BINS as f64);
        let hi = 10f64.powf(l0 + (l1 - l0) * (i + 1) as f64 / BINS as f64);
        let y = ypos(c as f64);
        // A single pixel still shows: its bar has a minimum height of 1.5 px.
        let bh = (top + ph - y).max(1.5);
        s.push_str(&format!(
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.2}\" height=\"{bh:.1}\" class=\"bar\"><title>{}</title></rect>",
            left + i as f64 * bw,
            top + ph - bh,
            bw - 0.4,
            esc(&format!(
                "score {} to {}: {} pixels",
                fmt_num(lo),
                fmt_num(hi),
                c
            ))
        ));
    }
    for &(label, v) in thresholds {
        if !(v.is_finite() && v > 0.0) {
            continue;
        }
        let x = xpos(v);
        s.push_str(&format!(
            "<line x1=\"{x:.1}\" y1=\"{top}\" x2=\"{x:.1}\" y2=\"{:.1}\" class=\"thr\"/><text x=\"{:.1}\" y=\"{:.1}\" class=\"tick thrl\">{} {}</text>",
            top + ph,
            x + 3.0,
            top + 12.0,
            esc(label),
            fmt_num(v)
        ));
    }
    // x ticks at decades, y ticks at decades.
    let mut d = x_min.log10().floor() as i32;
    while 10f64.powi(d) <= x_max {
        let x = 10f64.powi(d);
        if x >= x_min {
            s.push_str(&format!(
                "<text x=\"{:.1}\" y=\"{:.1}\" class=\"tick\" text-anchor=\"middle\">{}</text>",
                xpos(x),
                top + ph + 13.0,
                fmt_num(x)
            ));
        }
        d += 1;
    }
    for k in 0..=(ymax as i32) {
        s.push_str(&format!(
            "<text x=\"{:.1}\" y=\"{:.1}\" class=\"tick\" text-anchor=\"end\">{}</text>",
            left - 4.0,
            ypos(10f64.powi(k)) + 3.5,
            if k == 0 {
                "1".to_string()
            } else {
                format!("1e{k}")
            }
        ));
    }
    s.push_str(&format!(
        "<text x=\"{:.1}\" y=\"{:.1}\" class=\"tick\" text-anchor=\"middle\">anomaly score (log)</text><text x=\"12\" y=\"{:.1}\" class=\"tick\" text-anchor=\"middle\" transform=\"rotate(-90 12 {:.1})\">pixels (log)</text>",
        left + pw / 2.0,
        h - 6.0,
        top + ph / 2.0,
        top + ph / 2.0
    ));
    s.push_str("</svg>");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inferno_runs_dark_to_bright() {
        let a = inferno(0.0);
        let b = inferno(1.0);
        assert!(a.iter().all(|&c| c < 10), "inferno(0) = {a:?}");
        assert!(b[0] > 240 && b[1] > 240, "inferno(1) = {b:?}");
        let lum = |c: Rgb| 0.2126 * c[0] as f64 + 0.7152 * c[1] as f64 + 0.0722 * c[2] as f64;
        let mut last = -1.0;
        for k in 0..=20 {
            let l = lum(inferno(k as f64 / 20.0));
            assert!(
                l >= last - 0.5,
                "inferno not monotone in luminance at {k}: {l} < {last}"
            );
            last = l;
        }
        assert_eq!(inferno(f64::NAN), inferno(0.0));
    }

    #[test]
    fn diverging_is_white_at_zero() {
        assert_eq!(diverging(0.0), [255, 255, 255]);
        let n = diverging(-1.0);
        let p = diverging(1.0);
        assert!(n[2] > n[0], "negative end should be blue: {n:?}");
        assert!(p[0] > p[2], "positive end should be red: {p:?}");
    }

    #[test]
    fn heat_grid_escapes_and_has_one_cell_per_situation() {
        let cells: Vec<GridCell> = (0..3)
            .flat_map(|ip| {
                (0..2).map(move |it| GridCell {
                    theta_deg: 10.0 + 20.0 * it as f64,
                    phi_deg: 120.0 * ip as f64,
                    value: (it + ip) as f64,
                    tooltip: "<b>&".into(),
                })
            })
            .collect();
        let svg = heat_grid(
            &cells,
            Scale::Sequential { max: 3.0 },
            Some((30.0, 240.0)),
            "x<y",
        );
        assert_eq!(
            svg.matches("<title>&lt;b&gt;&amp;</title>").count(),
            6,
            "{svg}"
        );
        assert!(!svg.contains("<b>"), "unescaped tooltip in {svg}");
        assert!(svg.contains("x&lt;y"));
        assert!(svg.contains("stroke=\"#00e5ff\""), "highlight missing");
    }

    #[test]
    fn histogram_counts_every_positive_score() {
        let scores = [0.0, 0.05, 0.5, 1.0, 2.0, 50.0, f32::NAN];
        let svg = score_histogram(&scores, &[("low", 3.0), ("high", 6.0)], "scores");
        assert!(svg.contains("(5 scored pixels)"), "{svg}");
        assert!(
            svg.contains("low 3.00") && svg.contains("high 6.00"),
            "{svg}"
        );
    }

    #[test]
    fn numbers_are_short() {
        assert_eq!(fmt_num(0.0), "0");
        assert_eq!(fmt_num(-0.0), "0");
        assert_eq!(fmt_num(1234.5), "1234");
        assert_eq!(fmt_num(12.345), "12.35");
        assert_eq!(fmt_num(-0.0001), "-0.000".replace("-0.000", "0"));
        assert_eq!(fmt_num(f64::NAN), "–");
    }
}
