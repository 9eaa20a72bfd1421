//! The integration tests of the `magpipe` binary and its pipelines, as
//! modules of one test binary: each binary links the whole engine, so one
//! instead of fourteen saves most of the test build (issue 30).

mod support;

mod acquire;
mod calibration;
mod calibration_chain;
mod chaos;
mod cli;
mod docs;
mod false_gradient;
mod faults;
mod georeference;
// Two `magpipe run --host` processes on loopback, the link cut mid-run.
#[cfg(feature = "zenoh")]
mod hosts;
mod maps;
mod params;
mod power_cut;
mod precal_cli;
mod report;
mod reprocess;
mod run;
mod survey_targets;
