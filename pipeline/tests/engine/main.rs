//! The engine's integration tests, as modules of one test binary.

mod modules;
mod stages;
mod transport_conformance;
