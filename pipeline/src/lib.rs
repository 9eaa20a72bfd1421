//! The magpipe streaming engine.
//!
//! Stages exchange batches of fixed-size frames through a [`transport`]:
//! iceoryx2 shared memory between processes, or crossbeam channels between
//! threads. Every frame carries `seq`; every consumer checks it with a
//! [`SeqTracker`], so gaps, duplicates and reordering are reported, never
//! silently absorbed.

pub mod config;
pub mod custom;
pub mod env;
pub mod frames;
pub mod input;
mod introspect;
pub mod journal;
pub mod kind;
pub mod kinds;
pub mod launcher;
pub mod manifest;
pub mod process;
pub mod progress;
pub mod recorder;
pub mod rundir;
pub mod seq;
pub mod shutdown;
pub mod stage;
pub mod status;
pub mod transport;
pub mod validate;

pub use seq::{SeqEvent, SeqReport, SeqTracker};

/// The README's "Writing a stage" example, compiled as a doctest so that it
/// keeps building on this API.
#[cfg(doctest)]
#[doc = include_str!("../../README.md")]
struct ReadmeExamples;
