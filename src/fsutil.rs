//! File-system helpers shared by every writer of outputs (results folders,
//! reports, ABTFs, golden models): hidden temporary siblings, atomic
//! whole-file writes and whole-folder swaps, an advisory lock per output,
//! the rules of what an output path may be, the sweep of stale temporaries
//! of our own naming, and a registry of live temporaries that the signal
//! handler removes (`install_signal_cleanup`).
//!
//! Naming (one scheme everywhere, so that the sweep recognises exactly our
//! own debris and nothing else): the temporary of `DIR/NAME` is
//! `DIR/.NAME.tmp-PID-N`, the lock `DIR/.NAME.lock`. A temporary whose PID
//! is no running process is stale: the process that made it was killed
//! before it could remove it.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Temporaries (files or folders) of this process that are still being
/// written, for [`cleanup_registered`].
static PENDING: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn pending() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    // Plain bookkeeping, consistent after every statement.
    PENDING.lock().unwrap_or_else(|e| e.into_inner())
}

/// Create the temporary `path` with `create` and register it under one
/// lock: an interrupt's cleanup either sees it or ran first and holds the
/// registry until the process exits ([`cleanup_registered`]), so no
/// temporary is ever left between creation and registration.
pub fn create_registered<T>(
    path: &Path,
    create: impl FnOnce(&Path) -> std::io::Result<T>,
) -> std::io::Result<T> {
    let mut p = pending();
    let made = create(path)?;
    p.push(path.to_path_buf());
    Ok(made)
}

/// Forget a temporary (renamed into place, or removed).
pub fn unregister_temp(path: &Path) {
    pending().retain(|p| p != path);
}

/// Remove every registered temporary (files and folders) and the ABTF
/// writers' temporaries; returns how many were removed. For the interrupt
/// handler, which then exits without unwinding.
/// The registry stays locked afterwards (the process exits next), so no
/// temporary is created after it ([`create_registered`]).
pub fn cleanup_registered() -> usize {
    let mut paths = pending();
    let mut removed = 0;
    for p in paths.drain(..) {
        let gone = match std::fs::symlink_metadata(&p) {
            Ok(m) if m.is_dir() => std::fs::remove_dir_all(&p).is_ok(),
            Ok(_) => std::fs::remove_file(&p).is_ok(),
            Err(_) => false,
        };
        removed += usize::from(gone);
    }
    std::mem::forget(paths);
    removed + crate::abtf::cleanup_temp_files()
}

/// A hidden temporary sibling of `target`, unique per process and call:
/// `.NAME.tmp-PID-N`.
pub(crate) fn temp_sibling(target: &Path) -> PathBuf {
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    target.with_file_name(format!(".{name}.tmp-{}-{n}", std::process::id()))
}

/// Write `bytes` to `path` through a synced temporary sibling and a rename;
/// on failure the temporary file is removed and `path` is untouched.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temp_sibling(path);
    let result = (|| {
        let mut f = create_registered(&tmp, |p| std::fs::File::create(p))?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    unregister_temp(&tmp);
    result
}

/// Open `path` for reading only if it is a regular file: a FIFO or a
/// device is refused without blocking (opened non-blocking, checked with
/// `fstat`), so that reading never hangs or runs without bound.
pub fn open_regular(path: &Path) -> std::io::Result<std::fs::File> {
    let mut o = std::fs::OpenOptions::new();
    o.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        o.custom_flags(libc::O_NONBLOCK);
    }
    let f = o.open(path)?;
    let m = f.metadata()?;
    if !m.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("is {}, not a regular file", kind_name(&m.file_type())),
        ));
    }
    Ok(f)
}

/// Read a regular file of at most `limit` bytes (see [`open_regular`]).
pub fn read_bounded(path: &Path, limit: u64) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let f = open_regular(path)?;
    let mut bytes = Vec::new();
    f.take(limit + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > limit {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("larger than the {limit}-byte limit"),
        ));
    }
    Ok(bytes)
}

/// Write `bytes` to a new file `path` and sync it.
pub(crate) fn write_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut f = std::fs::File::create(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// The folder holding `path` ("." for a bare name).
pub(crate) fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Sync a folder, so that renames in it are durable.
pub(crate) fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir).and_then(|d| d.sync_all())
}

