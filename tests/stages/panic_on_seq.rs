//! A custom stage for the supervisor tests: passes frames through and panics
//! on the frame whose `seq` is `params.panic_on`.

use magpipe_pipeline::custom::run_custom_filter;
use magpipe_pipeline::stage::{Filter, StageError};
use magpipe_schemas::RawFrame;

struct PanicOn(u64);

impl Filter for PanicOn {
    type In = RawFrame;
    type Out = RawFrame;
    fn process(&mut self, input: &[RawFrame], out: &mut Vec<RawFrame>) -> Result<(), StageError> {
        for f in input {
            assert!(f.seq != self.0, "deliberate panic on seq {}", f.seq);
            out.push(*f);
        }
        Ok(())
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    run_custom_filter(|spec| {
        let seq =
            spec.params.get_ref().get("panic_on").and_then(|v| v.as_integer()).ok_or("params.panic_on is required")?;
        Ok(PanicOn(seq as u64))
    })
}
