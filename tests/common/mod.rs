//! Helpers shared by the integration tests.

use std::path::Path;
use std::process::Command;

/// Runs the contract checker on a `compare` results folder and asserts it
/// conforms, with the exit status `exit_code`. Uses the shared checker beside
/// the checkout when present, else the copy kept in `tests/tools/` (same
/// file) so a lone clone tests too.
pub fn check_results(dir: &Path, exit_code: i32) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let shared = root.join("../shared/tools/check-results");
    let tool = if shared.is_file() {
        shared
    } else {
        root.join("tests/tools/check-results")
    };
    let out = Command::new("python3")
        .arg(&tool)
        .arg(dir)
        .arg("--exit-code")
        .arg(exit_code.to_string())
        .output()
        .expect("python3 runs check-results");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "check-results {}: {text}{}",
        dir.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("conforms"), "{text}");
}
