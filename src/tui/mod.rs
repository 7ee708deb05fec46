//! The operator station: `abtf-inspect` with no arguments (issue 6).
//!
//! An operator types (or scans) a part id, presses Enter, and sees PASS or
//! FAIL; part after part, with a run summary, the defect views, reports and
//! a history. Why it is built this way:
//!
//! - **State and update are pure** ([`app`]): keys and job messages go in,
//!   commands come out, so the whole behaviour is unit-tested without a
//!   terminal, and every screen is snapshot-tested from a state ([`ui`]).
//! - **The UI never blocks** ([`jobs`]): scans, compares, golden builds,
//!   renders and reports run on threads and report typed progress over a
//!   channel that the loop drains every tick ([`TICK`]); the screen is
//!   redrawn at that steady rate whatever the jobs do.
//! - **The terminal is always given back**: a guard restores it on drop
//!   (normal exit, errors) and a panic hook restores it before the panic
//!   message is printed; Ctrl-C arrives as a key in raw mode and quits
//!   through the same path, after cancelling and joining running jobs so no
//!   file is cut off mid-write.

pub mod app;
pub mod graphics;
pub mod jobs;
pub mod ui;

use app::{App, Command, Event, StationPaths};
use crossterm::event::{self as ct, Event as CtEvent};
use ratatui::Terminal;
use ratatui::backend::Backend;
use std::io::Stdout;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::time::Duration;

/// Redraw period: the UI redraws this often whether or not anything happened.
pub const TICK: Duration = Duration::from_millis(50);

/// Diagnostics: the UI thread panics this many milliseconds after start, so
/// a test (or a doubting engineer) can see the terminal given back after a
/// panic (`tests/tui.rs`). Unset in normal use.
pub const PANIC_TEST_ENV: &str = "ABTF_TUI_PANIC_AFTER_MS";

/// Where the station works.
#[derive(Debug, Clone, PartialEq)]
pub struct TuiOptions {
    /// Reports, the history database and the station's work files
    /// (default `reports`).
    pub reports_root: PathBuf,
    /// The profile selected at start: a shipped name ([`app::PROFILES`]) or
    /// one of the station's profile files (`station/profiles/*.toml`).
    pub profile: String,
}

impl Default for TuiOptions {
    fn default() -> Self {
        Self {
            reports_root: PathBuf::from("reports"),
            profile: "default".into(),
        }
    }
}

/// Why the station could not run.
#[derive(Debug, thiserror::Error)]
pub enum TuiError {
    #[error("terminal: {0}")]
    Terminal(#[from] std::io::Error),
    #[error(
        "unknown profile {0:?} for the station (expected default, quick, line-512 or a file in station/profiles/)"
    )]
    Profile(String),
}

/// Where key presses come from: the terminal, or a script in tests.
pub trait EventSource {
    /// The next terminal event, waiting at most `timeout`.
    fn next(&mut self, timeout: Duration) -> std::io::Result<Option<CtEvent>>;
}

/// The real terminal's events.
pub struct CrosstermEvents;

impl EventSource for CrosstermEvents {
    fn next(&mut self, timeout: Duration) -> std::io::Result<Option<CtEvent>> {
        // A signal interrupts the wait; the loop then sees `SIGNALLED`.
        let interrupted = |e: std::io::Error| {
            if e.kind() == std::io::ErrorKind::Interrupted {
                Ok(None)
            } else {
                Err(e)
            }
        };
        // A closed terminal (tmux killed, ssh dropped) makes crossterm's poll
        // spin on end-of-file forever, holding a core; check the tty first
        // and quit like on SIGHUP.
        let hung_up = || {
            SIGNALLED.store(true, Ordering::SeqCst);
            Ok(None)
        };
        if matches!(terminal_state(Duration::ZERO), TtyState::HungUp) {
            return hung_up();
        }
        // Events crossterm has already read and queued (several keys in one
        // read) come first: the tty has nothing new for them.
        match ct::poll(Duration::ZERO) {
            Ok(true) => return ct::read().map(Some).or_else(interrupted),
            Ok(false) => {}
            Err(e) => return interrupted(e),
        }
        let timeout = match terminal_state(timeout) {
            TtyState::HungUp => return hung_up(),
            TtyState::Ready => Duration::ZERO,
            TtyState::Idle => return Ok(None),
            TtyState::Unknown => timeout,
        };
        match ct::poll(timeout) {
            Ok(true) => ct::read().map(Some).or_else(interrupted),
            Ok(false) => Ok(None),
            Err(e) => interrupted(e),
        }
    }
}

