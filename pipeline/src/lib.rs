//! The magpipe streaming engine.
//!
//! Every frame carries `seq`; every consumer checks it with a [`SeqTracker`]
//! so gaps, duplicates and reordering are reported, never silently absorbed.

pub mod seq;

pub use seq::{SeqEvent, SeqReport, SeqTracker};
