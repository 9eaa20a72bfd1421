//! A custom stage over corrected frames, for the frame-type tests: copies
//! every frame from its input to its output.

use magpipe_pipeline::custom::run_custom_filter;
use magpipe_pipeline::stage::PassThrough;
use magpipe_schemas::CorrectedFrame;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    run_custom_filter(|_| Ok(PassThrough::<CorrectedFrame>::default()))
}
