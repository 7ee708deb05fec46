//! Inspection history: one row per inspected part, in an embedded SQLite
//! database in the reports folder (`reports/history.sqlite` by default).
//!
//! Why SQLite: the station and later tools (the `history` command, a line
//! PC's archiver) read and write the same file, possibly at once, and a crash
//! must never lose a row that was reported as recorded. Every write is one
//! transaction, committed before the call returns, and the journal is WAL so
//! readers do not block the station. A busy database is waited for
//! ([`BUSY_TIMEOUT`], SQLite's busy handler retrying with backoff), then
//! reported as [`HistoryError::Locked`]; a file that is not a database is
//! [`HistoryError::Corrupt`]. Both name the file, and neither is fatal to
//! the station. Nothing is lost silently either: [`record_durably`] and
//! [`set_report_path_durably`] append what they could not write to a
//! journal beside the database ([`journal_path`], one JSON line each,
//! synced), which the next [`History::open`] replays (idempotently: a row
//! already there is not inserted twice).

use rusqlite::{Connection, OpenFlags, params};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The database's file name inside the reports folder.
pub const DB_FILE: &str = "history.sqlite";

/// How long a write waits for another writer before giving up.
pub const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

/// The journal of writes that could not reach the database at `db`:
/// `history.sqlite.pending.jsonl` beside it.
pub fn journal_path(db: &Path) -> PathBuf {
    let mut name = db.file_name().unwrap_or_default().to_os_string();
    name.push(".pending.jsonl");
    db.with_file_name(name)
}

/// One journaled write.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum JournalEntry {
    Record {
        part_id: String,
        time_utc: String,
        profile: String,
        golden: String,
        verdict: String,
        defect_count: u32,
        report_path: String,
        compare_dir: String,
        /// The golden model's version (absent in journals of older builds).
        #[serde(default)]
        golden_version: String,
    },
    /// The report path of the inspection of `compare_dir`.
    ReportPath {
        compare_dir: String,
        report_path: String,
    },
}

