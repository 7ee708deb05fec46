//! Golden model integrity: a version that names the model's content, and an
//! append-only audit log of who added or removed which part, when, with
//! what verdict at the time and why (`docs/golden-format.md`, "Version and
//! audit log").
//!
//! Why: a part added to the model is no longer judged, it *is* the
//! standard. A defect taught to the model passes from then on, so every
//! change must be visible (the version in every result and history row) and
//! explained (the log). The log lives in `audit.csv` inside the model
//! folder, and is carried into every new build of the same folder by the
//! builder (the whole folder is swapped in at once, the log with it), so it
//! is never a mixture of two builds and only ever grows.
//!
//! The version is a content hash: FNV-1a (64 bit) over `golden.json`'s
//! bytes followed by the header checksum of every ABTF of the model (each
//! header checksum covers the file's metadata and the checksum of every
//! plane, `docs/abtf-format.md`), in a fixed file order. Reading it costs
//! the headers only. `audit.csv` is not part of it: the log describes
//! versions, it is not one.

use super::{GoldenError, io_err};
use std::path::{Path, PathBuf};

/// The audit log's file name inside a model folder.
pub const AUDIT_FILE: &str = "audit.csv";

/// The log's columns, in order (its header row).
pub const AUDIT_COLUMNS: [&str; 9] = [
    "time_utc",
    "action",
    "part_id",
    "path",
    "verdict",
    "reason",
    "by",
    "version_before",
    "version_after",
];

/// The files whose header checksums make the version, in hashing order
/// (absent optional files are skipped, and say so by their absence).
const VERSIONED_FILES: [&str; 7] = [
    super::MEAN_FILE,
    super::MEAN_LO_FILE,
    super::M2_FILE,
    super::SPREAD_FILE,
    super::COUNT_FILE,
    super::REFERENCE_FILE,
    super::COHERENT_FILE,
];

/// What a log row did to the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AuditAction {
    /// A new model: the part is one it was built from.
    Build,
    /// The part was added to an existing model.
    Extend,
    /// The part was taken out (the model rebuilt from the others).
    Remove,
    /// The model existed before it had a log: the row lists what it held.
    LogStarted,
}

impl AuditAction {
    pub fn name(self) -> &'static str {
        match self {
            AuditAction::Build => "build",
            AuditAction::Extend => "extend",
            AuditAction::Remove => "remove",
            AuditAction::LogStarted => "log-started",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "build" => AuditAction::Build,
            "extend" => AuditAction::Extend,
            "remove" => AuditAction::Remove,
            "log-started" => AuditAction::LogStarted,
            _ => return None,
        })
    }
}

/// One row of `audit.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct AuditRow {
    pub time_utc: String,
    pub action: AuditAction,
    pub part_id: String,
    pub path: String,
    /// The part's verdict against the model before the change: `pass`,
    /// `fail`, `invalid`, `unknown` (never compared), or `-` (a new model
    /// has nothing to compare with; a removal).
    pub verdict: String,
    pub reason: String,
    /// Who asked: `station`, or `cli` with the user name (`$USER`).
    pub by: String,
    /// The model's version before and after (empty: no model before).
    pub version_before: String,
    pub version_after: String,
}

/// What the caller of a build, extension or removal tells the log.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AuditNote {
    /// Per part path of this call: its verdict against the model before the
    /// change (parts not listed: `unknown` for an extension, `-` for a
    /// build).
    pub verdicts: Vec<(PathBuf, String)>,
    /// Why (required where a part did not pass; free text otherwise).
    pub reason: String,
    /// Who asked (default `cli`).
    pub by: String,
    /// A removal: the parts taken out (part id, path). The build that
    /// follows logs them instead of the parts it was built from.
    pub removed: Vec<(String, String)>,
}

impl AuditNote {
    fn verdict_of(&self, path: &str) -> Option<&str> {
        let p = Path::new(path);
        self.verdicts
            .iter()
            .find(|(q, _)| {
                q == p
                    || std::fs::canonicalize(q)
                        .ok()
                        .is_some_and(|c| c == p || Some(c) == std::fs::canonicalize(p).ok())
            })
            .map(|(_, v)| v.as_str())
    }
}

