//! The kinds that belong to the engine itself: a test source and a copy.
//! The instrument's kinds live with their algorithms under `stages/`.

pub mod passthrough;
pub mod test_signal;
