//! A hardware rig driven by commands (`[rig.command]` in the profile): one
//! argument template per action (select an LED, turn the table, capture an
//! image), run as argv without a shell.
//!
//! Why commands: every rig vendor ships its own tool (a serial helper for
//! the LED driver, a motion-controller CLI, gphoto2 or a camera SDK sample),
//! and a thin argv template reaches all of them without linking any. Why no
//! shell: the values substituted into the templates (angles, paths, part ids)
//! can never be re-parsed as shell syntax, and the command shown in an error
//! is exactly what ran.
//!
//! Robustness, because hardware hangs and USB drops out:
//!
//! - every command runs with a timeout; on timeout its whole process group
//!   is killed (the command is started as the leader of a new group, so a
//!   wrapper script and the tool it started die together);
//! - a failed or timed-out command is retried `retries` times after
//!   `retry_delay_s`; a capture that leaves no decodable image counts as
//!   failed;
//! - errors show the command line (quoted so it can be pasted into a shell),
//!   the exit status and the tail of its stderr;
//! - a cancel flag (Ctrl-C in the CLI, the TUI's cancel key) kills the
//!   running command and stops between commands.
//!
//! [`CommandRig`] is the [`CaptureRig`] that
//! [`capture_into`](crate::rig::scan::capture_into) moves through the
//! situations (`docs/rigs.md`).

use crate::rig::folder::Transfer;
use crate::rig::scan::{CaptureRig, PlannedFrame, ScanError};
use std::ffi::OsString;
use std::fmt;
use std::io::Read;
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

/// Default of `rig.command.timeout_s`.
pub const DEFAULT_TIMEOUT_S: f64 = 60.0;
/// Default of `rig.command.retries`.
pub const DEFAULT_RETRIES: u32 = 2;
/// Default of `rig.command.retry_delay_s`.
pub const DEFAULT_RETRY_DELAY_S: f64 = 1.0;
/// Default of `rig.command.image_format`.
pub const DEFAULT_IMAGE_FORMAT: &str = "png";
/// Largest accepted `rig.command.retries`.
pub const MAX_RETRIES: u32 = 100;
/// Largest accepted timeout or delay (a day).
pub const MAX_SECONDS: f64 = 86_400.0;
/// Image formats a capture command may write (what capture folders read).
pub const IMAGE_FORMATS: &[&str] = &["png", "tif", "tiff", "tga", "jpg", "jpeg"];

/// How much of a command's stderr (and stdout) is kept for messages.
const TAIL_BYTES: usize = 4096;
/// Lines of stderr shown in an error.
const TAIL_LINES: usize = 12;
/// How long the output readers are waited for once the command has exited
/// (a daemon it left behind may hold the pipes open).
const READER_GRACE: Duration = Duration::from_secs(2);

// ---------------------------------------------------------------------------
// Templates

/// A value substituted into a template.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Placeholder {
    /// LED index, 0-based, in `rig.led_theta_deg` order.
    Led,
    /// LED number, 1-based.
    Led1,
    /// The LED's polar angle, degrees.
    ThetaDeg,
    /// Turntable step index, 0-based, in `rig.rotary_deg` order.
    Rotary,
    /// The turntable angle, degrees.
    RotaryDeg,
    /// The image file the capture command must write (absolute path).
    Out,
    /// Frame index, 0-based (rotary-major: rotary × LEDs + led).
    Frame,
    /// The part id of the scan.
    Part,
    /// The capture folder (absolute path).
    Dir,
    /// `acquisition.exposure_s`, seconds.
    ExposureS,
}

impl Placeholder {
    pub const ALL: [Placeholder; 10] = [
        Placeholder::Led,
        Placeholder::Led1,
        Placeholder::ThetaDeg,
        Placeholder::Rotary,
        Placeholder::RotaryDeg,
        Placeholder::Out,
        Placeholder::Frame,
        Placeholder::Part,
        Placeholder::Dir,
        Placeholder::ExposureS,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Placeholder::Led => "led",
            Placeholder::Led1 => "led1",
            Placeholder::ThetaDeg => "theta_deg",
            Placeholder::Rotary => "rotary",
            Placeholder::RotaryDeg => "rotary_deg",
            Placeholder::Out => "out",
            Placeholder::Frame => "frame",
            Placeholder::Part => "part",
            Placeholder::Dir => "dir",
            Placeholder::ExposureS => "exposure_s",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == s)
    }

    fn is_led(self) -> bool {
        matches!(
            self,
            Placeholder::Led | Placeholder::Led1 | Placeholder::ThetaDeg
        )
    }

    fn is_rotary(self) -> bool {
        matches!(self, Placeholder::Rotary | Placeholder::RotaryDeg)
    }
}

/// Which action a template performs; decides which placeholders it may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Once before the first capture of a scan (or of a resumed scan).
    Setup,
    SelectLed,
    Rotate,
    Capture,
    /// Once after the scan, also after a failure (best effort).
    Teardown,
}

