//! The magpipe streaming engine.
//!
//! Stages exchange batches of fixed-size frames through a [`transport`]:
//! iceoryx2 shared memory between processes, or crossbeam channels between
//! threads. Every frame carries `seq`; every consumer checks it with a
//! [`SeqTracker`], so gaps, duplicates and reordering are reported, never
//! silently absorbed.

pub mod config;
pub mod custom;
pub mod launcher;
pub mod manifest;
pub mod recorder;
pub mod rundir;
pub mod seq;
pub mod shutdown;
pub mod stage;
pub mod status;
pub mod transport;

pub use seq::{SeqEvent, SeqReport, SeqTracker};
