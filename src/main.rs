//! `abtf-inspect`: thin binary over the `abtf_inspect` library.
//!
//! Parses arguments, calls the library, prints the error chain with `{:#}`
//! and maps outcomes to the exit status contract (0 ok / pass, 1 fail, 2 error).

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    quiet_mesa_runtime_dir();
    cli::main_with_args(std::env::args_os())
}

/// Mesa's Vulkan and GL drivers print "error: XDG_RUNTIME_DIR is invalid or
/// not set" on every adapter probe when the variable is missing (a headless
/// line PC, a CI runner, a service), which reads like a failure of ours in
/// the middle of a report. Give it a private runtime directory when there is
/// none, before any thread exists.
fn quiet_mesa_runtime_dir() {
    #[cfg(unix)]
    {
        use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
        if std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| std::path::Path::new(&d).is_dir()) {
            return;
        }
        // SAFETY: getuid has no preconditions.
        let uid = unsafe { libc::getuid() };
        let dir = std::env::temp_dir().join(format!("abtf-inspect-runtime-{uid}"));
        let _ = std::fs::DirBuilder::new().mode(0o700).create(&dir);
        // Use it only if it is ours and private (XDG's requirement).
        let ok = std::fs::symlink_metadata(&dir)
            .is_ok_and(|m| m.is_dir() && m.uid() == uid && m.permissions().mode() & 0o077 == 0);
        if ok {
            // SAFETY: called first thing in main, before any thread is
            // spawned, so no other thread reads the environment meanwhile.
            unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
        }
    }
}