impl Step {
    /// The profile key (`rig.command.<key>`).
    pub fn key(self) -> &'static str {
        match self {
            Step::Setup => "setup",
            Step::SelectLed => "select_led",
            Step::Rotate => "rotate",
            Step::Capture => "capture",
            Step::Teardown => "teardown",
        }
    }

    /// The placeholders this step may use.
    pub fn allowed(self) -> &'static [Placeholder] {
        use Placeholder::*;
        match self {
            Step::Setup | Step::Teardown => &[Part, Dir, ExposureS],
            Step::SelectLed => &[Led, Led1, ThetaDeg, Frame, Part, Dir, ExposureS],
            Step::Rotate => &[Rotary, RotaryDeg, Part, Dir, ExposureS],
            Step::Capture => &[
                Led, Led1, ThetaDeg, Rotary, RotaryDeg, Out, Frame, Part, Dir, ExposureS,
            ],
        }
    }
}

impl fmt::Display for Step {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.key())
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Piece {
    Text(String),
    Var(Placeholder),
}

/// One argv template: the program, then its arguments, each a mix of text
/// and `{placeholder}`s (`{{` and `}}` are literal braces).
#[derive(Debug, Clone, PartialEq)]
pub struct ArgvTemplate {
    /// The template as written in the profile.
    args: Vec<String>,
    parsed: Vec<Vec<Piece>>,
}

/// A template that does not parse; `index` is the argument at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{why}")]
pub struct TemplateError {
    pub index: Option<usize>,
    pub value: String,
    pub why: String,
}

impl ArgvTemplate {
    /// Parse `args` as the template of `step`.
    pub fn parse(args: &[String], step: Step) -> Result<Self, TemplateError> {
        if args.is_empty() {
            return Err(TemplateError {
                index: None,
                value: "[]".into(),
                why: "needs at least the program to run".into(),
            });
        }
        let mut parsed = Vec::with_capacity(args.len());
        for (i, a) in args.iter().enumerate() {
            let err = |why: String| TemplateError {
                index: Some(i),
                value: format!("{a:?}"),
                why,
            };
            if a.contains('\0') {
                return Err(err("contains a NUL byte".into()));
            }
            let pieces = parse_arg(a).map_err(err)?;
            if i == 0 && (a.trim().is_empty() || pieces.iter().any(|p| matches!(p, Piece::Var(_))))
            {
                return Err(err(
                    "the program must be a plain, non-empty name or path (no placeholders)".into(),
                ));
            }
            for p in &pieces {
                if let Piece::Var(v) = p {
                    if !step.allowed().contains(v) {
                        return Err(err(format!(
                            "{{{}}} cannot be used in {} (allowed: {})",
                            v.name(),
                            step.key(),
                            step.allowed()
                                .iter()
                                .map(|p| format!("{{{}}}", p.name()))
                                .collect::<Vec<_>>()
                                .join(", ")
                        )));
                    }
                }
            }
            parsed.push(pieces);
        }
        if step == Step::Capture
            && !parsed
                .iter()
                .flatten()
                .any(|p| *p == Piece::Var(Placeholder::Out))
        {
            return Err(TemplateError {
                index: None,
                value: format!("{args:?}"),
                why: "must pass {out}, the file the image is to be written to".into(),
            });
        }
        Ok(Self {
            args: args.to_vec(),
            parsed,
        })
    }

    /// The template as written.
    pub fn args(&self) -> &[String] {
        &self.args
    }

    /// Whether any argument uses `p`.
    pub fn uses(&self, p: Placeholder) -> bool {
        self.parsed.iter().flatten().any(|x| *x == Piece::Var(p))
    }

    fn uses_any(&self, f: impl Fn(Placeholder) -> bool) -> bool {
        self.parsed
            .iter()
            .flatten()
            .any(|x| matches!(x, Piece::Var(v) if f(*v)))
    }

    /// The argv with every placeholder replaced by its value in `vars`.
    pub fn expand(&self, vars: &Vars) -> Vec<OsString> {
        self.parsed
            .iter()
            .map(|pieces| {
                let mut s = OsString::new();
                for p in pieces {
                    match p {
                        Piece::Text(t) => s.push(t),
                        Piece::Var(v) => s.push(vars.value(*v)),
                    }
                }
                s
            })
            .collect()
    }
}

fn parse_arg(a: &str) -> Result<Vec<Piece>, String> {
    let mut pieces = Vec::new();
    let mut text = String::new();
    let mut chars = a.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '{' if chars.peek() == Some(&'{') => {
                chars.next();
                text.push('{');
            }
            '}' if chars.peek() == Some(&'}') => {
                chars.next();
                text.push('}');
            }
            '{' => {
                let mut name = String::new();
                loop {
                    match chars.next() {
                        Some('}') => break,
                        Some(c) => name.push(c),
                        None => return Err("unclosed `{` (write `{{` for a literal brace)".into()),
                    }
                }
                let p = Placeholder::parse(&name).ok_or_else(|| {
                    format!(
                        "unknown placeholder {{{name}}} (known: {})",
                        Placeholder::ALL
                            .iter()
                            .map(|p| format!("{{{}}}", p.name()))
                            .collect::<Vec<_>>()
                            .join(", ")
                    )
                })?;
                if !text.is_empty() {
                    pieces.push(Piece::Text(std::mem::take(&mut text)));
                }
                pieces.push(Piece::Var(p));
            }
            '}' => return Err("unmatched `}` (write `}}` for a literal brace)".into()),
            c => text.push(c),
        }
    }
    if !text.is_empty() || pieces.is_empty() {
        pieces.push(Piece::Text(text));
    }
    Ok(pieces)
}

