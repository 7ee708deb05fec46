//! Fuzz target: `abtf_inspect::bench::fuzz::golden_reader` (see its docs). A panic,
//! or a property that failed (`Parsed::Bug`), is a crash.
#![no_main]

use abtf_inspect::bench::fuzz::{Parsed, golden_reader};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Parsed::Bug(why) = golden_reader(data) {
        panic!("{why}");
    }
});
