//! abtf-inspect: surface-damage inspection from approximate BTFs.
//!
//! The data flow (see `docs/` and the shared DESIGN.md): a rig produces one
//! image per lighting situation ([`rig`]), [`build`] back-rotates and crops
//! them into an ABTF file ([`abtf`]), and later stages compare ABTFs against a
//! golden reference. [`lighting`] holds the angle conventions and the
//! interpolation weights every consumer shares; [`profile`] turns TOML into a
//! validated description of rig, acquisition and inspection.

pub mod abtf;
pub mod bench;
pub mod build;
pub mod calibrate;
pub mod eval;
pub mod fsutil;
pub mod golden;
pub mod history;
pub mod hsh;
pub mod image_buf;
pub mod inspect;
pub mod lighting;
pub mod profile;
pub mod ptm;
pub mod relight_eval;
pub mod render;
pub mod report;
pub mod resample;
pub mod rig;
pub mod textsafe;
pub mod tui;
