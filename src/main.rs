//! `abtf-inspect`: thin binary over the `abtf_inspect` library.
//!
//! Parses arguments, calls the library, prints the error chain with `{:#}`
//! and maps outcomes to the exit status contract (0 ok / pass, 1 fail, 2 error).

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    cli::main_with_args(std::env::args_os())
}
