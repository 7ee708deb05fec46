//! One knob's measurements as a table: typed cells, the plots drawn from
//! its columns, and the Pareto front of each plot.
//!
//! Why one generic table instead of a struct per knob: every knob ends up
//! in the same three places (a CSV file, an HTML table, SVG plots of run
//! time against error), and a knob's columns differ from the next one's.
//! Keeping the columns as data means the CSV, the page and the Pareto
//! marking cannot disagree about what a column holds.
//!
//! Every plot is "lower is better" on both axes (run time, size or cost
//! against an error), so a setting is on the Pareto front when no other
//! setting is at most as slow *and* at most as wrong, and strictly better
//! in one of the two.

use std::fmt::Write as _;

/// One cell of a table.
#[derive(Debug, Clone, PartialEq)]
pub enum Cell {
    Num(f64),
    Text(String),
    /// Not measured or undefined (an empty CSV field).
    Empty,
}

impl Cell {
    /// The number in the cell, if finite.
    pub fn num(&self) -> Option<f64> {
        match self {
            Cell::Num(v) if v.is_finite() => Some(*v),
            _ => None,
        }
    }

    /// The cell as a CSV field (numbers with enough digits to compare runs).
    pub fn csv(&self) -> String {
        match self {
            Cell::Num(v) if v.is_finite() => format_csv_number(*v),
            Cell::Num(_) | Cell::Empty => String::new(),
            Cell::Text(t) => t.clone(),
        }
    }
}

impl From<f64> for Cell {
    fn from(v: f64) -> Self {
        Cell::Num(v)
    }
}

impl From<usize> for Cell {
    fn from(v: usize) -> Self {
        Cell::Num(v as f64)
    }
}

impl From<u64> for Cell {
    fn from(v: u64) -> Self {
        Cell::Num(v as f64)
    }
}

impl From<&str> for Cell {
    fn from(v: &str) -> Self {
        Cell::Text(v.to_string())
    }
}

impl From<String> for Cell {
    fn from(v: String) -> Self {
        Cell::Text(v)
    }
}

impl From<Option<f64>> for Cell {
    fn from(v: Option<f64>) -> Self {
        v.map_or(Cell::Empty, Cell::Num)
    }
}

/// Up to 9 significant digits, no exponent for ordinary magnitudes.
fn format_csv_number(v: f64) -> String {
    if v == v.trunc() && v.abs() < 1e15 {
        return format!("{v:.0}");
    }
    let a = v.abs();
    if (1e-4..1e9).contains(&a) {
        let digits = (8 - a.log10().floor() as i32).clamp(0, 12) as usize;
        let s = format!("{v:.digits$}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        s.to_string()
    } else {
        format!("{v:.8e}")
    }
}

/// A scatter plot of two numeric columns (both lower-is-better).
#[derive(Debug, Clone, PartialEq)]
pub struct PlotSpec {
    /// Column index of x (usually a run time).
    pub x: usize,
    /// Column index of y (an error).
    pub y: usize,
    pub title: String,
}

/// One knob: its settings (rows), what was measured (columns), and plots.
#[derive(Debug, Clone, PartialEq)]
pub struct KnobTable {
    /// Short name, also the CSV file name (`<name>.csv`).
    pub name: String,
    pub title: String,
    /// What was measured and how (plain text, one paragraph per line).
    pub description: Vec<String>,
    /// Column headers; column 0 is the setting's label.
    pub columns: Vec<String>,
    pub rows: Vec<Vec<Cell>>,
    pub plots: Vec<PlotSpec>,
    /// Things a reader must know (a missing adapter, a skipped part).
    pub notes: Vec<String>,
}

impl KnobTable {
    pub fn new(name: &str, title: &str, columns: &[&str]) -> Self {
        Self {
            name: name.to_string(),
            title: title.to_string(),
            description: Vec::new(),
            columns: columns.iter().map(|c| c.to_string()).collect(),
            rows: Vec::new(),
            plots: Vec::new(),
            notes: Vec::new(),
        }
    }

    /// The index of column `name`.
    pub fn col(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }

    /// Add a row; it must have one cell per column (missing cells are
    /// filled with [`Cell::Empty`], extra ones dropped, so a mistake shows
    /// as an empty field rather than a shifted table).
    pub fn push(&mut self, mut row: Vec<Cell>) {
        row.resize(self.columns.len(), Cell::Empty);
        self.rows.push(row);
    }

    /// Add a plot of column `x` against column `y` (by header names; a
    /// name that is not a column is ignored with a note).
    pub fn plot(&mut self, x: &str, y: &str, title: &str) {
        match (self.col(x), self.col(y)) {
            (Some(x), Some(y)) => self.plots.push(PlotSpec {
                x,
                y,
                title: title.to_string(),
            }),
            _ => self.notes.push(format!(
                "internal: no plot of {y} against {x} (unknown column)"
            )),
        }
    }

    /// The numbers of columns `x` and `y` per row (`None` where either is
    /// missing).
    pub fn points(&self, x: usize, y: usize) -> Vec<Option<(f64, f64)>> {
        self.rows
            .iter()
            .map(|r| Some((r.get(x)?.num()?, r.get(y)?.num()?)))
            .collect()
    }

    /// Per row, whether it is on the Pareto front of plot `p`.
    pub fn pareto(&self, p: &PlotSpec) -> Vec<bool> {
        pareto_front(&self.points(p.x, p.y))
    }

    /// The table as CSV: the columns, then one `pareto_<x>_vs_<y>` column
    /// per plot (1 on the front, 0 off it, empty without both numbers).
    pub fn to_csv(&self) -> String {
        let mut header: Vec<String> = self.columns.clone();
        let fronts: Vec<Vec<bool>> = self.plots.iter().map(|p| self.pareto(p)).collect();
        for p in &self.plots {
            header.push(format!(
                "pareto_{}_vs_{}",
                self.columns[p.x], self.columns[p.y]
            ));
        }
        let mut out = String::new();
        let _ = writeln!(
            out,
            "{}",
            header
                .iter()
                .map(|h| csv_field(h))
                .collect::<Vec<_>>()
                .join(",")
        );
        for (i, row) in self.rows.iter().enumerate() {
            let mut fields: Vec<String> = row.iter().map(|c| csv_field(&c.csv())).collect();
            for (p, front) in self.plots.iter().zip(&fronts) {
                let has = self.points(p.x, p.y)[i].is_some();
                fields.push(if has {
                    u8::from(front[i]).to_string()
                } else {
                    String::new()
                });
            }
            let _ = writeln!(out, "{}", fields.join(","));
        }
        out
    }

    /// A Markdown table of the rows (for the terminal summary).
    pub fn to_markdown(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "| {} |", self.columns.join(" | "));
        let _ = writeln!(
            out,
            "|{}|",
            self.columns
                .iter()
                .map(|_| "---")
                .collect::<Vec<_>>()
                .join("|")
        );
        for row in &self.rows {
            let cells: Vec<String> = row.iter().map(display_cell).collect();
            let _ = writeln!(out, "| {} |", cells.join(" | "));
        }
        out
    }
}

