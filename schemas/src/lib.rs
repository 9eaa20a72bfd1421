//! Data contracts of magpipe: the frame types that flow between stages and
//! their column contract, the instrument description and the calibration
//! file. With no features this crate needs only serde and toml, so an
//! algorithm crate built on it pulls no transport and no Parquet.
//!
//! Features: `io` — Arrow schemas, Parquet and CSV readers and writers
//! ([`io`]); `shm` — the frames are `ZeroCopySend`, for iceoryx2 shared memory.
//!
//! Units: fields in **nT**, lengths in m, time in s, moments in A·m²; angles
//! in radians inside files of this crate's TOML types, degrees only in
//! columns named `_deg`.

pub mod calibration;
pub mod columns;
pub mod error;
pub mod frame;
pub mod instrument;
#[cfg(feature = "io")]
pub mod io;
pub mod provenance;
pub mod solution;
pub mod units;

pub use columns::{FileMeta, Record};
pub use error::SchemaError;
pub use frame::{
    CorrectedFrame, FrameType, GeoFrame, GeoLineFrame, GeoTargetFrame, N_SENSORS, Name, NavFrame, Phase,
    PrecalibratedFrame, RawFrame, SensorFrame, TargetFrame, TruthFrame, target_quality,
};
pub use solution::{BaseRow, PoseRow, PrecalRow, StopRow};
