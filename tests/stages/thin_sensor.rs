//! A custom stage over pre-calibrated frames, for the calibration-chain
//! tests: marks sensor 2 dropped out on every odd `seq` (its vector NaN),
//! so what reads its output can be told from what reads its input.

use magpipe_pipeline::custom::run_custom_filter;
use magpipe_pipeline::stage::{Filter, StageError};
use magpipe_schemas::PrecalibratedFrame;
use magpipe_schemas::frame::flags;

struct Thin;

impl Filter for Thin {
    type In = PrecalibratedFrame;
    type Out = PrecalibratedFrame;
    fn process(&mut self, input: &[PrecalibratedFrame], out: &mut Vec<PrecalibratedFrame>) -> Result<(), StageError> {
        out.extend(input.iter().map(|f| {
            let mut f = *f;
            if f.seq % 2 == 1 {
                f.c_nt[1] = [f64::NAN; 3];
                f.misfit_nt[1] = f64::NAN;
                f.flags |= flags::dropout(1);
            }
            f
        }));
        Ok(())
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    run_custom_filter(|_| Ok(Thin))
}