/// FNV-1a, 64 bit (a content fingerprint, not a defence against forgery).
struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    fn feed(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= b as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
}

/// The version of the model in `dir`: 16 hex digits (see the module docs).
pub fn version_of(dir: &Path) -> Result<String, GoldenError> {
    let info = dir.join(super::INFO_FILE);
    let json = std::fs::read(&info).map_err(|e| io_err(&info, e))?;
    let mut h = Fnv::new();
    h.feed(&json);
    for name in VERSIONED_FILES {
        let path = dir.join(name);
        if !path.exists() {
            h.feed(b"-");
            continue;
        }
        let r = crate::abtf::AbtfReader::open(&path)?;
        h.feed(name.as_bytes());
        h.feed(&r.header_crc().to_le_bytes());
    }
    Ok(format!("{:016x}", h.0))
}

/// A version as people see it (the first 8 hex digits; enough to tell
/// versions of one model apart).
pub fn short_version(v: &str) -> &str {
    v.get(..8).unwrap_or(v)
}

/// Read and check `dir/audit.csv`; a model without one has an empty log.
/// Errors name the file and the line.
pub fn read_audit(dir: &Path) -> Result<Vec<AuditRow>, GoldenError> {
    let path = dir.join(AUDIT_FILE);
    if !path.exists() {
        return Ok(Vec::new());
    }
    let bad = |line: usize, what: String| GoldenError::InvalidModel {
        path: path.clone(),
        message: format!("line {line}: {what}"),
    };
    let mut rd = csv::ReaderBuilder::new()
        .has_headers(true)
        .flexible(false)
        .from_path(&path)
        .map_err(|e| bad(1, e.to_string()))?;
    let header = rd.headers().map_err(|e| bad(1, e.to_string()))?.clone();
    let got: Vec<&str> = header.iter().collect();
    if got != AUDIT_COLUMNS {
        return Err(bad(
            1,
            format!(
                "header is {:?}, expected {}",
                got.join(","),
                AUDIT_COLUMNS.join(",")
            ),
        ));
    }
    let mut rows = Vec::new();
    for (i, rec) in rd.records().enumerate() {
        let line = i + 2;
        let rec = rec.map_err(|e| bad(line, e.to_string()))?;
        let f = |k: usize| rec.get(k).unwrap_or("").to_string();
        let action = AuditAction::parse(&f(1))
            .ok_or_else(|| bad(line, format!("unknown action {:?}", f(1))))?;
        if chrono::DateTime::parse_from_rfc3339(&f(0)).is_err() {
            return Err(bad(line, format!("time {:?} is not RFC 3339", f(0))));
        }
        rows.push(AuditRow {
            time_utc: f(0),
            action,
            part_id: f(2),
            path: f(3),
            verdict: f(4),
            reason: f(5),
            by: f(6),
            version_before: f(7),
            version_after: f(8),
        });
    }
    Ok(rows)
}

fn write_rows(path: &Path, rows: &[AuditRow]) -> Result<(), GoldenError> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let csv_err = |e: csv::Error| GoldenError::Options(format!("audit.csv: {e}"));
    w.write_record(AUDIT_COLUMNS).map_err(csv_err)?;
    for r in rows {
        w.write_record([
            r.time_utc.as_str(),
            r.action.name(),
            &r.part_id,
            &r.path,
            &r.verdict,
            &r.reason,
            &r.by,
            &r.version_before,
            &r.version_after,
        ])
        .map_err(csv_err)?;
    }
    let bytes = w
        .into_inner()
        .map_err(|e| GoldenError::Options(format!("audit.csv: {e}")))?;
    let mut f = std::fs::File::create(path).map_err(|e| io_err(path, e))?;
    std::io::Write::write_all(&mut f, &bytes).map_err(|e| io_err(path, e))?;
    f.sync_all().map_err(|e| io_err(path, e))
}

/// Who runs this process, for the log's `by` column of the command line.
pub fn cli_user() -> String {
    match std::env::var("USER").or_else(|_| std::env::var("LOGNAME")) {
        Ok(u) if !u.trim().is_empty() => format!("cli ({})", u.trim()),
        _ => "cli".to_string(),
    }
}

