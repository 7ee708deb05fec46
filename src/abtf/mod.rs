//! The ABTF file: a 4D texture T[situation][v][u][channel], one plane per
//! lighting situation, specified in `docs/abtf-format.md`.
//!
//! Planes are independent on disk (own offset, own checksum) so a reader can
//! fetch one situation without touching the rest, and the writer can receive
//! planes in any order from parallel workers.

mod format;
mod reader;
mod writer;

pub use format::*;
pub use reader::AbtfReader;
pub use writer::AbtfWriter;
