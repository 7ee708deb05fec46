//! The batch index: `index.csv` and `index.html` in the folder that holds
//! the reports, one row per report (part, time, verdict, defect count,
//! relative link).
//!
//! Several inspections may finish at once (two stations writing to one
//! share, or a batch run in parallel), so an update is a read-modify-write
//! under an exclusive lock on `index.lock` (`flock` on Unix: released by the
//! kernel if the writer dies, so a crash never leaves a stale lock), and both
//! files are replaced through a temporary file and a rename, so a reader
//! sees the old index or the new one, never half of one. The CSV is the
//! authority; the HTML page is rebuilt from it on every update.

use super::html::esc;
use super::{ReportError, io_err, write_atomic};
use std::fmt::Write as _;
use std::fs::File;
use std::path::{Component, Path, PathBuf};
use std::time::{Duration, Instant};

/// The header of `index.csv`.
pub const INDEX_HEADER: [&str; 8] = [
    "part_id",
    "time_utc",
    "verdict",
    "defect_count",
    "report",
    "golden_version",
    "classes",
    "thumbnail",
];

/// How long an update waits for the lock before giving up.
pub const LOCK_TIMEOUT: Duration = Duration::from_secs(30);

/// One row of the batch index.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct IndexEntry {
    pub part_id: String,
    /// RFC 3339 UTC time the report was written.
    pub time_utc: String,
    pub verdict: String,
    pub defect_count: usize,
    /// The report's `index.html`, relative to the index folder ('/'
    /// separated; absolute when the report lies outside it).
    pub report: String,
    /// The golden model's version the verdict was made against (empty in
    /// rows of older builds).
    #[serde(default)]
    pub golden_version: String,
    /// The defects' classes, space separated, each once.
    #[serde(default)]
    pub classes: String,
    /// The report's whole-part overview image, linked like `report`
    /// (empty: none).
    #[serde(default)]
    pub thumbnail: String,
}

/// `target` relative to the folder `base`, '/'-separated; the absolute
/// (or as-given) path of `target` when it is not below `base`.
pub fn relative_link(base: &Path, target: &Path) -> String {
    let abs = |p: &Path| -> PathBuf {
        let p = if p.is_absolute() {
            p.to_path_buf()
        } else {
            std::env::current_dir()
                .map(|c| c.join(p))
                .unwrap_or_else(|_| p.to_path_buf())
        };
        // Lexical normalization (the report folder may not exist yet).
        let mut out = PathBuf::new();
        for c in p.components() {
            match c {
                Component::CurDir => {}
                Component::ParentDir => {
                    out.pop();
                }
                other => out.push(other.as_os_str()),
            }
        }
        out
    };
    let (b, t) = (abs(base), abs(target));
    match t.strip_prefix(&b) {
        Ok(rel) => rel
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect::<Vec<_>>()
            .join("/"),
        Err(_) => t.to_string_lossy().into_owned(),
    }
}

/// Percent-encode a relative link for an `href` (everything but unreserved
/// characters and '/').
pub fn href(link: &str) -> String {
    let mut out = String::with_capacity(link.len());
    for b in link.bytes() {
        if b.is_ascii_alphanumeric() || b"-._~/".contains(&b) {
            out.push(b as char);
        } else {
            let _ = write!(out, "%{b:02X}");
        }
    }
    // A link must stay relative: a leading '/' means a path outside the
    // index folder, kept as a file URL.
    if out.starts_with('/') {
        format!("file://{out}")
    } else {
        out
    }
}

/// An exclusive lock on `path`, released on drop.
struct IndexLock {
    _file: File,
    #[cfg(not(unix))]
    path: PathBuf,
}

