//! A SIGBUS handler for the readers' memory mappings.
//!
//! Why: an ABTF is mapped, not read, so that opening a 24 GiB file costs a
//! header parse. When another program truncates a mapped file (a copy over
//! it in place, a full disk on a network share), touching a page past the
//! new end raises SIGBUS, which kills the process without a word. The
//! handler here turns that into a named error: it maps a zero page over the
//! faulting page of a registered mapping, marks the mapping as faulted and
//! returns, so the access reads zeros (which fail the plane's checksum when
//! the plane is first read), and the reader's `check_unchanged` reports the
//! file as changed while it was read, before any verdict is written. A
//! fault outside every registered mapping is not ours: the default action
//! is restored and the fault repeats, killing the process as before.
//!
//! The handler only reads atomics and calls `mmap`, a plain system call.

use std::sync::Once;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// Mappings watched at once (readers beyond it are not guarded).
const SLOTS: usize = 512;

struct Slot {
    start: AtomicUsize,
    len: AtomicUsize,
    faulted: AtomicBool,
}

#[allow(clippy::declare_interior_mutable_const, reason = "array initializer")]
const EMPTY: Slot = Slot {
    start: AtomicUsize::new(0),
    len: AtomicUsize::new(0),
    faulted: AtomicBool::new(false),
};

static SLOTS_TABLE: [Slot; SLOTS] = [EMPTY; SLOTS];
static PAGE: AtomicUsize = AtomicUsize::new(4096);
static INSTALL: Once = Once::new();

/// A watched mapping; unregistered on drop.
#[derive(Debug)]
pub(crate) struct Guard {
    slot: Option<usize>,
}

impl Guard {
    /// Watch `len` bytes mapped at `ptr`.
    pub(crate) fn register(ptr: *const u8, len: usize) -> Self {
        install();
        if len == 0 {
            return Self { slot: None };
        }
        for (i, s) in SLOTS_TABLE.iter().enumerate() {
            // Claim a free slot: len 0 → usize::MAX (busy), then fill it in.
            if s.len
                .compare_exchange(0, usize::MAX, Ordering::AcqRel, Ordering::Relaxed)
                .is_ok()
            {
                s.faulted.store(false, Ordering::SeqCst);
                s.start.store(ptr as usize, Ordering::SeqCst);
                s.len.store(len, Ordering::SeqCst);
                return Self { slot: Some(i) };
            }
        }
        Self { slot: None }
    }

    /// Whether a page of the mapping faulted (the file shrank under it).
    pub(crate) fn faulted(&self) -> bool {
        self.slot
            .is_some_and(|i| SLOTS_TABLE[i].faulted.load(Ordering::SeqCst))
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(i) = self.slot {
            let s = &SLOTS_TABLE[i];
            s.start.store(0, Ordering::SeqCst);
            s.len.store(0, Ordering::SeqCst);
        }
    }
}

#[cfg(target_os = "linux")]
fn install() {
    INSTALL.call_once(|| {
        // SAFETY: sysconf and sigaction with a valid, zero-initialised
        // action whose handler has the SA_SIGINFO signature.
        unsafe {
            let page = libc::sysconf(libc::_SC_PAGESIZE);
            if page > 0 {
                PAGE.store(page as usize, Ordering::SeqCst);
            }
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_sigbus as *const () as libc::sighandler_t;
            action.sa_flags = libc::SA_SIGINFO | libc::SA_NODEFER;
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(libc::SIGBUS, &action, std::ptr::null_mut());
        }
    });
}

#[cfg(not(target_os = "linux"))]
fn install() {
    INSTALL.call_once(|| {
        let _ = &PAGE;
    });
}

#[cfg(target_os = "linux")]
extern "C" fn on_sigbus(_sig: libc::c_int, info: *mut libc::siginfo_t, _ctx: *mut libc::c_void) {
    // SAFETY: the kernel passes a valid siginfo for SA_SIGINFO handlers.
    let addr = unsafe { (*info).si_addr() } as usize;
    for s in &SLOTS_TABLE {
        let len = s.len.load(Ordering::SeqCst);
        if len == 0 || len == usize::MAX {
            continue;
        }
        let start = s.start.load(Ordering::SeqCst);
        if addr >= start && addr < start.saturating_add(len) {
            let page = PAGE.load(Ordering::SeqCst);
            let at = addr & !(page - 1);
            // SAFETY: replaces one page of our own read-only file mapping
            // with zeros; the mapping stays valid until its reader drops it
            // (munmap of the whole range also removes this page).
            let p = unsafe {
                libc::mmap(
                    at as *mut libc::c_void,
                    page,
                    libc::PROT_READ,
                    libc::MAP_PRIVATE | libc::MAP_ANONYMOUS | libc::MAP_FIXED,
                    -1,
                    0,
                )
            };
            if p != libc::MAP_FAILED {
                s.faulted.store(true, Ordering::SeqCst);
                return;
            }
            break;
        }
    }
    // Not ours (or the page could not be replaced): the default action,
    // which the repeated fault then takes.
    // SAFETY: signal() with SIG_DFL is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGBUS, libc::SIG_DFL);
    }
}