/// The values of one command's placeholders.
#[derive(Debug, Clone, Default)]
pub struct Vars {
    pub led: usize,
    pub theta_deg: f64,
    pub rotary: usize,
    pub rotary_deg: f64,
    pub frame: usize,
    pub out: OsString,
    pub part: String,
    pub dir: OsString,
    pub exposure_s: f64,
}

impl Vars {
    /// Numbers print as the shortest text that parses back to the same value
    /// (`45`, `4.5`, `0.01`).
    fn value(&self, p: Placeholder) -> OsString {
        match p {
            Placeholder::Led => self.led.to_string().into(),
            Placeholder::Led1 => (self.led + 1).to_string().into(),
            Placeholder::ThetaDeg => self.theta_deg.to_string().into(),
            Placeholder::Rotary => self.rotary.to_string().into(),
            Placeholder::RotaryDeg => self.rotary_deg.to_string().into(),
            Placeholder::Out => self.out.clone(),
            Placeholder::Frame => self.frame.to_string().into(),
            Placeholder::Part => self.part.clone().into(),
            Placeholder::Dir => self.dir.clone(),
            Placeholder::ExposureS => self.exposure_s.to_string().into(),
        }
    }
}

// ---------------------------------------------------------------------------
// Settings (the validated `[rig.command]` section)

/// `[rig.command]`: how to drive a hardware rig (see `docs/rigs.md`).
#[derive(Debug, Clone, PartialEq)]
pub struct CommandSettings {
    pub setup: Option<ArgvTemplate>,
    pub select_led: Option<ArgvTemplate>,
    pub rotate: Option<ArgvTemplate>,
    pub capture: ArgvTemplate,
    pub teardown: Option<ArgvTemplate>,
    /// Longest any one command may run.
    pub timeout_s: f64,
    /// Further attempts after a failed command.
    pub retries: u32,
    pub retry_delay_s: f64,
    /// Extension of the file `{out}` names, which tells most tools the format.
    pub image_format: String,
    /// How the images' code values map to linear radiance (capture.toml
    /// `transfer`); `None` = per bit depth (8-bit sRGB, 16-bit linear).
    pub transfer: Option<Transfer>,
}

/// A `[rig.command]` value at fault: the key below `rig.command`, the value
/// and why (for the profile's error).
#[derive(Debug, Clone, PartialEq)]
pub struct SettingsError {
    pub key: String,
    pub value: String,
    pub why: String,
}

/// The section as written (what the profile's raw layer hands over).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RawCommandSettings {
    pub setup: Option<Vec<String>>,
    pub select_led: Option<Vec<String>>,
    pub rotate: Option<Vec<String>>,
    pub capture: Vec<String>,
    pub teardown: Option<Vec<String>>,
    pub timeout_s: Option<f64>,
    pub retries: Option<i64>,
    pub retry_delay_s: Option<f64>,
    pub image_format: Option<String>,
    pub transfer: Option<String>,
}

