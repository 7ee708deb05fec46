//! Fuzz target: `abtf_inspect::bench::fuzz::lp_file` (see its docs). A panic,
//! or a property that failed (`Parsed::Bug`), is a crash.
#![no_main]

use abtf_inspect::bench::fuzz::{Parsed, lp_file};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Parsed::Bug(why) = lp_file(data) {
        panic!("{why}");
    }
});
