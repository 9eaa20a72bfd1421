//! The stage kinds this binary runs: one line per kind, each defined beside
//! its algorithm.

use magpipe_pipeline::kind::Registry;

pub static KINDS: Registry = Registry::new(&[
    &magpipe_twin::stage::KIND,
    &magpipe_pipeline::kinds::test_signal::KIND,
    &magpipe_acquisition::replay::KIND,
    &magpipe_acquisition::acquire::KIND,
    &magpipe_acquisition::acquire::NAV,
    &magpipe_pipeline::kinds::passthrough::KIND,
    &magpipe_correction::stage::KIND,
    &magpipe_locate::stage::KIND,
    &magpipe_georeference::stage::NAVIGATION,
    &magpipe_georeference::stage::GEOREFERENCE,
    &magpipe_georeference::stage::TARGETS,
    &magpipe_precal::stage::KIND,
    &magpipe_base_locator::stage::KIND,
    &magpipe_relative_pose::stage::KIND,
    #[cfg(feature = "zenoh")]
    &magpipe_zenoh::PUBLISH,
    #[cfg(feature = "zenoh")]
    &magpipe_zenoh::SUBSCRIBE,
]);