impl CommandSettings {
    /// Validate the section for a rig with `led_count` LEDs and
    /// `rotary_count` turntable steps: every template parses, and with more
    /// than one LED (step) some template names the LED (angle).
    pub fn from_raw(
        raw: &RawCommandSettings,
        led_count: usize,
        rotary_count: usize,
    ) -> Result<Self, SettingsError> {
        let tpl = |key: Step, v: &[String]| {
            ArgvTemplate::parse(v, key).map_err(|e| SettingsError {
                key: match e.index {
                    Some(i) => format!("{}[{i}]", key.key()),
                    None => key.key().to_string(),
                },
                value: e.value,
                why: e.why,
            })
        };
        let opt =
            |key: Step, v: &Option<Vec<String>>| v.as_deref().map(|v| tpl(key, v)).transpose();
        let setup = opt(Step::Setup, &raw.setup)?;
        let select_led = opt(Step::SelectLed, &raw.select_led)?;
        let rotate = opt(Step::Rotate, &raw.rotate)?;
        let capture = tpl(Step::Capture, &raw.capture)?;
        let teardown = opt(Step::Teardown, &raw.teardown)?;
        let seconds = |key: &str, v: Option<f64>, default: f64, min_open: bool| {
            let v = v.unwrap_or(default);
            let ok = v.is_finite() && v <= MAX_SECONDS && if min_open { v > 0.0 } else { v >= 0.0 };
            if ok {
                Ok(v)
            } else {
                Err(SettingsError {
                    key: key.into(),
                    value: v.to_string(),
                    why: format!(
                        "must be a number of seconds {} 0 and at most {MAX_SECONDS}",
                        if min_open { ">" } else { "≥" }
                    ),
                })
            }
        };
        let timeout_s = seconds("timeout_s", raw.timeout_s, DEFAULT_TIMEOUT_S, true)?;
        let retry_delay_s = seconds(
            "retry_delay_s",
            raw.retry_delay_s,
            DEFAULT_RETRY_DELAY_S,
            false,
        )?;
        let retries = raw.retries.unwrap_or(i64::from(DEFAULT_RETRIES));
        if !(0..=i64::from(MAX_RETRIES)).contains(&retries) {
            return Err(SettingsError {
                key: "retries".into(),
                value: retries.to_string(),
                why: format!("must be in 0..={MAX_RETRIES}"),
            });
        }
        let image_format = raw
            .image_format
            .as_deref()
            .unwrap_or(DEFAULT_IMAGE_FORMAT)
            .to_ascii_lowercase();
        if !IMAGE_FORMATS.contains(&image_format.as_str()) {
            return Err(SettingsError {
                key: "image_format".into(),
                value: format!("{image_format:?}"),
                why: format!("must be one of {}", IMAGE_FORMATS.join(", ")),
            });
        }
        let transfer = match raw.transfer.as_deref() {
            None => None,
            Some("srgb") => Some(Transfer::Srgb),
            Some("linear") => Some(Transfer::Linear),
            Some(other) => {
                return Err(SettingsError {
                    key: "transfer".into(),
                    value: format!("{other:?}"),
                    why: "must be \"srgb\" or \"linear\" (or left out: 8-bit sRGB, 16-bit linear)"
                        .into(),
                });
            }
        };
        let templates = [
            &setup,
            &select_led,
            &rotate,
            &Some(capture.clone()),
            &teardown,
        ];
        let names = |f: fn(Placeholder) -> bool| {
            templates
                .iter()
                .filter_map(|t| t.as_ref())
                .any(|t| t.uses_any(f))
        };
        if led_count > 1 && !names(Placeholder::is_led) {
            return Err(SettingsError {
                key: if select_led.is_some() {
                    "select_led"
                } else {
                    "capture"
                }
                .into(),
                value: format!("{:?}", select_led.as_ref().unwrap_or(&capture).args()),
                why: format!(
                    "the rig has {led_count} LEDs but no command names one ({{led}}, {{led1}} or {{theta_deg}})"
                ),
            });
        }
        if rotary_count > 1 && !names(Placeholder::is_rotary) {
            return Err(SettingsError {
                key: if rotate.is_some() {
                    "rotate"
                } else {
                    "capture"
                }
                .into(),
                value: format!("{:?}", rotate.as_ref().unwrap_or(&capture).args()),
                why: format!(
                    "the rig has {rotary_count} turntable steps but no command names one ({{rotary}} or {{rotary_deg}})"
                ),
            });
        }
        Ok(Self {
            setup,
            select_led,
            rotate,
            capture,
            teardown,
            timeout_s,
            retries: retries as u32,
            retry_delay_s,
            image_format,
            transfer,
        })
    }

    /// The section as written (every key explicit), for
    /// `Profile::to_toml_string`.
    pub fn to_raw(&self) -> RawCommandSettings {
        let args = |t: &Option<ArgvTemplate>| t.as_ref().map(|t| t.args().to_vec());
        RawCommandSettings {
            setup: args(&self.setup),
            select_led: args(&self.select_led),
            rotate: args(&self.rotate),
            capture: self.capture.args().to_vec(),
            teardown: args(&self.teardown),
            timeout_s: Some(self.timeout_s),
            retries: Some(i64::from(self.retries)),
            retry_delay_s: Some(self.retry_delay_s),
            image_format: Some(self.image_format.clone()),
            transfer: self.transfer.map(|t| match t {
                Transfer::Srgb => "srgb".to_string(),
                Transfer::Linear => "linear".to_string(),
            }),
        }
    }
}

// ---------------------------------------------------------------------------
// Running commands

/// Why a command failed, with what is needed to fix it: the command line,
/// the attempts made and the tail of its stderr.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    #[error("{step} command `{cmdline}` could not be started: {err}")]
    Spawn {
        step: Step,
        cmdline: String,
        err: std::io::Error,
    },
    #[error("{step} command `{cmdline}` timed out after {timeout_s} s and was killed{}{}", attempts_note(*.attempts), tail_note(.stderr_tail))]
    Timeout {
        step: Step,
        cmdline: String,
        timeout_s: f64,
        attempts: u32,
        stderr_tail: String,
    },
    #[error("{step} command `{cmdline}` failed ({status}){}{}", attempts_note(*.attempts), tail_note(.stderr_tail))]
    Failed {
        step: Step,
        cmdline: String,
        status: String,
        attempts: u32,
        stderr_tail: String,
    },
    #[error("capture command `{cmdline}` exited 0 but {problem}{}{}", attempts_note(*.attempts), tail_note(.stderr_tail))]
    BadImage {
        cmdline: String,
        problem: String,
        attempts: u32,
        stderr_tail: String,
    },
    #[error("{step} command `{cmdline}` was cancelled")]
    Cancelled { step: Step, cmdline: String },
}

fn attempts_note(n: u32) -> String {
    if n > 1 {
        format!(" (after {n} attempts)")
    } else {
        String::new()
    }
}

fn tail_note(tail: &str) -> String {
    if tail.trim().is_empty() {
        "; it wrote nothing to stderr".to_string()
    } else {
        let lines: Vec<&str> = tail.trim_end().lines().collect();
        let from = lines.len().saturating_sub(TAIL_LINES);
        format!("; its stderr ends:\n  {}", lines[from..].join("\n  "))
    }
}

impl CommandError {
    pub fn is_cancelled(&self) -> bool {
        matches!(self, CommandError::Cancelled { .. })
    }

