//! The `magpipe` library: the stage kinds the binary runs, in a library so
//! that tests iterate every kind the binary knows.

pub mod kinds;