/// A temporary folder beside a target (`.NAME.tmp-PID-N`), removed on drop
/// (and by the interrupt handler) unless committed.
pub struct TempDir {
    path: PathBuf,
    keep: bool,
}

impl TempDir {
    /// Create the temporary folder of `target`.
    pub fn beside(target: &Path) -> std::io::Result<Self> {
        if target.file_name().is_none() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "not a folder name",
            ));
        }
        let path = temp_sibling(target);
        create_registered(&path, |p| std::fs::create_dir(p))?;
        Ok(Self { path, keep: false })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if !self.keep {
            // Best effort: nothing else can be done about a failing cleanup.
            let _ = std::fs::remove_dir_all(&self.path);
        }
        unregister_temp(&self.path);
    }
}

/// Atomically exchange two paths (Linux `renameat2(RENAME_EXCHANGE)`).
/// `Ok(false)` when the platform or filesystem cannot do it.
#[cfg(target_os = "linux")]
pub(crate) fn exchange(a: &Path, b: &Path) -> std::io::Result<bool> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let to_c = |p: &Path| {
        CString::new(p.as_os_str().as_bytes())
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))
    };
    let (ca, cb) = (to_c(a)?, to_c(b)?);
    // SAFETY: both pointers are valid NUL-terminated strings that outlive the
    // call; renameat2 only reads them.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    match e.raw_os_error() {
        Some(libc::EINVAL) | Some(libc::ENOSYS) | Some(libc::EOPNOTSUPP) => Ok(false),
        _ => Err(e),
    }
}

#[cfg(not(target_os = "linux"))]
pub(crate) fn exchange(_a: &Path, _b: &Path) -> std::io::Result<bool> {
    Ok(false)
}

fn remove_any(path: &Path) -> std::io::Result<()> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_dir() => std::fs::remove_dir_all(path),
        Ok(_) => std::fs::remove_file(path),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e),
    }
}

/// Put the complete folder `tmp` at `target` with one rename: a plain
/// rename when nothing is at `target`, else one atomic exchange, after which
/// the old content (now at the temporary's name) is removed. Where the file
/// system cannot exchange, the old content is renamed aside first (between
/// the two renames `target` is missing, never mixed).
pub fn commit_dir(tmp: &mut TempDir, target: &Path) -> std::io::Result<()> {
    sync_dir(&tmp.path)?;
    let parent = parent_of(target);
    let exists = std::fs::symlink_metadata(target).is_ok();
    if !exists {
        std::fs::rename(&tmp.path, target)?;
        tmp.keep = true;
        unregister_temp(&tmp.path);
        return sync_dir(parent);
    }
    if exchange(&tmp.path, target)? {
        sync_dir(parent)?;
        // `tmp` now holds the old content: dropping the guard removes it.
        return remove_any(&tmp.path);
    }
    let old = temp_sibling(target);
    std::fs::rename(target, &old)?;
    if let Err(e) = std::fs::rename(&tmp.path, target) {
        let _ = std::fs::rename(&old, target);
        return Err(e);
    }
    tmp.keep = true;
    unregister_temp(&tmp.path);
    sync_dir(parent)?;
    remove_any(&old)
}

/// Whether process `pid` is running (a PID we may not signal counts as
/// running).
#[cfg(unix)]
fn pid_alive(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return false;
    };
    if pid <= 0 {
        return false;
    }
    // SAFETY: kill with signal 0 only checks for existence and permission.
    let rc = unsafe { libc::kill(pid, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

#[cfg(not(unix))]
fn pid_alive(_pid: u32) -> bool {
    true
}

/// The PID of a temporary name of `target_name` (`.NAME.tmp-PID-N`).
fn temp_pid(entry: &str, target_name: &str) -> Option<u32> {
    let rest = entry.strip_prefix(&format!(".{target_name}.tmp-"))?;
    let (pid, n) = rest.split_once('-')?;
    if pid.is_empty() || n.is_empty() || !n.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    pid.parse().ok()
}

/// Remove the stale temporaries of `target` (`.NAME.tmp-PID-N` beside it
/// whose PID is not running: left by a killed process); returns what was
/// removed. Nothing else is touched.
pub fn sweep_stale(target: &Path) -> Vec<PathBuf> {
    let Some(name) = target.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return Vec::new();
    };
    let Ok(entries) = std::fs::read_dir(parent_of(target)) else {
        return Vec::new();
    };
    let mut removed = Vec::new();
    for e in entries.flatten() {
        let entry = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = temp_pid(&entry, &name) else {
            continue;
        };
        if pid == std::process::id() || pid_alive(pid) {
            continue;
        }
        if remove_any(&e.path()).is_ok() {
            removed.push(e.path());
        }
    }
    removed.sort();
    removed
}

/// Why an output path is refused.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{path}: {what}; choose another output path, or pass --force to replace it")]
    NotOurs { path: PathBuf, what: String },
    #[error(
        "{path}: another process is writing it (the lock {lock} is held); wait for it to finish"
    )]
    Locked { path: PathBuf, lock: PathBuf },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