    fn with_attempts(mut self, n: u32) -> Self {
        match &mut self {
            CommandError::Timeout { attempts, .. }
            | CommandError::Failed { attempts, .. }
            | CommandError::BadImage { attempts, .. } => *attempts = n,
            CommandError::Spawn { .. } | CommandError::Cancelled { .. } => {}
        }
        self
    }
}

/// The argv as a shell would need it typed: arguments with anything but
/// `[A-Za-z0-9_./=:,+@%-]` single-quoted.
pub fn shell_quote(argv: &[OsString]) -> String {
    argv.iter()
        .map(|a| {
            let s = a.to_string_lossy();
            let plain = !s.is_empty()
                && s.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "_./=:,+@%-".contains(c));
            if plain {
                s.into_owned()
            } else {
                format!("'{}'", s.replace('\'', r"'\''"))
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// The last [`TAIL_BYTES`] of a stream.
#[derive(Default)]
struct Tail(Vec<u8>);

impl Tail {
    fn push(&mut self, b: &[u8]) {
        self.0.extend_from_slice(b);
        if self.0.len() > TAIL_BYTES {
            let cut = self.0.len() - TAIL_BYTES;
            self.0.drain(..cut);
        }
    }

    fn text(&self) -> String {
        String::from_utf8_lossy(&self.0).into_owned()
    }
}

/// Read `r` into a shared tail on a thread; `done` gets one message at EOF.
fn spawn_reader(mut r: impl Read + Send + 'static, tail: Arc<Mutex<Tail>>, done: mpsc::Sender<()>) {
    std::thread::spawn(move || {
        let mut buf = [0u8; 4096];
        loop {
            match r.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if let Ok(mut t) = tail.lock() {
                        t.push(&buf[..n]);
                    }
                }
            }
        }
        let _ = done.send(());
    });
}

/// Kill `child` and, on Unix, its whole process group (it is the leader of
/// its own group, see [`run_once`]).
fn kill_tree(child: &mut Child) {
    #[cfg(unix)]
    {
        if let Ok(pid) = libc::pid_t::try_from(child.id()) {
            // SAFETY: kill(2) with a negative pid signals the process group
            // the child leads; it has no memory effects in this process.
            unsafe {
                libc::kill(-pid, libc::SIGKILL);
            }
        }
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// What one run of a command gave.
enum RunEnd {
    Exited(ExitStatus),
    TimedOut,
    Cancelled,
}

/// Run `argv` once with a timeout; returns how it ended and its stderr tail
/// (stdout's tail when stderr is empty).
fn run_once(
    step: Step,
    argv: &[OsString],
    timeout: Duration,
    cancel: &AtomicBool,
) -> Result<(RunEnd, String), CommandError> {
    let cmdline = shell_quote(argv);
    let mut cmd = Command::new(&argv[0]);
    cmd.args(&argv[1..])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        // Its own process group, so a timeout can kill everything it started.
        cmd.process_group(0);
    }
    let mut child = cmd.spawn().map_err(|err| CommandError::Spawn {
        step,
        cmdline: cmdline.clone(),
        err,
    })?;
    let err_tail = Arc::new(Mutex::new(Tail::default()));
    let out_tail = Arc::new(Mutex::new(Tail::default()));
    let (done_tx, done_rx) = mpsc::channel();
    let mut readers = 0;
    if let Some(e) = child.stderr.take() {
        spawn_reader(e, Arc::clone(&err_tail), done_tx.clone());
        readers += 1;
    }
    if let Some(o) = child.stdout.take() {
        spawn_reader(o, Arc::clone(&out_tail), done_tx.clone());
        readers += 1;
    }
    drop(done_tx);

    let start = Instant::now();
    // Poll often at first (most commands take milliseconds), then less.
    let mut nap = Duration::from_micros(500);
    let end = loop {
        match child.try_wait() {
            Ok(Some(status)) => break RunEnd::Exited(status),
            Ok(None) => {}
            Err(_) => {
                kill_tree(&mut child);
                break RunEnd::TimedOut;
            }
        }
        if cancel.load(Ordering::SeqCst) {
            kill_tree(&mut child);
            break RunEnd::Cancelled;
        }
        if start.elapsed() >= timeout {
            kill_tree(&mut child);
            break RunEnd::TimedOut;
        }
        std::thread::sleep(nap.min(timeout.saturating_sub(start.elapsed())));
        nap = (nap * 2).min(Duration::from_millis(10));
    };
    let deadline = Instant::now() + READER_GRACE;
    for _ in 0..readers {
        let left = deadline.saturating_duration_since(Instant::now());
        if done_rx.recv_timeout(left).is_err() {
            break;
        }
    }
    let text = |t: &Arc<Mutex<Tail>>| t.lock().map(|t| t.text()).unwrap_or_default();
    let mut tail = text(&err_tail);
    if tail.trim().is_empty() {
        tail = text(&out_tail);
    }
    Ok((end, tail))
}

/// Runs the steps of one profile's `[rig.command]`, with its timeout and
/// retries.
#[derive(Debug, Clone)]
pub struct CommandRunner {
    pub timeout: Duration,
    pub retries: u32,
    pub retry_delay: Duration,
}

impl CommandRunner {
    pub fn from_settings(s: &CommandSettings) -> Self {
        Self {
            timeout: Duration::from_secs_f64(s.timeout_s),
            retries: s.retries,
            retry_delay: Duration::from_secs_f64(s.retry_delay_s),
        }
    }

    /// Run `argv` until it succeeds (exit 0 and `check` accepts the result)
    /// or the attempts are used up. `on_retry` hears of every failed attempt
    /// that is followed by another.
    pub fn run(
        &self,
        step: Step,
        argv: &[OsString],
        cancel: &AtomicBool,
        check: &mut dyn FnMut() -> Result<(), String>,
        on_retry: &mut dyn FnMut(&CommandError, u32),
    ) -> Result<(), CommandError> {
        let cmdline = shell_quote(argv);
        let attempts = self.retries + 1;
        let mut attempt = 1;
        loop {
            if cancel.load(Ordering::SeqCst) {
                return Err(CommandError::Cancelled {
                    step,
                    cmdline: cmdline.clone(),
                });
            }
            let err = match run_once(step, argv, self.timeout, cancel)? {
                (RunEnd::Cancelled, _) => {
                    return Err(CommandError::Cancelled {
                        step,
                        cmdline: cmdline.clone(),
                    });
                }
                (RunEnd::TimedOut, stderr_tail) => CommandError::Timeout {
                    step,
                    cmdline: cmdline.clone(),
                    timeout_s: self.timeout.as_secs_f64(),
                    attempts: 1,
                    stderr_tail,
                },
                (RunEnd::Exited(status), stderr_tail) if !status.success() => {
                    CommandError::Failed {
                        step,
                        cmdline: cmdline.clone(),
                        status: describe_status(status),
                        attempts: 1,
                        stderr_tail,
                    }
                }
                (RunEnd::Exited(_), stderr_tail) => match check() {
                    Ok(()) => return Ok(()),
                    Err(problem) => CommandError::BadImage {
                        cmdline: cmdline.clone(),
                        problem,
                        attempts: 1,
                        stderr_tail,
                    },
                },
            };
            if attempt >= attempts {
                return Err(err.with_attempts(attempt));
            }
            on_retry(&err, attempt);
            attempt += 1;
            sleep_unless_cancelled(self.retry_delay, cancel);
        }
    }
}

fn sleep_unless_cancelled(d: Duration, cancel: &AtomicBool) {
    let end = Instant::now() + d;
    while !cancel.load(Ordering::SeqCst) {
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        std::thread::sleep(left.min(Duration::from_millis(20)));
    }
}

fn describe_status(s: ExitStatus) -> String {
    if let Some(code) = s.code() {
        return format!("exit status {code}");
    }
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = s.signal() {
            return format!("killed by signal {sig}");
        }
    }
    s.to_string()
}

// ---------------------------------------------------------------------------
// The rig

/// A hardware rig driven by the commands of a profile's `[rig.command]`.
/// It remembers where the table and the LEDs are, so the table turns only
/// when the rotary step changes (a new rig or a resumed scan always turns
/// it first: the table's position is unknown until then).
pub struct CommandRig {
    settings: CommandSettings,
    runner: CommandRunner,
    part: String,
    exposure_s: f64,
    dir: OsString,
    rotary: Option<usize>,
    led: Option<usize>,
    camera_px: [u32; 2],
    /// Retry notices, drained by the scan loop into its progress events.
    notices: Vec<String>,
}

impl CommandRig {
    /// The rig of `settings` for part `part`, expecting `camera_px` images.
    pub fn new(
        settings: &CommandSettings,
        part: &str,
        exposure_s: f64,
        camera_px: [u32; 2],
    ) -> Self {
        Self {
            runner: CommandRunner::from_settings(settings),
            settings: settings.clone(),
            part: part.to_string(),
            exposure_s,
            dir: OsString::new(),
            rotary: None,
            led: None,
            camera_px,
            notices: Vec::new(),
        }
    }

    fn vars(&self, f: Option<&PlannedFrame>) -> Vars {
        let mut v = Vars {
            part: self.part.clone(),
            dir: self.dir.clone(),
            exposure_s: self.exposure_s,
            ..Vars::default()
        };
        if let Some(f) = f {
            v.led = f.led;
            v.theta_deg = f.theta_deg;
            v.rotary = f.rotary;
            v.rotary_deg = f.rotary_deg;
            v.frame = f.index;
        }
        v
    }

    fn run_step(
        &mut self,
        step: Step,
        argv: Vec<OsString>,
        cancel: &AtomicBool,
        check: &mut dyn FnMut() -> Result<(), String>,
    ) -> Result<(), CommandError> {
        let notices = &mut self.notices;
        let max = self.runner.retries + 1;
        self.runner.run(step, &argv, cancel, check, &mut |e, n| {
            notices.push(format!("attempt {n} of {max} failed, retrying: {e}"));
        })
    }
}

impl CaptureRig for CommandRig {
    fn describe(&self) -> String {
        "command".to_string()
    }

    fn start(&mut self, dir: &Path, cancel: &AtomicBool) -> Result<(), ScanError> {
        self.dir = std::path::absolute(dir)
            .unwrap_or_else(|_| dir.to_path_buf())
            .into_os_string();
        self.rotary = None;
        self.led = None;
        if let Some(t) = self.settings.setup.clone() {
            let argv = t.expand(&self.vars(None));
            self.run_step(Step::Setup, argv, cancel, &mut || Ok(()))?;
        }
        Ok(())
    }

    fn capture(
        &mut self,
        frame: &PlannedFrame,
        out: &Path,
        cancel: &AtomicBool,
    ) -> Result<(), ScanError> {
        if self.rotary != Some(frame.rotary) {
            if let Some(t) = self.settings.rotate.clone() {
                let argv = t.expand(&self.vars(Some(frame)));
                // Unknown position until the command succeeds.
                self.rotary = None;
                self.run_step(Step::Rotate, argv, cancel, &mut || Ok(()))?;
            }
            self.rotary = Some(frame.rotary);
        }
        if self.led != Some(frame.led) {
            if let Some(t) = self.settings.select_led.clone() {
                let argv = t.expand(&self.vars(Some(frame)));
                self.led = None;
                self.run_step(Step::SelectLed, argv, cancel, &mut || Ok(()))?;
            }
            self.led = Some(frame.led);
        }
        let mut vars = self.vars(Some(frame));
        vars.out = std::path::absolute(out)
            .unwrap_or_else(|_| out.to_path_buf())
            .into_os_string();
        let argv = self.settings.capture.expand(&vars);
        let camera_px = self.camera_px;
        let out_path = out.to_path_buf();
        let check = move || check_capture(&out_path, camera_px);
        // A stale file from a failed attempt must not pass as this one's.
        let _ = std::fs::remove_file(out);
        self.run_step(Step::Capture, argv, cancel, &mut || {
            let r = check();
            if r.is_err() {
                let _ = std::fs::remove_file(out);
            }
            r
        })?;
        Ok(())
    }

    fn finish(&mut self, _cancel: &AtomicBool) -> Result<(), ScanError> {
        self.rotary = None;
        self.led = None;
        if let Some(t) = self.settings.teardown.clone() {
            let argv = t.expand(&self.vars(None));
            // Teardown runs after a cancel too (lights off), so it does not
            // listen to the scan's cancel flag.
            let never = AtomicBool::new(false);
            self.run_step(Step::Teardown, argv, &never, &mut || Ok(()))?;
        }
        Ok(())
    }

    fn take_notices(&mut self) -> Vec<String> {
        std::mem::take(&mut self.notices)
    }
}

/// The image a capture command wrote: present, decodable, of the camera size.
fn check_capture(path: &Path, camera_px: [u32; 2]) -> Result<(), String> {
    match std::fs::metadata(path) {
        Ok(m) if m.len() == 0 => return Err(format!("{} is empty", path.display())),
        Ok(_) => {}
        Err(_) => return Err(format!("wrote no image at {}", path.display())),
    }
    let (w, h, _) = crate::rig::folder::verify_image(path)
        .map_err(|e| format!("its image does not decode: {e}"))?;
    if [w, h] != camera_px {
        return Err(format!(
            "its image {} is {w}x{h}, the profile's camera (rig.camera_px) is {}x{}",
            path.display(),
            camera_px[0],
            camera_px[1]
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(v: &[&str]) -> Vec<String> {
        v.iter().map(|x| x.to_string()).collect()
    }

    #[test]
    fn templates_substitute_and_escape() {
        let t = ArgvTemplate::parse(
            &s(&["tool", "--led={led1}", "{{x}}", "{rotary_deg}deg", "{out}"]),
            Step::Capture,
        )
        .unwrap();
        let v = Vars {
            led: 2,
            rotary_deg: 45.0,
            out: "/tmp/a b.png".into(),
            ..Vars::default()
        };
        let argv = t.expand(&v);
        assert_eq!(
            argv,
            ["tool", "--led=3", "{x}", "45deg", "/tmp/a b.png"].map(OsString::from)
        );
        assert_eq!(
            shell_quote(&argv),
            "tool --led=3 '{x}' 45deg '/tmp/a b.png'"
        );
        let v = Vars {
            theta_deg: 4.5,
            ..Vars::default()
        };
        let t = ArgvTemplate::parse(&s(&["x", "{theta_deg}"]), Step::SelectLed).unwrap();
        assert_eq!(t.expand(&v)[1], "4.5");
    }

    #[test]
    fn bad_templates_name_the_argument() {
        for (args, step, index, needle) in [
            (
                &["x", "{nope}"][..],
                Step::Capture,
                Some(1),
                "unknown placeholder {nope}",
            ),
            (&["x", "{out"][..], Step::Capture, Some(1), "unclosed"),
            (
                &["x", "a}b", "{out}"][..],
                Step::Capture,
                Some(1),
                "unmatched",
            ),
            (
                &["x", "{out}"][..],
                Step::Rotate,
                Some(1),
                "cannot be used in rotate",
            ),
            (&["x", "{led}"][..], Step::Capture, None, "{out}"),
            (&["{out}", "y"][..], Step::Capture, Some(0), "program"),
            (&[""][..], Step::Setup, Some(0), "program"),
            (&[][..], Step::Setup, None, "at least the program"),
        ] {
            let e = ArgvTemplate::parse(&s(args), step).unwrap_err();
            assert_eq!(e.index, index, "{args:?}: {e}");
            assert!(e.why.contains(needle), "{args:?}: {e}");
        }
    }

    #[test]
    fn settings_need_led_and_rotary_placeholders() {
        let raw = RawCommandSettings {
            capture: s(&["cam", "{out}"]),
            ..Default::default()
        };
        assert!(CommandSettings::from_raw(&raw, 1, 1).is_ok());
        let e = CommandSettings::from_raw(&raw, 3, 1).unwrap_err();
        assert_eq!(e.key, "capture");
        assert!(e.why.contains("3 LEDs"), "{e:?}");
        let raw = RawCommandSettings {
            select_led: Some(s(&["led", "{led}"])),
            ..raw
        };
        let e = CommandSettings::from_raw(&raw, 3, 8).unwrap_err();
        assert!(e.why.contains("8 turntable steps"), "{e:?}");
        let raw = RawCommandSettings {
            rotate: Some(s(&["table", "{rotary_deg}"])),
            retries: Some(-1),
            ..raw
        };
        assert_eq!(
            CommandSettings::from_raw(&raw, 3, 8).unwrap_err().key,
            "retries"
        );
        let raw = RawCommandSettings {
            retries: None,
            timeout_s: Some(0.0),
            ..raw
        };
        assert_eq!(
            CommandSettings::from_raw(&raw, 3, 8).unwrap_err().key,
            "timeout_s"
        );
        let raw = RawCommandSettings {
            timeout_s: None,
            image_format: Some("bmp".into()),
            ..raw
        };
        assert_eq!(
            CommandSettings::from_raw(&raw, 3, 8).unwrap_err().key,
            "image_format"
        );
        let raw = RawCommandSettings {
            image_format: Some("TIF".into()),
            transfer: Some("srgb".into()),
            ..raw
        };
        let ok = CommandSettings::from_raw(&raw, 3, 8).unwrap();
        assert_eq!(ok.image_format, "tif");
        assert_eq!(CommandSettings::from_raw(&ok.to_raw(), 3, 8).unwrap(), ok);
    }

    fn sh(script: &str) -> Vec<OsString> {
        ["sh", "-c", script].map(OsString::from).to_vec()
    }

    fn runner(timeout_s: f64, retries: u32) -> CommandRunner {
        CommandRunner {
            timeout: Duration::from_secs_f64(timeout_s),
            retries,
            retry_delay: Duration::ZERO,
        }
    }

    #[test]
    fn failures_show_the_command_and_its_stderr() {
        let never = AtomicBool::new(false);
        let mut retries = 0;
        let e = runner(10.0, 1)
            .run(
                Step::Rotate,
                &sh("echo 'motor: limit switch hit' >&2; exit 3"),
                &never,
                &mut || Ok(()),
                &mut |_, _| retries += 1,
            )
            .unwrap_err();
        let msg = e.to_string();
        assert_eq!(retries, 1);
        assert!(msg.contains("rotate command `sh -c"), "{msg}");
        assert!(msg.contains("exit status 3"), "{msg}");
        assert!(msg.contains("after 2 attempts"), "{msg}");
        assert!(msg.contains("motor: limit switch hit"), "{msg}");
        let e = runner(10.0, 0)
            .run(
                Step::Setup,
                &[OsString::from("/nonexistent/abtf-tool")],
                &never,
                &mut || Ok(()),
                &mut |_, _| {},
            )
            .unwrap_err();
        assert!(matches!(e, CommandError::Spawn { .. }), "{e}");
        assert!(e.to_string().contains("/nonexistent/abtf-tool"), "{e}");
    }

    #[test]
    fn a_hanging_command_and_its_children_are_killed() {
        let never = AtomicBool::new(false);
        let t0 = Instant::now();
        // The shell starts a child that holds stderr open: the group kill
        // must take both, or the reader would wait for the sleep.
        let e = runner(0.3, 0)
            .run(
                Step::Capture,
                &sh("echo warming up >&2; sleep 30 & wait"),
                &never,
                &mut || Ok(()),
                &mut |_, _| {},
            )
            .unwrap_err();
        let took = t0.elapsed().as_secs_f64();
        assert!(matches!(e, CommandError::Timeout { .. }), "{e}");
        assert!(e.to_string().contains("warming up"), "{e}");
        assert!(took < 5.0, "timeout took {took} s");
    }

    #[test]
    fn check_failures_are_retried_and_cancel_stops() {
        let never = AtomicBool::new(false);
        let mut calls = 0;
        runner(10.0, 2)
            .run(
                Step::Capture,
                &sh("true"),
                &never,
                &mut || {
                    calls += 1;
                    if calls < 3 {
                        Err("no image yet".into())
                    } else {
                        Ok(())
                    }
                },
                &mut |e, _| assert!(e.to_string().contains("no image yet"), "{e}"),
            )
            .unwrap();
        assert_eq!(calls, 3);
        let cancel = AtomicBool::new(true);
        let e = runner(10.0, 2)
            .run(
                Step::Capture,
                &sh("sleep 5"),
                &cancel,
                &mut || Ok(()),
                &mut |_, _| {},
            )
            .unwrap_err();
        assert!(e.is_cancelled(), "{e}");
    }
}