fn append_journal(db: &Path, entry: &JournalEntry) -> Result<PathBuf, HistoryError> {
    let path = journal_path(db);
    let io = |source| HistoryError::Io {
        path: path.clone(),
        source,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let mut line = serde_json::to_string(entry).map_err(|e| io(std::io::Error::other(e)))?;
    line.push('\n');
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(io)?;
    f.write_all(line.as_bytes()).map_err(io)?;
    f.sync_all().map_err(io)?;
    Ok(path)
}

/// Where a durable write went.
#[derive(Debug)]
pub enum Recorded {
    /// In the database (the row id, for a record).
    Stored(Option<i64>),
    /// The database could not be written (`error`): the write is in the
    /// journal, replayed by the next [`History::open`].
    Journaled {
        error: HistoryError,
        journal: PathBuf,
    },
}

/// Record an inspection in the database at `db`, or, when that fails
/// (busy past [`BUSY_TIMEOUT`], unreadable), in its journal. `Err` only
/// when the journal cannot be written either.
pub fn record_durably(db: &Path, r: &HistoryRecord) -> Result<Recorded, HistoryError> {
    record_durably_with(db, r, BUSY_TIMEOUT)
}

fn record_durably_with(
    db: &Path,
    r: &HistoryRecord,
    busy: Duration,
) -> Result<Recorded, HistoryError> {
    match History::open_with_timeout(db, busy).and_then(|mut h| h.record(r)) {
        Ok(id) => Ok(Recorded::Stored(Some(id))),
        Err(error) => {
            let journal = append_journal(
                db,
                &JournalEntry::Record {
                    part_id: r.part_id.clone(),
                    time_utc: r.time_utc.clone(),
                    profile: r.profile.clone(),
                    golden: r.golden.clone(),
                    verdict: r.verdict.clone(),
                    defect_count: r.defect_count,
                    report_path: r.report_path.clone(),
                    compare_dir: r.compare_dir.clone(),
                    golden_version: r.golden_version.clone(),
                },
            )?;
            Ok(Recorded::Journaled { error, journal })
        }
    }
}

/// Note the report of the inspection of `compare_dir` (row `id` when it was
/// stored), in the database or else in the journal.
pub fn set_report_path_durably(
    db: &Path,
    id: Option<i64>,
    compare_dir: &str,
    report_path: &str,
) -> Result<Recorded, HistoryError> {
    set_report_path_durably_with(db, id, compare_dir, report_path, BUSY_TIMEOUT)
}

fn set_report_path_durably_with(
    db: &Path,
    id: Option<i64>,
    compare_dir: &str,
    report_path: &str,
    busy: Duration,
) -> Result<Recorded, HistoryError> {
    let stored = match id {
        Some(id) => History::open_with_timeout(db, busy)
            .and_then(|mut h| h.set_report_path(id, report_path)),
        // Its record is in the journal: so goes this, after it.
        None => Err(HistoryError::Sql {
            path: db.to_path_buf(),
            message: "the inspection itself is still in the journal".into(),
        }),
    };
    match stored {
        Ok(()) => Ok(Recorded::Stored(None)),
        Err(error) => {
            let journal = append_journal(
                db,
                &JournalEntry::ReportPath {
                    compare_dir: compare_dir.to_string(),
                    report_path: report_path.to_string(),
                },
            )?;
            Ok(Recorded::Journaled { error, journal })
        }
    }
}

/// The default database: `reports/history.sqlite`.
pub fn default_db_path() -> PathBuf {
    PathBuf::from("reports").join(DB_FILE)
}

/// Command-line arguments of `abtf-inspect history`.
#[derive(clap::Args, Debug, Clone)]
pub struct HistoryArgs {
    /// Write the whole history as CSV to standard output.
    #[arg(long)]
    pub csv: bool,
    /// The history database (default: reports/history.sqlite).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Only rows whose part id, verdict, profile, golden model or golden
    /// version contain this.
    #[arg(long)]
    pub filter: Option<String>,
}

/// Why the history could not be read or written; names the database file.
#[derive(Debug, thiserror::Error)]
pub enum HistoryError {
    #[error("{path}: history database is locked by another program (busy for {waited_ms} ms)")]
    Locked { path: PathBuf, waited_ms: u128 },
    #[error("{path}: not a valid history database ({message}); move it aside to start a new one")]
    Corrupt { path: PathBuf, message: String },
    #[error("{path}: no history database here")]
    NotFound { path: PathBuf },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: history database error: {message}")]
    Sql { path: PathBuf, message: String },
}

/// One inspection as recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct HistoryRecord {
    /// Row id (0 for a record not yet stored).
    pub id: i64,
    pub part_id: String,
    /// RFC 3339, UTC, seconds.
    pub time_utc: String,
    pub profile: String,
    /// The golden model folder.
    pub golden: String,
    /// "pass" or "fail".
    pub verdict: String,
    pub defect_count: u32,
    /// The exported report's `index.html`; empty until exported.
    pub report_path: String,
    /// The compare results folder.
    pub compare_dir: String,
    /// The golden model's version the verdict was made against
    /// (`golden::audit`, a content hash); empty in rows of older builds.
    pub golden_version: String,
}

/// Which rows to list.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HistoryFilter {
    /// Case-insensitive substring of part id, verdict, profile or golden
    /// model; empty matches everything.
    pub text: String,
    /// At most this many rows, newest first; 0 = all.
    pub limit: usize,
}

impl HistoryFilter {
    /// Whether `r` passes the filter (the same rule the SQL query applies).
    pub fn matches(&self, r: &HistoryRecord) -> bool {
        let t = self.text.trim().to_lowercase();
        t.is_empty()
            || [
                &r.part_id,
                &r.verdict,
                &r.profile,
                &r.golden,
                &r.golden_version,
            ]
            .iter()
            .any(|f| f.to_lowercase().contains(&t))
    }
}

/// An open history database.
pub struct History {
    conn: Connection,
    path: PathBuf,
}

const SCHEMA: &str = "CREATE TABLE IF NOT EXISTS inspections (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    part_id TEXT NOT NULL,
    time_utc TEXT NOT NULL,
    profile TEXT NOT NULL,
    golden TEXT NOT NULL,
    verdict TEXT NOT NULL,
    defect_count INTEGER NOT NULL,
    report_path TEXT NOT NULL DEFAULT '',
    compare_dir TEXT NOT NULL DEFAULT ''
);
CREATE INDEX IF NOT EXISTS inspections_time ON inspections(time_utc);";

/// Columns added after the first schema, each with its definition: added to
/// an older database when it is opened for writing, read as empty from an
/// older database opened read-only.
const ADDED_COLUMNS: [(&str, &str); 1] = [("golden_version", "TEXT NOT NULL DEFAULT ''")];

