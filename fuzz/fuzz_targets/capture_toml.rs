//! Fuzz target: `abtf_inspect::bench::fuzz::capture_toml` (see its docs). A panic,
//! or a property that failed (`Parsed::Bug`), is a crash.
#![no_main]

use abtf_inspect::bench::fuzz::{Parsed, capture_toml};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Parsed::Bug(why) = capture_toml(data) {
        panic!("{why}");
    }
});
