//! Inspection: compare a part's ABTF against a golden reference.
//!
//! The part never sits on the turntable exactly where the golden part sat, and
//! every later step (per-pixel, per-situation deviation) compares pixels at
//! the same ABTF coordinates, so the first step is [`register()`]: find the rigid
//! placement error `golden_from_sample` to a small fraction of a pixel, then
//! warp every plane of the sample into the golden frame.

pub mod angular;
pub mod register;

pub use register::{
    RegisterError, RegisterOptions, RegistrationResult, Representation, Rigid, RotationSource,
    register, register_with_angular, warp_rigid, warp_rigid_into,
};

pub mod coherent;
pub mod compare;
pub mod defects;
pub mod deviation;
pub mod fused;
pub mod normalize;
pub mod output;
pub mod planes;
pub mod select;
pub mod verdict;
pub mod warp;

pub use compare::{CompareError, CompareOptions, CompareResult, compare};
pub use defects::{Defect, DefectClass};
pub use verdict::Verdict;