fn map_err(path: &Path, e: rusqlite::Error) -> HistoryError {
    use rusqlite::ErrorCode;
    if let rusqlite::Error::SqliteFailure(f, msg) = &e {
        match f.code {
            ErrorCode::DatabaseBusy | ErrorCode::DatabaseLocked => {
                return HistoryError::Locked {
                    path: path.to_path_buf(),
                    waited_ms: BUSY_TIMEOUT.as_millis(),
                };
            }
            ErrorCode::NotADatabase | ErrorCode::DatabaseCorrupt => {
                return HistoryError::Corrupt {
                    path: path.to_path_buf(),
                    message: msg.clone().unwrap_or_else(|| f.to_string()),
                };
            }
            _ => {}
        }
    }
    HistoryError::Sql {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

impl History {
    /// Open (creating folder, file and table when missing) the database at
    /// `path` for reading and writing.
    /// A journal left by writes that failed is replayed (best effort: what
    /// cannot be replayed now stays for the next open).
    pub fn open(path: &Path) -> Result<History, HistoryError> {
        Self::open_with_timeout(path, BUSY_TIMEOUT)
    }

    /// [`History::open`] waiting at most `busy` for another writer.
    pub fn open_with_timeout(path: &Path, busy: Duration) -> Result<History, HistoryError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| HistoryError::Io {
                path: dir.to_path_buf(),
                source,
            })?;
        }
        let conn = Connection::open(path).map_err(|e| map_err(path, e))?;
        let mut h = History {
            conn,
            path: path.to_path_buf(),
        };
        h.prepare(true, busy)?;
        let _ = h.replay_journal();
        Ok(h)
    }

    /// Apply the journal's writes (moved aside first, so that a writer
    /// appending meanwhile starts a new journal) in one transaction; a
    /// record already in the table is not inserted again. Returns how many
    /// entries were applied.
    pub fn replay_journal(&mut self) -> Result<usize, HistoryError> {
        let journal = journal_path(&self.path);
        let io = |path: &Path, source| HistoryError::Io {
            path: path.to_path_buf(),
            source,
        };
        if journal.is_file() {
            let aside = crate::fsutil::temp_sibling(&journal);
            std::fs::rename(&journal, &aside).map_err(|e| io(&journal, e))?;
        }
        // Ours and those of replays that did not finish (any process).
        let name = journal
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let prefix = format!(".{name}.tmp-");
        let dir = crate::fsutil::parent_of(&journal);
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| io(dir, e))?
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            .map(|e| e.path())
            .collect();
        files.sort();
        let mut applied = 0;
        for file in files {
            let text = crate::fsutil::read_bounded(&file, 64 << 20).map_err(|e| io(&file, e))?;
            let text = String::from_utf8_lossy(&text);
            let path = self.path.clone();
            let e = |e| map_err(&path, e);
            let tx = self.conn.transaction().map_err(e)?;
            for line in text.lines().filter(|l| !l.trim().is_empty()) {
                // A torn last line (a crash while appending) is skipped.
                let Ok(entry) = serde_json::from_str::<JournalEntry>(line) else {
                    continue;
                };
                match entry {
                    JournalEntry::Record {
                        part_id,
                        time_utc,
                        profile,
                        golden,
                        verdict,
                        defect_count,
                        report_path,
                        compare_dir,
                        golden_version,
                    } => {
                        let exists: i64 = tx
                            .query_row(
                                "SELECT COUNT(*) FROM inspections WHERE part_id = ?1 AND time_utc = ?2 AND compare_dir = ?3",
                                params![part_id, time_utc, compare_dir],
                                |r| r.get(0),
                            )
                            .map_err(e)?;
                        if exists == 0 {
                            tx.execute(
                                "INSERT INTO inspections (part_id, time_utc, profile, golden, verdict, defect_count, report_path, compare_dir, golden_version)
                                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
                                params![part_id, time_utc, profile, golden, verdict, defect_count, report_path, compare_dir, golden_version],
                            )
                            .map_err(e)?;
                        }
                    }
                    JournalEntry::ReportPath {
                        compare_dir,
                        report_path,
                    } => {
                        tx.execute(
                            "UPDATE inspections SET report_path = ?1 WHERE compare_dir = ?2",
                            params![report_path, compare_dir],
                        )
                        .map_err(e)?;
                    }
                }
                applied += 1;
            }
            tx.commit().map_err(e)?;
            std::fs::remove_file(&file).map_err(|e| io(&file, e))?;
        }
        Ok(applied)
    }

    /// Open an existing database read-only (the `history` command).
    pub fn open_existing(path: &Path) -> Result<History, HistoryError> {
        if !path.is_file() {
            return Err(HistoryError::NotFound {
                path: path.to_path_buf(),
            });
        }
        let conn = Connection::open_with_flags(path, OpenFlags::SQLITE_OPEN_READ_ONLY)
            .map_err(|e| map_err(path, e))?;
        let h = History {
            conn,
            path: path.to_path_buf(),
        };
        h.prepare(false, BUSY_TIMEOUT)?;
        Ok(h)
    }

    fn prepare(&self, write: bool, busy: Duration) -> Result<(), HistoryError> {
        let e = |e| map_err(&self.path, e);
        self.conn.busy_timeout(busy).map_err(e)?;
        // Reading the schema is what detects a file that is not a database.
        let _: i64 = self
            .conn
            .query_row("PRAGMA schema_version", [], |r| r.get(0))
            .map_err(e)?;
        if write {
            // WAL: readers never block the station's writes, and a crash
            // loses nothing that was committed.
            let _: String = self
                .conn
                .query_row("PRAGMA journal_mode=WAL", [], |r| r.get(0))
                .map_err(e)?;
            self.conn.execute_batch(SCHEMA).map_err(e)?;
            for (name, def) in ADDED_COLUMNS {
                if !self.has_column(name)? {
                    self.conn
                        .execute_batch(&format!("ALTER TABLE inspections ADD COLUMN {name} {def}"))
                        .map_err(e)?;
                }
            }
        }
        Ok(())
    }

    /// Whether the inspections table has column `name` (older databases
    /// lack the ones in [`ADDED_COLUMNS`]).
    fn has_column(&self, name: &str) -> Result<bool, HistoryError> {
        let e = |e| map_err(&self.path, e);
        let mut stmt = self
            .conn
            .prepare("SELECT name FROM pragma_table_info('inspections')")
            .map_err(e)?;
        let names = stmt
            .query_map([], |r| r.get::<_, String>(0))
            .map_err(e)?
            .collect::<Result<Vec<_>, _>>()
            .map_err(e)?;
        Ok(names.iter().any(|n| n == name))
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Record an inspection in one transaction; returns its row id.
    pub fn record(&mut self, r: &HistoryRecord) -> Result<i64, HistoryError> {
        let path = self.path.clone();
        let e = |e| map_err(&path, e);
        let tx = self.conn.transaction().map_err(e)?;
        tx.execute(
            "INSERT INTO inspections (part_id, time_utc, profile, golden, verdict, defect_count, report_path, compare_dir, golden_version)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
            params![
                r.part_id,
                r.time_utc,
                r.profile,
                r.golden,
                r.verdict,
                r.defect_count,
                r.report_path,
                r.compare_dir,
                r.golden_version
            ],
        )
        .map_err(e)?;
        let id = tx.last_insert_rowid();
        tx.commit().map_err(e)?;
        Ok(id)
    }

    /// Set the report path of row `id` (after an export), in one transaction.
    pub fn set_report_path(&mut self, id: i64, report_path: &str) -> Result<(), HistoryError> {
        let path = self.path.clone();
        let e = |e| map_err(&path, e);
        let tx = self.conn.transaction().map_err(e)?;
        let n = tx
            .execute(
                "UPDATE inspections SET report_path = ?1 WHERE id = ?2",
                params![report_path, id],
            )
            .map_err(e)?;
        if n != 1 {
            return Err(HistoryError::Sql {
                path: self.path.clone(),
                message: format!("no inspection with id {id}"),
            });
        }
        tx.commit().map_err(e)?;
        Ok(())
    }

    /// Rows passing `filter`, newest first.
    pub fn list(&self, filter: &HistoryFilter) -> Result<Vec<HistoryRecord>, HistoryError> {
        let e = |e| map_err(&self.path, e);
        let pattern = format!("%{}%", escape_like(filter.text.trim()));
        let limit: i64 = if filter.limit == 0 {
            -1
        } else {
            filter.limit as i64
        };
        // An older database opened read-only has no golden_version.
        let version = if self.has_column("golden_version")? {
            "golden_version"
        } else {
            "''"
        };
        let mut stmt = self
            .conn
            .prepare(&format!(
                "SELECT id, part_id, time_utc, profile, golden, verdict, defect_count, report_path, compare_dir, {version}
                 FROM inspections
                 WHERE part_id LIKE ?1 ESCAPE '\\' OR verdict LIKE ?1 ESCAPE '\\'
                    OR profile LIKE ?1 ESCAPE '\\' OR golden LIKE ?1 ESCAPE '\\'
                    OR {version} LIKE ?1 ESCAPE '\\'
                 ORDER BY time_utc DESC, id DESC LIMIT ?2"
            ))
            .map_err(e)?;
        let rows = stmt
            .query_map(params![pattern, limit], |r| {
                Ok(HistoryRecord {
                    id: r.get(0)?,
                    part_id: r.get(1)?,
                    time_utc: r.get(2)?,
                    profile: r.get(3)?,
                    golden: r.get(4)?,
                    verdict: r.get(5)?,
                    defect_count: r.get(6)?,
                    report_path: r.get(7)?,
                    compare_dir: r.get(8)?,
                    golden_version: r.get(9)?,
                })
            })
            .map_err(e)?;
        rows.collect::<Result<Vec<_>, _>>().map_err(e)
    }
}

