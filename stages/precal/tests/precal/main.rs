//! The pre-calibration against the twin, real sweeps and the coverage limits, as modules of one test binary.

mod coverage;
mod real_sweep;
mod twin_accuracy;