/// What the controlling terminal (standard input) has for us.
enum TtyState {
    /// Input is waiting.
    Ready,
    /// Nothing arrived within the timeout.
    Idle,
    /// The terminal is gone.
    HungUp,
    /// Standard input is not a terminal (crossterm reads /dev/tty itself).
    Unknown,
}

/// Wait up to `timeout` for input on standard input, noticing a hang-up.
#[cfg(unix)]
fn terminal_state(timeout: Duration) -> TtyState {
    // SAFETY: isatty and poll on fd 0 with a valid, local pollfd.
    unsafe {
        if libc::isatty(0) != 1 {
            return TtyState::Unknown;
        }
        let mut fds = libc::pollfd {
            fd: 0,
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = timeout.as_millis().min(i32::MAX as u128) as i32;
        let r = libc::poll(&mut fds, 1, ms);
        if r < 0 {
            // EINTR (a signal, a resize): let crossterm look.
            return TtyState::Ready;
        }
        if fds.revents & (libc::POLLHUP | libc::POLLERR | libc::POLLNVAL) != 0 {
            return TtyState::HungUp;
        }
        if r > 0 {
            TtyState::Ready
        } else {
            TtyState::Idle
        }
    }
}

#[cfg(not(unix))]
fn terminal_state(_: Duration) -> TtyState {
    TtyState::Unknown
}

/// The event loop over any ratatui backend: draw, drain job messages, wait
/// up to one tick for a key, update, execute commands; until quit.
pub fn run_loop<B: Backend, E: EventSource>(
    terminal: &mut Terminal<B>,
    app: &mut App,
    events: &mut E,
    jobs: &mut jobs::Jobs,
    gfx: &mut graphics::Graphics,
) -> Result<(), TuiError>
where
    std::io::Error: From<B::Error>,
{
    if let Ok(s) = terminal.size() {
        app.size = (s.width, s.height);
    }
    for c in app.start() {
        jobs.execute(c);
    }
    let panic_at = std::env::var(PANIC_TEST_ENV)
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
        .map(|ms| std::time::Instant::now() + Duration::from_millis(ms));
    while !app.quit {
        if SIGNALLED.load(Ordering::SeqCst) {
            app.quit = true;
            break;
        }
        if let Some(at) = panic_at
            && std::time::Instant::now() >= at
        {
            panic!("{PANIC_TEST_ENV} asked the station to panic (terminal-restore test)");
        }
        terminal
            .draw(|f| ui::draw_with(f, app, gfx))
            .map_err(std::io::Error::from)?;
        let mut cmds: Vec<Command> = Vec::new();
        for m in jobs.drain() {
            cmds.extend(app::update(app, Event::Job(m)));
        }
        if let Some(ev) = events.next(TICK)? {
            let ev = match ev {
                CtEvent::Key(k) => Some(Event::Key(k)),
                CtEvent::Resize(w, h) => Some(Event::Resize(w, h)),
                _ => None,
            };
            if let Some(ev) = ev {
                cmds.extend(app::update(app, ev));
            }
        }
        for c in cmds {
            jobs.execute(c);
        }
    }
    jobs.shutdown();
    Ok(())
}

/// Set by SIGINT, SIGTERM or SIGHUP (a `kill`, a closed terminal): the loop
/// then quits through the normal path, so the terminal is restored and jobs
/// are joined. (Ctrl-C typed at the station arrives as a key in raw mode.)
static SIGNALLED: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn on_signal(_: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    SIGNALLED.store(true, Ordering::SeqCst);
}

#[cfg(unix)]
fn install_signal_handlers() {
    for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
        // SAFETY: `on_signal` only stores to an atomic, which is
        // async-signal-safe; the handler stays valid for the whole process.
        unsafe {
            libc::signal(sig, on_signal as *const () as libc::sighandler_t);
        }
    }
}

#[cfg(not(unix))]
fn install_signal_handlers() {}

/// The original standard error while it is redirected, or -1.
static SAVED_STDERR: AtomicI32 = AtomicI32::new(-1);