fn out_io(path: &Path, source: std::io::Error) -> OutputError {
    OutputError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What an output path must be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputKind {
    /// A file (ABTF, PNG): missing or a regular file.
    File,
    /// A folder we write as a whole: missing, empty, or one of ours (what
    /// `is_ours` says of a folder with content).
    Folder,
}

/// An output path after the rules: the path to write (symlinks resolved)
/// and what to tell the user about it.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputPath {
    pub path: PathBuf,
    /// Set when the given path was a symbolic link.
    pub note: Option<String>,
}

fn kind_name(ft: &std::fs::FileType) -> &'static str {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_block_device() {
            return "a block device";
        }
        if ft.is_char_device() {
            return "a character device";
        }
        if ft.is_fifo() {
            return "a FIFO";
        }
        if ft.is_socket() {
            return "a socket";
        }
    }
    if ft.is_dir() {
        "a folder"
    } else if ft.is_file() {
        "a regular file"
    } else {
        "not a regular file"
    }
}

/// Apply the output rules to `given`: a symbolic link is resolved (and said
/// in the note); a [`OutputKind::File`] must be missing or a regular file, a
/// [`OutputKind::Folder`] missing, empty or one that `is_ours` accepts
/// (`Err(what)` says what is in it). Anything else is
/// [`OutputError::NotOurs`] unless `force`.
pub fn check_output(
    given: &Path,
    kind: OutputKind,
    force: bool,
    is_ours: &dyn Fn(&Path) -> Result<(), String>,
) -> Result<OutputPath, OutputError> {
    let mut path = given.to_path_buf();
    let mut note = None;
    let not_ours = |path: &Path, what: String| {
        if force {
            Ok(())
        } else {
            Err(OutputError::NotOurs {
                path: path.to_path_buf(),
                what,
            })
        }
    };
    let meta = match std::fs::symlink_metadata(given) {
        Ok(m) => Some(m),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(out_io(given, e)),
    };
    if meta.as_ref().is_some_and(|m| m.file_type().is_symlink()) {
        match std::fs::canonicalize(given) {
            Ok(real) => {
                note = Some(format!(
                    "{} is a symbolic link: writing its target {}",
                    given.display(),
                    real.display()
                ));
                path = real;
            }
            Err(_) => {
                let target = std::fs::read_link(given).unwrap_or_default();
                not_ours(
                    given,
                    format!(
                        "a symbolic link to {}, which does not exist",
                        target.display()
                    ),
                )?;
                return Ok(OutputPath { path, note });
            }
        }
    }
    let meta = match std::fs::metadata(&path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Ok(OutputPath { path, note });
        }
        Err(e) => return Err(out_io(&path, e)),
    };
    let ft = meta.file_type();
    match kind {
        OutputKind::File => {
            if !ft.is_file() {
                not_ours(&path, format!("is {}, not a regular file", kind_name(&ft)))?;
            }
        }
        OutputKind::Folder => {
            if !ft.is_dir() {
                not_ours(&path, format!("is {}, not a folder", kind_name(&ft)))?;
            } else {
                let empty = std::fs::read_dir(&path)
                    .map_err(|e| out_io(&path, e))?
                    .next()
                    .is_none();
                if !empty && let Err(what) = is_ours(&path) {
                    not_ours(&path, what)?;
                }
            }
        }
    }
    Ok(OutputPath { path, note })
}

