//! The `passthrough` kind: every raw frame from its input to its outputs.

use magpipe_schemas::{FrameType, RawFrame};

use crate::kind::{Kind, NoParams, Port, Ports, StageContext};
use crate::stage::{PassThrough, StageError, StageStats};
use crate::transport::shm::Resume;

pub static KIND: Kind<NoParams> = Kind::new(
    "passthrough",
    "copies every frame of its input to its output",
    Ports::filter(&[Port::new("in", FrameType::Raw)], &[FrameType::Raw]),
    run,
);

fn run(ctx: &StageContext<'_>, _: NoParams) -> Result<StageStats, StageError> {
    ctx.run_filter(&mut PassThrough::<RawFrame>::default(), Resume::for_filter())
}