/// Write the new model's log into `tmp` (the folder about to be swapped in
/// at `target`): the old log of `target` (a golden model there), then a
/// row per part of this call. `prior_parts` lists what a model without a
/// log held (one `log-started` row). Called by the builder after
/// `golden.json` is in `tmp`, before the swap.
pub(crate) fn write_log(
    target: &Path,
    tmp: &Path,
    note: &AuditNote,
    extending: bool,
    new_parts: &[super::GoldenPart],
    now: &str,
) -> Result<(), GoldenError> {
    let is_model = target.join(super::INFO_FILE).is_file();
    let mut rows = if is_model {
        read_audit(target)?
    } else {
        Vec::new()
    };
    let before = if is_model {
        version_of(target).unwrap_or_default()
    } else {
        String::new()
    };
    let after = version_of(tmp)?;
    if is_model && rows.is_empty() {
        let held = super::model::read_info(target)
            .map(|i| {
                i.parts
                    .iter()
                    .map(|p| p.part_id.clone())
                    .collect::<Vec<_>>()
                    .join(" ")
            })
            .unwrap_or_default();
        rows.push(AuditRow {
            time_utc: now.to_string(),
            action: AuditAction::LogStarted,
            part_id: String::new(),
            path: String::new(),
            verdict: "-".into(),
            reason: format!("model made before its audit log; it held: {held}"),
            by: String::new(),
            version_before: String::new(),
            version_after: before.clone(),
        });
    }
    let by = if note.by.is_empty() {
        cli_user()
    } else {
        note.by.clone()
    };
    if !note.removed.is_empty() {
        for (id, path) in &note.removed {
            rows.push(AuditRow {
                time_utc: now.to_string(),
                action: AuditAction::Remove,
                part_id: id.clone(),
                path: path.clone(),
                verdict: "-".into(),
                reason: note.reason.clone(),
                by: by.clone(),
                version_before: before.clone(),
                version_after: after.clone(),
            });
        }
    } else {
        for p in new_parts {
            let verdict = note
                .verdict_of(&p.path)
                .map(str::to_string)
                .unwrap_or_else(|| if extending { "unknown" } else { "-" }.to_string());
            rows.push(AuditRow {
                time_utc: now.to_string(),
                action: if extending {
                    AuditAction::Extend
                } else {
                    AuditAction::Build
                },
                part_id: p.part_id.clone(),
                path: p.path.clone(),
                verdict,
                reason: note.reason.clone(),
                by: by.clone(),
                version_before: before.clone(),
                version_after: after.clone(),
            });
        }
    }
    write_rows(&tmp.join(AUDIT_FILE), &rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_round_trip_and_unknown_ones_are_refused() {
        for a in [
            AuditAction::Build,
            AuditAction::Extend,
            AuditAction::Remove,
            AuditAction::LogStarted,
        ] {
            assert_eq!(AuditAction::parse(a.name()), Some(a));
        }
        assert_eq!(AuditAction::parse("poison"), None);
    }

    #[test]
    fn a_damaged_log_is_refused_naming_file_and_line() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join(AUDIT_FILE), "time_utc,action\n").unwrap();
        let e = read_audit(d.path()).unwrap_err().to_string();
        assert!(e.contains("audit.csv") && e.contains("line 1"), "{e}");
        let ok_row = "2026-12-22T09:00:00Z,extend,P-1,/x/P-1.abtf,pass,,station,a,b";
        std::fs::write(
            d.path().join(AUDIT_FILE),
            format!(
                "{}\n{ok_row}\n2026-12-22T09:00:00Z,poison,P,/x,pass,,s,a,b\n",
                AUDIT_COLUMNS.join(",")
            ),
        )
        .unwrap();
        let e = read_audit(d.path()).unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("poison"), "{e}");
        std::fs::write(
            d.path().join(AUDIT_FILE),
            format!("{}\n{ok_row}\n", AUDIT_COLUMNS.join(",")),
        )
        .unwrap();
        let rows = read_audit(d.path()).unwrap();
        assert_eq!(rows.len(), 1);
        assert_eq!(rows[0].verdict, "pass");
        assert_eq!(rows[0].action, AuditAction::Extend);
    }

    #[test]
    fn short_version_is_a_prefix() {
        assert_eq!(short_version("0123456789abcdef"), "01234567");
        assert_eq!(short_version("abc"), "abc");
    }
}
