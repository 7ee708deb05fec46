//! Fuzz target: `abtf_inspect::bench::fuzz::capture_csv` (see its docs). A panic,
//! or a property that failed (`Parsed::Bug`), is a crash.
#![no_main]

use abtf_inspect::bench::fuzz::{Parsed, capture_csv};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Parsed::Bug(why) = capture_csv(data) {
        panic!("{why}");
    }
});
