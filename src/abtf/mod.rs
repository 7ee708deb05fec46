//! The ABTF file: a 4D texture T[situation][v][u][channel], one plane per
//! lighting situation, specified byte for byte in `docs/abtf-format.md`.
//!
//! Planes are independent on disk (own offset, own checksum) so a reader can
//! fetch one situation without touching the rest, and the writer can receive
//! planes in any order from parallel workers. Planes are 64-byte aligned so
//! f32 and f16 planes can be used in place from the memory mapping.

mod describe;
mod format;
mod mapguard;
mod reader;
mod sample;
mod writer;

pub use describe::describe;
pub use format::*;
pub use reader::AbtfReader;
pub(crate) use sample::f16_bytes_to_f32;
pub use writer::{AbtfWriter, cleanup_temp_files, write_abtf};