impl IndexLock {
    fn acquire(path: &Path) -> Result<Self, ReportError> {
        let start = Instant::now();
        let lock_err = |message: String| ReportError::Lock {
            path: path.to_path_buf(),
            message,
        };
        #[cfg(unix)]
        {
            use std::os::fd::AsRawFd;
            let file = std::fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .open(path)
                .map_err(|e| io_err(path, e))?;
            loop {
                // SAFETY: flock only reads the descriptor, which `file` keeps
                // open for the lifetime of the lock.
                let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
                if rc == 0 {
                    return Ok(Self { _file: file });
                }
                let e = std::io::Error::last_os_error();
                if e.raw_os_error() != Some(libc::EWOULDBLOCK)
                    && e.kind() != std::io::ErrorKind::Interrupted
                {
                    return Err(lock_err(e.to_string()));
                }
                if start.elapsed() > LOCK_TIMEOUT {
                    return Err(lock_err(format!(
                        "held by another writer for over {} s",
                        LOCK_TIMEOUT.as_secs()
                    )));
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        #[cfg(not(unix))]
        {
            loop {
                match std::fs::OpenOptions::new()
                    .write(true)
                    .create_new(true)
                    .open(path)
                {
                    Ok(file) => {
                        return Ok(Self {
                            _file: file,
                            path: path.to_path_buf(),
                        });
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                        if start.elapsed() > LOCK_TIMEOUT {
                            return Err(lock_err(format!(
                                "{} exists for over {} s; remove it if no report is being written",
                                path.display(),
                                LOCK_TIMEOUT.as_secs()
                            )));
                        }
                        std::thread::sleep(Duration::from_millis(5));
                    }
                    Err(e) => return Err(io_err(path, e)),
                }
            }
        }
    }
}

#[cfg(not(unix))]
impl Drop for IndexLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// The rows of `index.csv` (none when it does not exist).
pub fn read_index(dir: &Path) -> Result<Vec<IndexEntry>, ReportError> {
    let path = dir.join("index.csv");
    if !path.exists() {
        return Ok(Vec::new());
    }
    let mut r = csv::Reader::from_path(&path).map_err(|e| ReportError::Csv {
        path: path.clone(),
        message: e.to_string(),
    })?;
    r.deserialize()
        .map(|row| {
            row.map_err(|e| ReportError::Csv {
                path: path.clone(),
                message: e.to_string(),
            })
        })
        .collect()
}

/// Add (or replace, by report link) `entry` in the index of `dir`; returns
/// the path of `index.html`.
pub fn update_index(dir: &Path, entry: &IndexEntry) -> Result<PathBuf, ReportError> {
    std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    let _lock = IndexLock::acquire(&dir.join("index.lock"))?;
    let mut rows = read_index(dir)?;
    rows.retain(|r| r.report != entry.report);
    rows.push(entry.clone());
    let csv_path = dir.join("index.csv");
    let mut w = csv::Writer::from_writer(Vec::new());
    let csv_err = |e: String| ReportError::Csv {
        path: csv_path.clone(),
        message: e,
    };
    w.write_record(INDEX_HEADER)
        .map_err(|e| csv_err(e.to_string()))?;
    for r in &rows {
        // Part ids are anyone's text: no control characters, no formula a
        // spreadsheet would run (`=HYPERLINK(…)`).
        let part = crate::textsafe::csv_cell(&r.part_id);
        w.write_record([
            part.as_str(),
            r.time_utc.as_str(),
            r.verdict.as_str(),
            &r.defect_count.to_string(),
            r.report.as_str(),
            r.golden_version.as_str(),
            r.classes.as_str(),
            r.thumbnail.as_str(),
        ])
        .map_err(|e| csv_err(e.to_string()))?;
    }
    let bytes = w.into_inner().map_err(|e| csv_err(e.to_string()))?;
    write_atomic(&csv_path, &bytes)?;
    let html_path = dir.join("index.html");
    write_atomic(&html_path, index_html(&rows).as_bytes())?;
    Ok(html_path)
}

/// The index page: newest first, with the whole-part thumbnail, the
/// golden version, and filters by verdict and class (radio buttons and
/// CSS `:has()`, no script: the page's policy allows none).
pub fn index_html(rows: &[IndexEntry]) -> String {
    let mut sorted: Vec<&IndexEntry> = rows.iter().collect();
    sorted.sort_by(|a, b| b.time_utc.cmp(&a.time_utc));
    let fails = rows.iter().filter(|r| r.verdict != "pass").count();
    let mut classes: Vec<&str> = rows
        .iter()
        .flat_map(|r| r.classes.split_whitespace())
        .collect();
    classes.sort_unstable();
    classes.dedup();
    // Class names come from defects.csv: only [a-z0-9-] reach CSS.
    let css_name = |c: &str| -> String {
        c.chars()
            .map(|ch| {
                if ch.is_ascii_alphanumeric() || ch == '-' {
                    ch.to_ascii_lowercase()
                } else {
                    '_'
                }
            })
            .collect()
    };
    let mut filter_css = String::from(
        "body:has(#f-pass:checked) tbody tr:not(.ok){display:none}\
body:has(#f-fail:checked) tbody tr.ok{display:none}\
.filters label{margin-right:14px} img.idx{width:64px;height:64px;image-rendering:pixelated}",
    );
    for c in &classes {
        let n = css_name(c);
        let _ = write!(
            filter_css,
            "body:has(#c-{n}:checked) tbody tr:not(.c-{n}){{display:none}}"
        );
    }
    let mut o = String::new();
    let _ = write!(
        o,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>abtf-inspect reports</title>\
<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src 'self'; style-src 'unsafe-inline'\">\
<style>{}{filter_css}</style></head><body><header class=\"banner neutral\"><div class=\"verdict\">Reports</div><div>{} reports, {} not passed</div></header><main><section>",
        super::html::STYLE_CSS,
        rows.len(),
        fails
    );
    o.push_str("<form class=\"filters\"><b>Show</b> <label><input type=\"radio\" name=\"v\" id=\"f-all\" checked> all</label><label><input type=\"radio\" name=\"v\" id=\"f-pass\"> passed</label><label><input type=\"radio\" name=\"v\" id=\"f-fail\"> not passed</label>");
    if !classes.is_empty() {
        o.push_str(" <b>Class</b> <label><input type=\"radio\" name=\"c\" id=\"c-any\" checked> any</label>");
        for c in &classes {
            let _ = write!(
                o,
                "<label><input type=\"radio\" name=\"c\" id=\"c-{}\"> {}</label>",
                css_name(c),
                esc(c)
            );
        }
    }
    o.push_str("</form><table class=\"grid\"><thead><tr><th>part</th><th>time (UTC)</th><th>verdict</th><th>defects</th><th>golden version</th><th>report</th></tr></thead><tbody>");
    for r in sorted {
        let ok = r.verdict == "pass";
        let mut class = String::from(if ok { "ok" } else { "failed" });
        for c in r.classes.split_whitespace() {
            let _ = write!(class, " c-{}", css_name(c));
        }
        let thumb = if r.thumbnail.is_empty() {
            String::new()
        } else {
            format!(
                "<img class=\"idx\" src=\"{}\" alt=\"whole part\"> ",
                esc(&href(&r.thumbnail))
            )
        };
        let defects = if r.classes.is_empty() {
            r.defect_count.to_string()
        } else {
            format!(
                "{} <span class=\"muted\">({})</span>",
                r.defect_count,
                esc(&r.classes)
            )
        };
        let _ = write!(
            o,
            "<tr class=\"{class}\"><td>{thumb}{}</td><td>{}</td><td>{}</td><td>{defects}</td><td><code>{}</code></td><td><a href=\"{}\">open</a></td></tr>",
            esc(&r.part_id),
            esc(&r.time_utc),
            esc(&r.verdict.to_uppercase()),
            esc(crate::golden::audit::short_version(&r.golden_version)),
            esc(&href(&r.report))
        );
    }
    o.push_str("</tbody></table><p class=\"muted\">The same list as CSV: <a href=\"index.csv\">index.csv</a>.</p></section></main></body></html>\n");
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn links_are_relative_inside_and_encoded() {
        let base = Path::new("/r");
        assert_eq!(
            relative_link(base, Path::new("/r/a b/index.html")),
            "a b/index.html"
        );
        assert_eq!(
            relative_link(base, Path::new("/r/./x/../y/index.html")),
            "y/index.html"
        );
        assert_eq!(
            relative_link(base, Path::new("/elsewhere/i.html")),
            "/elsewhere/i.html"
        );
        assert_eq!(href("a b/<x>.html"), "a%20b/%3Cx%3E.html");
        assert_eq!(href("/elsewhere/i.html"), "file:///elsewhere/i.html");
        assert_eq!(href("\"onload=x"), "%22onload%3Dx");
    }

    #[test]
    fn index_page_escapes_part_ids() {
        let rows = vec![IndexEntry {
            part_id: "<script>alert(1)</script>".into(),
            time_utc: "2026-12-13T00:00:00Z".into(),
            verdict: "fail".into(),
            defect_count: 2,
            report: "x/index.html".into(),
            golden_version: "0123456789abcdef".into(),
            classes: "dent sc<r>atch".into(),
            thumbnail: "x/img/anomaly.png".into(),
        }];
        let page = index_html(&rows);
        assert!(!page.contains("<script>alert"), "{page}");
        assert!(page.contains("&lt;script&gt;alert(1)&lt;/script&gt;"));
        // Version, thumbnail and the filters; class names reach CSS
        // sanitized, the page escaped.
        assert!(page.contains("<code>01234567</code>"), "{page}");
        assert!(page.contains("src=\"x/img/anomaly.png\""));
        assert!(page.contains("id=\"f-fail\"") && page.contains("id=\"c-dent\""));
        assert!(page.contains("c-sc_r_atch") && !page.contains("sc<r>atch"));
    }

    #[test]
    fn an_index_of_an_older_build_reads_with_empty_new_columns() {
        let dir = tempfile::tempdir().expect("temp dir");
        std::fs::write(
            dir.path().join("index.csv"),
            "part_id,time_utc,verdict,defect_count,report\nP,2026-12-13T00:00:00Z,pass,0,r/index.html\n",
        )
        .expect("old index");
        let rows = read_index(dir.path()).expect("read");
        assert_eq!(rows.len(), 1);
        assert!(rows[0].golden_version.is_empty() && rows[0].thumbnail.is_empty());
    }

    #[test]
    fn concurrent_updates_keep_every_row() {
        let dir = tempfile::tempdir().expect("temp dir");
        std::thread::scope(|s| {
            for k in 0..8 {
                let d = dir.path();
                s.spawn(move || {
                    let e = IndexEntry {
                        part_id: format!("P-{k}"),
                        time_utc: format!("2026-12-13T00:00:0{k}Z"),
                        verdict: if k % 2 == 0 { "pass" } else { "fail" }.into(),
                        defect_count: k,
                        report: format!("r{k}/index.html"),
                        ..IndexEntry::default()
                    };
                    update_index(d, &e).expect("update");
                });
            }
        });
        let rows = read_index(dir.path()).expect("read");
        assert_eq!(rows.len(), 8, "rows: {rows:?}");
        for k in 0..8 {
            assert!(
                rows.iter().any(|r| r.part_id == format!("P-{k}")),
                "P-{k} missing"
            );
        }
        // Replacing by link keeps one row per report.
        let mut e = rows[0].clone();
        e.verdict = "fail".into();
        update_index(dir.path(), &e).expect("update");
        assert_eq!(read_index(dir.path()).expect("read").len(), 8);
    }
}
