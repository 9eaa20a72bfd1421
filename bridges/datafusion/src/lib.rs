//! The survey correction as a function of a query engine (docs/engine.md,
//! "Archives past one host"): `magpipe_correct(seq, t_s, s1_x_nt, …,
//! s4_z_nt, flags, phase)`, a DataFusion scalar function that turns the
//! columns of recorded raw frames into a struct of the corrected frame's
//! columns (`corrected_frame`, docs/outputs.md), with a calibration bound
//! when it is made. DataFusion then runs it over any Parquet it can list —
//! an archive's `*/raw/part-*.parquet` — on every core, and Ballista
//! executors that register it run the same plan across hosts.
//!
//! Built with the feature `datafusion` only (DataFusion takes ten minutes
//! to build on two cores); the algorithm is the correction crate's, the
//! same code as the `correct` stage and `magpipe reprocess`.

#[cfg(feature = "datafusion")]
mod udf;
#[cfg(feature = "datafusion")]
pub use udf::{ARGUMENTS, CorrectUdf, correct_udf};
