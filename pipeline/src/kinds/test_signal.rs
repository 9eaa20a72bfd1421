//! The `test-signal` source: frames whose every value is a function of
//! `seq`, so a test can check each recorded frame against its expected
//! value without keeping a copy of the stream.

use magpipe_schemas::frame::{N_SENSORS, Phase};
use magpipe_schemas::{FrameType, RawFrame};
use serde::Deserialize;

use crate::kind::{Kind, ParamContext, ParamProblem, Params, Ports, StageContext};
use crate::stage::{Source, StageError, StageStats};

pub static KIND: Kind<TestSignalParams> = Kind::new(
    "test-signal",
    "synthetic raw frames whose values are a known function of `seq` (`magpipe_pipeline::kinds::test_signal`), for load and fault tests of your own chains, at full speed or paced",
    Ports::source(&[FrameType::Raw]),
    run,
);

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TestSignalParams {
    /// Frames in the stream.
    pub frames: u64,
    /// Frames per second; full speed when absent.
    pub rate_hz: Option<f64>,
}

impl Params for TestSignalParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        ctx.within_opt("rate_hz", self.rate_hz, 1e-3, 1e7, "Hz")
    }
}

fn run(ctx: &StageContext<'_>, p: TestSignalParams) -> Result<StageStats, StageError> {
    let paced = p.rate_hz.map(|r| (std::time::Instant::now(), r));
    ctx.run_source(&mut TestSignalSource { next: 0, frames: p.frames, paced })
}

/// Frames whose every value is a known function of `seq`, as fast as the
/// consumers take them or at `rate_hz`.
struct TestSignalSource {
    next: u64,
    frames: u64,
    paced: Option<(std::time::Instant, f64)>,
}

impl TestSignalSource {
    /// Frames due now: all there are at full speed (in batches), or what
    /// the rate makes due, after a sleep if none is.
    fn due(&mut self) -> usize {
        let batch = match self.paced {
            None => 4096,
            Some((start, rate_hz)) => {
                let due = (start.elapsed().as_secs_f64() * rate_hz) as u64;
                if due <= self.next {
                    std::thread::sleep(std::time::Duration::from_secs_f64(1.0 / rate_hz));
                }
                due.saturating_sub(self.next).clamp(1, 4096)
            }
        };
        ((self.next + batch).min(self.frames) - self.next) as usize
    }
}

impl Source for TestSignalSource {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        let end = self.next + self.due() as u64;
        out.extend((self.next..end).map(frame));
        self.next = end;
        Ok(self.next < self.frames)
    }
    fn next_len(&mut self) -> Option<usize> {
        Some(self.due())
    }
    fn next_into(&mut self, out: &mut [RawFrame]) -> Result<(), StageError> {
        for (slot, seq) in out.iter_mut().zip(self.next..) {
            *slot = frame(seq);
        }
        self.next += out.len() as u64;
        Ok(())
    }
}

/// Frames between two anomalies of the test signal.
pub const ANOMALY_EVERY: u64 = 20_000;
/// Frames an anomaly lasts.
pub const ANOMALY_FRAMES: u64 = 1_000;

/// Frame `seq` of the test signal, 400 Hz, survey phase: a uniform field
/// (20 000, 5 000, 40 000 nT) with a small ramp per axis, and every
/// [`ANOMALY_EVERY`] frames a smooth 500 nT bump that differs from sensor to
/// sensor (a gradient, so `locate` finds passes).
pub fn frame(seq: u64) -> RawFrame {
    let mut f = RawFrame { seq, t_s: seq as f64 / 400.0, scalar_nt: 45_000.0, ..Default::default() };
    let ramp = (seq % 1000) as f64 * 0.1;
    let phase = seq % ANOMALY_EVERY;
    let bump = if phase < ANOMALY_FRAMES {
        500.0 * (std::f64::consts::PI * phase as f64 / ANOMALY_FRAMES as f64).sin().powi(2)
    } else {
        0.0
    };
    for k in 0..N_SENSORS {
        let d = k as f64 - 1.5;
        let anomaly = [bump * d, 0.5 * bump * d * d, -0.3 * bump * d];
        for (a, base) in [20_000.0, 5_000.0, 40_000.0].into_iter().enumerate() {
            f.b_nt[k][a] = base + ramp * (a + 1) as f64 + anomaly[a];
        }
    }
    f.set_phase(Phase::Survey);
    f
}

#[cfg(test)]
mod tests {
    #[test]
    fn frames_differ_from_their_neighbours_and_anomalies_differ_between_sensors() {
        let (a, b) = (super::frame(10), super::frame(11));
        assert_eq!(a.seq, 10);
        assert!(a.b_nt != b.b_nt && a.t_s < b.t_s);
        let quiet = super::frame(5_000);
        assert!(quiet.b_nt.iter().all(|s| s == &quiet.b_nt[0]), "uniform between anomalies");
        let peak = super::frame(500);
        assert!((peak.b_nt[0][0] - peak.b_nt[3][0]).abs() > 1000.0, "a gradient in an anomaly");
    }
}