/// `s` with LIKE's wildcards escaped (escape character `\`).
fn escape_like(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        if matches!(c, '%' | '_' | '\\') {
            out.push('\\');
        }
        out.push(c);
    }
    out
}

/// The CSV header of [`write_csv`].
pub const CSV_HEADER: [&str; 11] = [
    "id",
    "part_id",
    "time_utc",
    "profile",
    "golden",
    "verdict",
    "defect_count",
    "report_path",
    "compare_dir",
    "golden_version",
    "golden_is_current",
];

/// The version each golden model folder has now (`None`: it cannot be
/// opened), looked up once per folder.
#[derive(Debug, Default)]
pub struct CurrentVersions(std::collections::HashMap<String, Option<String>>);

impl CurrentVersions {
    /// Whether `r` was judged against the version its golden model has now:
    /// `Some(true)` same, `Some(false)` a different one, `None` unknown (no
    /// version recorded, or the model cannot be read now).
    pub fn is_current(&mut self, r: &HistoryRecord) -> Option<bool> {
        if r.golden_version.is_empty() {
            return None;
        }
        self.now(&r.golden).map(|v| v == r.golden_version)
    }

    /// The version the golden model folder `golden` has now (`None`: it
    /// cannot be opened).
    pub fn now(&mut self, golden: &str) -> Option<&str> {
        self.0
            .entry(golden.to_string())
            .or_insert_with(|| crate::golden::audit::version_of(Path::new(golden)).ok())
            .as_deref()
    }
}

