//! A custom stage built on the `magpipe-pipeline` API: each fluxgate channel
//! replaced by its moving average over the last `window` frames (a boxcar
//! low-pass). Started by `magpipe run` from a pipeline entry such as
//!
//! ```toml
//! [[stage]]
//! name = "smooth"
//! kind = "custom"
//! command = "moving-average"      # found beside the magpipe executable, or on PATH
//! inputs = ["raw"]
//! outputs = ["smooth"]
//! params = { window = 10 }
//! ```
//!
//! A NaN sample (a dropout) is left out of the average rather than poisoning it.

use std::collections::VecDeque;

use magpipe_pipeline::custom::run_custom_filter;
use magpipe_pipeline::stage::{Filter, StageError};
use magpipe_schemas::{N_SENSORS, RawFrame};

struct MovingAverage {
    window: usize,
    recent: VecDeque<[[f64; 3]; N_SENSORS]>,
}

impl Filter for MovingAverage {
    type In = RawFrame;
    type Out = RawFrame;

    fn process(&mut self, input: &[RawFrame], out: &mut Vec<RawFrame>) -> Result<(), StageError> {
        for f in input {
            if self.recent.len() == self.window {
                self.recent.pop_front();
            }
            self.recent.push_back(f.b_nt);
            let mut avg = *f;
            for (k, sensor) in avg.b_nt.iter_mut().enumerate() {
                for (a, value) in sensor.iter_mut().enumerate() {
                    let (sum, n) = self
                        .recent
                        .iter()
                        .map(|b| b[k][a])
                        .filter(|v| v.is_finite())
                        .fold((0.0, 0u32), |(s, n), v| (s + v, n + 1));
                    *value = if n > 0 { sum / f64::from(n) } else { f64::NAN };
                }
            }
            out.push(avg);
        }
        Ok(())
    }
}

/// `params` of the stage; a key it does not know is refused.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Params {
    /// Frames averaged (default 10).
    window: Option<u32>,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    run_custom_filter(|spec| {
        let p: Params = spec.params_as()?;
        let window = p.window.unwrap_or(10);
        if window < 1 {
            return Err(format!("stage `{}`: params.window must be at least 1", spec.name.get_ref()).into());
        }
        Ok(MovingAverage { window: window as usize, recent: VecDeque::new() })
    })
}
