//! Data contracts of magpipe: the frame types that flow between stages, their
//! Arrow/Parquet schemas, CSV and Parquet readers and writers, the instrument
//! description and the calibration file.
//!
//! Units: fields in **nT**, lengths in m, time in s, moments in A·m²; angles
//! in radians inside files of this crate's TOML types, degrees only in
//! columns named `_deg`.

pub mod calibration;
pub mod columns;
pub mod error;
pub mod frame;
pub mod instrument;
pub mod io;
pub mod provenance;

pub use columns::{FileMeta, Record};
pub use error::SchemaError;
pub use frame::{CorrectedFrame, N_SENSORS, Phase, RawFrame, TargetFrame, TruthFrame};