/// Send standard error to `log` while the station owns the screen: the
/// libraries below it (wgpu's adapter probing when a report is written,
/// the renderer's fallback notice) print there, which would scribble over
/// the screen. Best effort: on failure stderr stays as it was.
#[cfg(unix)]
fn redirect_stderr(log: &std::path::Path) {
    use std::os::fd::AsRawFd;
    if let Some(dir) = log.parent() {
        let _ = std::fs::create_dir_all(dir);
    }
    let Ok(file) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
    else {
        return;
    };
    // SAFETY: plain fd calls on descriptors this process owns; `file` stays
    // open until dup2 has copied it onto fd 2.
    unsafe {
        let saved = libc::dup(2);
        if saved >= 0 && libc::dup2(file.as_raw_fd(), 2) >= 0 {
            SAVED_STDERR.store(saved, Ordering::SeqCst);
        } else if saved >= 0 {
            libc::close(saved);
        }
    }
}

#[cfg(not(unix))]
fn redirect_stderr(_: &std::path::Path) {}

/// Put the original standard error back (idempotent).
fn restore_stderr() {
    let saved = SAVED_STDERR.swap(-1, Ordering::SeqCst);
    #[cfg(unix)]
    if saved >= 0 {
        // SAFETY: `saved` is the descriptor dup'ed in `redirect_stderr`.
        unsafe {
            libc::dup2(saved, 2);
            libc::close(saved);
        }
    }
    #[cfg(not(unix))]
    let _ = saved;
}

/// Puts the terminal back (raw mode off, main screen, cursor shown,
/// standard error back on the terminal).
fn restore_terminal() {
    // Once only: leaving the alternate screen a second time (the guard's
    // drop after the panic hook already restored) jumps the cursor back to
    // where the station started, and the shell then overwrites the panic
    // message.
    static RESTORED: AtomicBool = AtomicBool::new(false);
    if RESTORED.swap(true, Ordering::SeqCst) {
        return;
    }
    restore_stderr();
    let _ = crossterm::terminal::disable_raw_mode();
    let _ = crossterm::execute!(
        std::io::stdout(),
        crossterm::terminal::LeaveAlternateScreen,
        crossterm::cursor::Show
    );
}

/// Restores the terminal when dropped, whatever the exit path.
struct TerminalGuard;

impl Drop for TerminalGuard {
    fn drop(&mut self) {
        restore_terminal();
    }
}

/// Open the station on the real terminal and run until the operator quits.
pub fn run(opts: &TuiOptions) -> Result<(), TuiError> {
    let paths = StationPaths::new(opts.reports_root.clone());
    let profiles = app::StationProfile::discover(&paths.profiles_dir);
    let profile = profiles
        .iter()
        .position(|p| p.name == opts.profile || p.spec == opts.profile)
        .ok_or_else(|| TuiError::Profile(opts.profile.clone()))?;
    let mut app = App::new(paths.clone());
    app.profiles = profiles;
    app.profile = profile;

    // A panic on the UI thread: restore the terminal before the message so
    // it is readable. A job's panic is caught by the job runner and shown
    // on the status line; printing it here would scribble over the screen.
    let ui_thread = std::thread::current().id();
    let previous = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if std::thread::current().id() == ui_thread {
            restore_terminal();
            previous(info);
        }
    }));
    install_signal_handlers();
    crossterm::terminal::enable_raw_mode()?;
    redirect_stderr(&paths.work_dir.join("station.log"));
    let _guard = TerminalGuard;
    crossterm::execute!(
        std::io::stdout(),
        crossterm::terminal::EnterAlternateScreen,
        crossterm::cursor::Hide
    )?;
    let backend = ratatui::backend::CrosstermBackend::new(std::io::stdout());
    let mut terminal: Terminal<ratatui::backend::CrosstermBackend<Stdout>> =
        Terminal::new(backend)?;
    // Ask the terminal for a graphics protocol before the first frame: its
    // answer arrives on standard input, so this must come before the loop
    // reads keys, and an operator who sees the station may type at once
    // (keys typed during the query would be lost).
    let mode = match graphics::GraphicsMode::from_env() {
        Ok(m) => m,
        Err(msg) => {
            app.status = Some((app::Level::Warn, format!("{msg}; using auto")));
            graphics::GraphicsMode::Auto
        }
    };
    let mut gfx = graphics::Graphics::detect(mode);
    app.view_scale = gfx.view_scale();
    eprintln!("station: images drawn with {}", gfx.name());
    terminal.clear()?;
    let mut jobs = jobs::Jobs::new(paths);
    run_loop(
        &mut terminal,
        &mut app,
        &mut CrosstermEvents,
        &mut jobs,
        &mut gfx,
    )
}
