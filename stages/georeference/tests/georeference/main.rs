//! Georeferencing and the survey's targets against the twin, as modules of one test binary.

mod grid_survey;
mod line_sources;
mod support;
mod world_frame;