/// A cell for people (short numbers).
pub fn display_cell(c: &Cell) -> String {
    match c {
        Cell::Num(v) => short_number(*v),
        Cell::Text(t) => t.clone(),
        Cell::Empty => "–".into(),
    }
}

/// A number with about four significant digits.
pub fn short_number(v: f64) -> String {
    if !v.is_finite() {
        return "–".into();
    }
    if v == v.trunc() && v.abs() < 1e9 {
        return format!("{v:.0}");
    }
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e6).contains(&a) {
        format!("{v:.3e}")
    } else {
        let digits = (3 - a.log10().floor() as i32).clamp(0, 6) as usize;
        format!("{v:.digits$}")
    }
}

/// RFC 4180 quoting where needed.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Per point, whether no other point is at least as good in both
/// coordinates and strictly better in one (lower is better). Missing points
/// are never on the front; equal points are both on it.
pub fn pareto_front(points: &[Option<(f64, f64)>]) -> Vec<bool> {
    points
        .iter()
        .map(|p| {
            let Some((x, y)) = *p else {
                return false;
            };
            !points
                .iter()
                .flatten()
                .any(|&(qx, qy)| qx <= x && qy <= y && (qx < x || qy < y))
        })
        .collect()
}

/// Median of `v` (mean of the middle two for an even count); `None` when
/// empty or when a value is NaN.
pub fn median(v: &[f64]) -> Option<f64> {
    if v.is_empty() || v.iter().any(|x| x.is_nan()) {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    Some(if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pareto_marks_the_non_dominated_points() {
        let pts = [
            Some((1.0, 5.0)),
            Some((2.0, 2.0)),
            Some((3.0, 3.0)), // dominated by (2, 2)
            Some((4.0, 1.0)),
            None,
            Some((2.0, 2.0)), // equal to a front point: also on it
            Some((1.0, 6.0)), // dominated by (1, 5): same x, worse y
        ];
        assert_eq!(
            pareto_front(&pts),
            [true, true, false, true, false, true, false]
        );
    }

    #[test]
    fn csv_has_one_pareto_column_per_plot_and_quotes_text() {
        let mut t = KnobTable::new("k", "K", &["setting", "seconds", "error"]);
        t.push(vec!["a,b".into(), 1.0.into(), 0.5.into()]);
        t.push(vec!["c".into(), 2.0.into(), 0.25.into()]);
        t.push(vec!["d".into(), 3.0.into()]);
        t.plot("seconds", "error", "time against error");
        let csv = t.to_csv();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines[0], "setting,seconds,error,pareto_seconds_vs_error");
        assert_eq!(lines[1], "\"a,b\",1,0.5,1");
        assert_eq!(lines[2], "c,2,0.25,1");
        assert_eq!(lines[3], "d,3,,", "a row without an error is not plotted");
    }

    #[test]
    fn numbers_keep_their_digits() {
        assert_eq!(format_csv_number(0.000123456789), "0.000123456789");
        assert_eq!(format_csv_number(12.5), "12.5");
        assert_eq!(format_csv_number(3.0), "3");
        assert_eq!(format_csv_number(1.5e-9), "1.50000000e-9");
        assert_eq!(short_number(0.012346), "0.01235");
        assert_eq!(short_number(1234.5678), "1235");
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&[]), None);
    }
}