/// Write `records` as CSV (header row first).
pub fn write_csv<W: Write>(out: W, records: &[HistoryRecord]) -> Result<(), csv::Error> {
    let mut current = CurrentVersions::default();
    let mut w = csv::Writer::from_writer(out);
    w.write_record(CSV_HEADER)?;
    for r in records {
        // Part ids are anyone's text: no control characters, no formula
        // a spreadsheet would run.
        w.write_record([
            r.id.to_string(),
            crate::textsafe::csv_cell(&r.part_id),
            r.time_utc.clone(),
            r.profile.clone(),
            r.golden.clone(),
            r.verdict.clone(),
            r.defect_count.to_string(),
            r.report_path.clone(),
            r.compare_dir.clone(),
            r.golden_version.clone(),
            match current.is_current(r) {
                Some(true) => "yes",
                Some(false) => "no",
                None => "",
            }
            .to_string(),
        ])?;
    }
    w.flush()?;
    Ok(())
}

/// `abtf-inspect history`: print the history (a table, or CSV with `--csv`).
/// A database that does not exist yet is an empty history (nothing was
/// inspected here): the header only, exit 0.
pub fn run_cli(args: &HistoryArgs) -> Result<(), HistoryError> {
    let path = args.db.clone().unwrap_or_else(default_db_path);
    let rows = if path.exists() {
        let h = History::open_existing(&path)?;
        let filter = HistoryFilter {
            text: args.filter.clone().unwrap_or_default(),
            limit: 0,
        };
        h.list(&filter)?
    } else {
        Vec::new()
    };
    let stdout = std::io::stdout();
    let io = |source: std::io::Error| HistoryError::Io {
        path: PathBuf::from("<stdout>"),
        source,
    };
    if args.csv {
        write_csv(stdout.lock(), &rows).map_err(|e| match e.into_kind() {
            csv::ErrorKind::Io(source) => io(source),
            other => HistoryError::Sql {
                path: path.clone(),
                message: format!("{other:?}"),
            },
        })?;
    } else {
        // Part ids are anyone's text: control characters shown escaped.
        let esc = crate::textsafe::escape_control;
        let mut current = CurrentVersions::default();
        let mut out = stdout.lock();
        writeln!(
            out,
            "{:<20} {:<20} {:<8} {:<5} {:>7}  {:<10} report",
            "time (UTC)", "part", "profile", "verd.", "defects", "golden"
        )
        .map_err(io)?;
        let mut older = 0usize;
        for r in &rows {
            let version = match (r.golden_version.as_str(), current.is_current(r)) {
                ("", _) => "-".to_string(),
                (v, Some(false)) => {
                    older += 1;
                    format!("{}*", crate::golden::audit::short_version(v))
                }
                (v, _) => crate::golden::audit::short_version(v).to_string(),
            };
            writeln!(
                out,
                "{:<20} {:<20} {:<8} {:<5} {:>7}  {:<10} {}",
                esc(&r.time_utc),
                esc(&r.part_id),
                esc(&r.profile),
                esc(&r.verdict.to_uppercase()),
                r.defect_count,
                version,
                if r.report_path.is_empty() {
                    "-".to_string()
                } else {
                    esc(&r.report_path)
                }
            )
            .map_err(io)?;
        }
        if older > 0 {
            writeln!(
                out,
                "* {older} verdict(s) made against an earlier version of their golden model (it changed since)"
            )
            .map_err(io)?;
        }
        if path.exists() {
            writeln!(out, "{} inspections in {}", rows.len(), path.display()).map_err(io)?;
        } else {
            writeln!(
                out,
                "0 inspections: no history database at {} yet",
                path.display()
            )
            .map_err(io)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(part: &str, time: &str, verdict: &str) -> HistoryRecord {
        HistoryRecord {
            id: 0,
            part_id: part.into(),
            time_utc: time.into(),
            profile: "quick".into(),
            golden: "reports/station/golden-quick".into(),
            verdict: verdict.into(),
            defect_count: u32::from(verdict == "fail"),
            report_path: String::new(),
            compare_dir: "c".into(),
            golden_version: String::new(),
        }
    }

    #[test]
    fn record_list_filter_and_report_path() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub").join(DB_FILE);
        let mut h = History::open(&path).unwrap();
        let a = h
            .record(&rec("A-1", "2026-12-13T10:00:00Z", "pass"))
            .unwrap();
        let b = h
            .record(&rec("B_2", "2026-12-13T11:00:00Z", "fail"))
            .unwrap();
        h.set_report_path(b, "reports/x/index.html").unwrap();
        let all = h.list(&HistoryFilter::default()).unwrap();
        assert_eq!(
            all.iter().map(|r| r.id).collect::<Vec<_>>(),
            vec![b, a],
            "newest first"
        );
        assert_eq!(all[0].report_path, "reports/x/index.html");
        let fails = h
            .list(&HistoryFilter {
                text: "FAIL".into(),
                limit: 0,
            })
            .unwrap();
        assert_eq!(fails.len(), 1, "filter by verdict: {fails:?}");
        // `_` is a literal, not LIKE's any-character.
        let underscore = h
            .list(&HistoryFilter {
                text: "_".into(),
                limit: 0,
            })
            .unwrap();
        assert_eq!(
            underscore.len(),
            1,
            "only B_2 holds a literal `_` (unescaped, `_` matches any row)"
        );
        let b_only = h
            .list(&HistoryFilter {
                text: "b_2".into(),
                limit: 0,
            })
            .unwrap();
        assert_eq!(b_only.len(), 1);
        assert!(
            HistoryFilter {
                text: "b_2".into(),
                limit: 0
            }
            .matches(&b_only[0])
        );
        assert!(h.set_report_path(999, "x").is_err(), "unknown id");
        drop(h);
        // Reopened, everything committed is there.
        let h = History::open_existing(&path).unwrap();
        assert_eq!(h.list(&HistoryFilter::default()).unwrap().len(), 2);
    }

    #[test]
    fn csv_export_has_header_and_rows() {
        let mut buf = Vec::new();
        let mut r = rec("P,1", "2026-12-13T10:00:00Z", "pass");
        r.id = 7;
        write_csv(&mut buf, &[r]).unwrap();
        let text = String::from_utf8(buf).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next().unwrap(), CSV_HEADER.join(","));
        assert!(
            lines
                .next()
                .unwrap()
                .starts_with("7,\"P,1\",2026-12-13T10:00:00Z,quick,"),
            "{text}"
        );
    }

    #[test]
    fn corrupt_database_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(DB_FILE);
        std::fs::write(&path, vec![0x5au8; 4096]).unwrap();
        match History::open(&path) {
            Err(HistoryError::Corrupt { path: p, .. }) => assert_eq!(p, path),
            Err(e) => panic!("expected Corrupt, got {e}"),
            Ok(_) => panic!("expected Corrupt, opened a garbage file"),
        }
        let msg = History::open(&path).err().unwrap().to_string();
        assert!(
            msg.contains("history.sqlite") && msg.contains("not a valid"),
            "{msg}"
        );
    }

    #[test]
    fn locked_database_is_reported_as_locked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(DB_FILE);
        let mut h = History::open_with_timeout(&path, Duration::from_millis(100)).unwrap();
        let other = Connection::open(&path).unwrap();
        other.execute_batch("BEGIN EXCLUSIVE").unwrap();
        match h.record(&rec("A", "2026-12-13T10:00:00Z", "pass")) {
            Err(HistoryError::Locked { .. }) => {}
            Err(e) => panic!("expected Locked, got {e}"),
            Ok(_) => panic!("expected Locked, the write went through"),
        }
        other.execute_batch("ROLLBACK").unwrap();
        h.record(&rec("A", "2026-12-13T10:00:00Z", "pass")).unwrap();
    }

    #[test]
    fn writes_to_a_busy_database_are_journaled_and_replayed_once() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(DB_FILE);
        History::open(&path).unwrap();
        let other = Connection::open(&path).unwrap();
        other.execute_batch("BEGIN EXCLUSIVE").unwrap();
        let busy = Duration::from_millis(100);
        let mut r = rec("J-1", "2026-12-13T10:00:00Z", "pass");
        r.compare_dir = "cmp/J-1".into();
        let Recorded::Journaled { error, journal } = record_durably_with(&path, &r, busy).unwrap()
        else {
            panic!("the database is locked: the record must go to the journal")
        };
        assert!(error.to_string().contains("locked"), "{error}");
        assert_eq!(journal, journal_path(&path));
        // Its report path follows it into the journal.
        let w = set_report_path_durably_with(&path, None, "cmp/J-1", "rep/J-1/index.html", busy)
            .unwrap();
        assert!(matches!(w, Recorded::Journaled { .. }));
        // A torn line (a crash while appending) does not stop the replay.
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&journal)
            .unwrap();
        f.write_all(b"{\"kind\":\"rec").unwrap();
        drop(f);
        other.execute_batch("ROLLBACK").unwrap();
        drop(other);
        // The next open replays it: one row, with its report path.
        let h = History::open(&path).unwrap();
        let rows = h.list(&HistoryFilter::default()).unwrap();
        assert_eq!(rows.len(), 1, "{rows:?}");
        assert_eq!(rows[0].part_id, "J-1");
        assert_eq!(rows[0].report_path, "rep/J-1/index.html");
        assert!(!journal.exists());
        let leftovers: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().contains("pending"))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
        // Replayed once: a journal line of a row already there adds nothing.
        append_journal(
            &path,
            &JournalEntry::Record {
                part_id: r.part_id.clone(),
                time_utc: r.time_utc.clone(),
                profile: r.profile.clone(),
                golden: r.golden.clone(),
                verdict: r.verdict.clone(),
                defect_count: r.defect_count,
                report_path: String::new(),
                compare_dir: r.compare_dir.clone(),
                golden_version: String::new(),
            },
        )
        .unwrap();
        let h = History::open(&path).unwrap();
        assert_eq!(h.list(&HistoryFilter::default()).unwrap().len(), 1);
    }

    #[test]
    fn missing_database_for_the_command() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("none.sqlite");
        assert!(matches!(
            History::open_existing(&p),
            Err(HistoryError::NotFound { .. })
        ));
    }
}