/// An advisory lock on an output (`.NAME.lock` beside it), held until
/// dropped: two writers of one output never overlap. The lock file is
/// removed on drop while still locked; a writer that locked a file just
/// removed sees that the path no longer names its file and tries again, so
/// two holders never coexist and no lock files are left behind.
#[derive(Debug)]
pub struct OutputLock {
    file: Option<std::fs::File>,
    pub path: PathBuf,
}

/// The lock file of `target`.
pub fn lock_path(target: &Path) -> PathBuf {
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    target.with_file_name(format!(".{name}.lock"))
}

#[cfg(unix)]
fn same_file(f: &std::fs::File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (f.metadata(), std::fs::metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

#[cfg(not(unix))]
fn same_file(_f: &std::fs::File, path: &Path) -> bool {
    path.exists()
}

impl OutputLock {
    /// Take the lock of `target` without waiting; [`OutputError::Locked`]
    /// names the lock file when another process holds it.
    pub fn acquire(target: &Path) -> Result<Self, OutputError> {
        let path = lock_path(target);
        for _ in 0..100 {
            let file = std::fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .open(&path)
                .map_err(|e| out_io(&path, e))?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    return Err(OutputError::Locked {
                        path: target.to_path_buf(),
                        lock: path,
                    });
                }
                Err(std::fs::TryLockError::Error(e)) => return Err(out_io(&path, e)),
            }
            if same_file(&file, &path) {
                return Ok(Self {
                    file: Some(file),
                    path,
                });
            }
            // The holder before us removed it as we opened it: again.
        }
        Err(out_io(
            &path,
            std::io::Error::other("the lock file keeps being replaced"),
        ))
    }
}

impl Drop for OutputLock {
    fn drop(&mut self) {
        // Remove while still locked, then unlock (closing the file).
        let _ = std::fs::remove_file(&self.path);
        drop(self.file.take());
    }
}

/// Install the interrupt handler (SIGINT, SIGTERM, SIGHUP; SIGXFSZ is
/// ignored, so a file-size limit is an error, not a kill): remove every
/// registered temporary, say so, and exit with 128 + the signal number (as
/// a shell reports a killed process). Call once, from the binary (the
/// operator station has its own handlers, which quit it cleanly).
#[cfg(unix)]
pub fn install_signal_cleanup() -> std::io::Result<()> {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    // A write past the file-size limit (`ulimit -f`) fails with EFBIG, a
    // named error whose writer removes its temporary, instead of killing
    // the process with SIGXFSZ and leaving it.
    // SAFETY: SIG_IGN for SIGXFSZ has no preconditions.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP])?;
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            if let Some(sig) = signals.forever().next() {
                let removed = cleanup_registered();
                let name = match sig {
                    SIGINT => "SIGINT",
                    SIGTERM => "SIGTERM",
                    _ => "SIGHUP",
                };
                eprintln!(
                    "abtf-inspect: interrupted by {name}; removed {removed} temporary file(s), nothing was replaced"
                );
                std::process::exit(128 + sig);
            }
        })?;
    Ok(())
}

#[cfg(not(unix))]
pub fn install_signal_cleanup() -> std::io::Result<()> {
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temp_names_parse_back_to_their_pid() {
        assert_eq!(temp_pid(".R.tmp-123-4", "R"), Some(123));
        assert_eq!(temp_pid(".R.tmp-123-", "R"), None);
        assert_eq!(temp_pid(".R.tmp-x-1", "R"), None);
        assert_eq!(temp_pid(".RR.tmp-1-1", "R"), None);
        assert_eq!(temp_pid("R.tmp-1-1", "R"), None);
        let t = temp_sibling(Path::new("/a/b/R"));
        let name = t.file_name().unwrap().to_string_lossy().into_owned();
        assert_eq!(temp_pid(&name, "R"), Some(std::process::id()));
    }

    #[test]
    fn sweep_removes_only_dead_temporaries_of_the_target() {
        let d = tempfile::tempdir().unwrap();
        let target = d.path().join("R");
        // PID 0x7fff_fff0 is no running process on any Linux default.
        let dead = d.path().join(".R.tmp-2147483632-0");
        std::fs::create_dir(&dead).unwrap();
        std::fs::write(dead.join("x"), b"x").unwrap();
        let dead_file = d.path().join(".R.tmp-2147483632-1");
        std::fs::write(&dead_file, b"x").unwrap();
        let live = d.path().join(format!(".R.tmp-{}-9", std::process::id()));
        std::fs::write(&live, b"x").unwrap();
        let other = d.path().join(".S.tmp-2147483632-0");
        std::fs::write(&other, b"x").unwrap();
        let user = d.path().join(".R.tmp-notes");
        std::fs::write(&user, b"x").unwrap();
        let removed = sweep_stale(&target);
        assert_eq!(removed, vec![dead.clone(), dead_file.clone()]);
        assert!(!dead.exists() && !dead_file.exists());
        assert!(live.exists() && other.exists() && user.exists());
    }

    #[test]
    fn commit_swaps_a_whole_folder() {
        let d = tempfile::tempdir().unwrap();
        let target = d.path().join("R");
        for round in 0..2 {
            let mut tmp = TempDir::beside(&target).unwrap();
            std::fs::write(tmp.path().join("a"), format!("{round}")).unwrap();
            if round == 0 {
                std::fs::write(tmp.path().join("only-first"), b"x").unwrap();
            }
            commit_dir(&mut tmp, &target).unwrap();
            drop(tmp);
            assert_eq!(
                std::fs::read_to_string(target.join("a")).unwrap(),
                round.to_string()
            );
        }
        assert!(!target.join("only-first").exists());
        let names: Vec<_> = std::fs::read_dir(d.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("R")]);
    }

    #[test]
    fn a_second_lock_is_refused_naming_the_lock_file() {
        let d = tempfile::tempdir().unwrap();
        let target = d.path().join("R");
        let a = OutputLock::acquire(&target).unwrap();
        let e = OutputLock::acquire(&target).unwrap_err().to_string();
        assert!(
            e.contains(".R.lock") && e.contains("another process"),
            "{e}"
        );
        drop(a);
        assert!(
            !lock_path(&target).exists(),
            "the lock file goes with the lock"
        );
        OutputLock::acquire(&target).unwrap();
    }

    #[test]
    fn output_rules() {
        let d = tempfile::tempdir().unwrap();
        let never = |_: &Path| Err("holds user.txt".to_string());
        let f = d.path().join("f");
        std::fs::write(&f, b"x").unwrap();
        let dir = d.path().join("dir");
        std::fs::create_dir(&dir).unwrap();
        // Files: missing or regular.
        check_output(&d.path().join("new"), OutputKind::File, false, &never).unwrap();
        check_output(&f, OutputKind::File, false, &never).unwrap();
        let e = check_output(&dir, OutputKind::File, false, &never).unwrap_err();
        assert!(e.to_string().contains("is a folder"), "{e}");
        #[cfg(unix)]
        {
            let e = check_output(Path::new("/dev/null"), OutputKind::File, false, &never)
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("/dev/null") && e.contains("character device"),
                "{e}"
            );
            assert!(e.contains("--force"), "{e}");
            check_output(Path::new("/dev/null"), OutputKind::File, true, &never).unwrap();
        }
        // Folders: empty is fine, content must be ours.
        check_output(&dir, OutputKind::Folder, false, &never).unwrap();
        std::fs::write(dir.join("user.txt"), b"x").unwrap();
        let e = check_output(&dir, OutputKind::Folder, false, &never).unwrap_err();
        assert!(e.to_string().contains("holds user.txt"), "{e}");
        check_output(&dir, OutputKind::Folder, false, &|_| Ok(())).unwrap();
        let e = check_output(&f, OutputKind::Folder, false, &never).unwrap_err();
        assert!(e.to_string().contains("not a folder"), "{e}");
        // Symlinks are resolved and said.
        #[cfg(unix)]
        {
            let link = d.path().join("link");
            std::os::unix::fs::symlink(&f, &link).unwrap();
            let o = check_output(&link, OutputKind::File, false, &never).unwrap();
            assert_eq!(o.path, std::fs::canonicalize(&f).unwrap());
            assert!(o.note.unwrap().contains("symbolic link"));
            let dangling = d.path().join("dangling");
            std::os::unix::fs::symlink(d.path().join("nowhere"), &dangling).unwrap();
            let e = check_output(&dangling, OutputKind::File, false, &never).unwrap_err();
            assert!(e.to_string().contains("does not exist"), "{e}");
        }
    }
}
