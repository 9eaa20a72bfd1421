//! The pre-calibration as a stream of frames (docs/method.md §4): raw frames
//! in, each sensor's pre-calibrated vector out. A frame's correction needs
//! the sweep's solution, so frames are held until the sweep is over (the
//! first frame of another phase after it, or the end of the stream); then
//! the held frames go out, and every later frame as it comes. Memory: the
//! frames of the sweep and what precedes it.

use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_schemas::frame::{Phase, PrecalibratedFrame, RawFrame, flags};
use magpipe_schemas::solution::PrecalRow;
use magpipe_schemas::{Name, SensorFrame};
use nalgebra::Vector3;

use crate::moments::Matrix9;
use crate::{Counts, PrecalConfig, PrecalError, Precalibrator, Reference, SensorPrecal};

/// What [`PrecalStream::push`] did with a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pushed {
    /// Held until the sweep's solution exists.
    Held,
    /// The sweep just ended: its solution exists now, and the held frames
    /// and this one went out.
    Solved,
    /// Pre-calibrated and out.
    Out,
}

pub struct PrecalStream {
    reference: Reference,
    /// The frame slot of each sensor solved.
    slots: Vec<usize>,
    precal: Option<Precalibrator>,
    solution: Option<Vec<SensorPrecal>>,
    held: Vec<RawFrame>,
    swept: bool,
    /// Sweep frames that came after the solution: not in it.
    late_sweep: u64,
}

impl PrecalStream {
    pub fn new(cfg: PrecalConfig, sensor_ids: &[String]) -> Self {
        let slots: Vec<(usize, String)> = sensor_ids.iter().cloned().enumerate().collect();
        Self::for_slots(cfg, &slots)
    }

    /// For some of the frame's sensors ([`Precalibrator::for_slots`]); the
    /// others stay NaN in the pre-calibrated frames.
    pub fn for_slots(cfg: PrecalConfig, slots: &[(usize, String)]) -> Self {
        let precal = Precalibrator::for_slots(cfg.clone(), slots);
        Self {
            reference: cfg.reference,
            slots: precal.slots(),
            precal: Some(precal),
            solution: None,
            held: Vec::new(),
            swept: false,
            late_sweep: 0,
        }
    }

    /// The sweep's solution, once it exists.
    pub fn solution(&self) -> Option<&[SensorPrecal]> {
        self.solution.as_deref()
    }

    /// The frame slot of each sensor of the solution.
    pub fn slots(&self) -> &[usize] {
        &self.slots
    }

    /// Every sensor solved on the sweep so far, while it runs (for a live view).
    pub fn snapshot(&self) -> Vec<Result<SensorPrecal, PrecalError>> {
        self.precal.as_ref().map(Precalibrator::snapshot).unwrap_or_default()
    }

    /// Frames held now.
    pub fn held(&self) -> usize {
        self.held.len()
    }

    pub fn push(&mut self, f: &RawFrame, out: &mut Vec<PrecalibratedFrame>) -> Result<Pushed, PrecalError> {
        let sweep = f.phase() == Some(Phase::Precal);
        if self.solution.is_some() {
            if sweep {
                self.late_sweep += 1;
                if self.late_sweep == 1 {
                    tracing::warn!(
                        seq = f.seq,
                        "pre-calibration frames after the sweep's solution are not used in it: record the whole sweep in one piece"
                    );
                }
            }
            out.push(self.apply(f));
            return Ok(Pushed::Out);
        }
        if sweep {
            self.swept = true;
        } else if self.swept {
            self.solve(out)?;
            out.push(self.apply(f));
            return Ok(Pushed::Solved);
        }
        if let Some(p) = self.precal.as_mut() {
            p.push(f);
        }
        self.held.push(*f);
        Ok(Pushed::Held)
    }

    /// At the end of the stream: solves if the sweep ran to the end, and
    /// sends what is held. `Solved` when the solution came only now.
    pub fn finish(&mut self, out: &mut Vec<PrecalibratedFrame>) -> Result<Pushed, PrecalError> {
        if self.solution.is_some() {
            return Ok(Pushed::Out);
        }
        self.solve(out)?;
        Ok(Pushed::Solved)
    }

    fn solve(&mut self, out: &mut Vec<PrecalibratedFrame>) -> Result<(), PrecalError> {
        let Some(p) = self.precal.take() else { return Ok(()) };
        self.solution = Some(p.finish()?);
        let held = std::mem::take(&mut self.held);
        out.extend(held.iter().map(|f| self.apply(f)));
        Ok(())
    }

    /// `C = T Z − X_o` per sensor (eq. 5) and `|C| − T`.
    fn apply(&self, f: &RawFrame) -> PrecalibratedFrame {
        let reference = match self.reference {
            Reference::Scalar if f.flags & flags::SCALAR_DROPOUT == 0 => f.scalar_nt,
            Reference::Scalar => f64::NAN,
            Reference::Fixed { magnitude_nt } => magnitude_nt,
        };
        let mut p = PrecalibratedFrame {
            seq: f.seq,
            t_s: f.t_s,
            scalar_nt: f.scalar_nt,
            azimuth_deg: f.azimuth_deg,
            moment_am2: f.moment_am2,
            flags: f.flags,
            phase: f.phase,
            ..Default::default()
        };
        let Some(solution) = &self.solution else { return p };
        for (&k, s) in self.slots.iter().zip(solution) {
            if !SensorFrame::sensor_ok(f, k) {
                continue;
            }
            let c = s.correction.apply(&Vector3::from(f.b_nt[k]));
            p.c_nt[k] = c.into();
            p.misfit_nt[k] = c.norm() - reference;
        }
        p
    }
}

impl SensorPrecal {
    /// The row form (the `precal` stream), for sensor number `index`.
    pub fn to_row(&self, index: usize) -> PrecalRow {
        PrecalRow {
            seq: index as u64,
            sensor: Name::truncated(&self.id),
            x: self.correction.x,
            sigma: self.sigma,
            covariance: std::array::from_fn(|i| std::array::from_fn(|j| self.covariance[(i, j)])),
            linearised: self.linearised.x,
            inflation: self.inflation,
            residual_rms_nt: self.residual_rms_nt,
            linearised_residual_rms_nt: self.linearised_residual_rms_nt,
            iterations: self.iterations as u64,
            frames_used: self.counts.used,
            flagged: self.counts.flagged,
            no_reference: self.counts.no_reference,
            gated: self.counts.gated,
        }
    }

    /// From the row form; `id` is the sensor's full id.
    pub fn from_row(r: &PrecalRow, id: &str) -> Self {
        Self {
            id: id.into(),
            correction: TriangularCorrection { x: r.x },
            covariance: Matrix9::from_fn(|i, j| r.covariance[i][j]),
            sigma: r.sigma,
            residual_rms_nt: r.residual_rms_nt,
            linearised: TriangularCorrection { x: r.linearised },
            linearised_residual_rms_nt: r.linearised_residual_rms_nt,
            iterations: r.iterations as usize,
            counts: Counts { used: r.frames_used, flagged: r.flagged, no_reference: r.no_reference, gated: r.gated },
            inflation: r.inflation,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_solution_survives_its_row_form_bit_for_bit() {
        let s = SensorPrecal {
            id: "fluxgate-1".into(),
            correction: TriangularCorrection { x: std::array::from_fn(|j| 1.0 / (j as f64 + 3.0)) },
            covariance: Matrix9::from_fn(|i, j| (i * 9 + j) as f64 * 1e-7 + 1e-3),
            sigma: std::array::from_fn(|j| j as f64 * 0.1),
            residual_rms_nt: 0.123456789,
            linearised: TriangularCorrection { x: std::array::from_fn(|j| -(j as f64) / 7.0) },
            linearised_residual_rms_nt: 20.5,
            iterations: 4,
            counts: Counts { used: 1000, flagged: 3, no_reference: 2, gated: 1 },
            inflation: std::array::from_fn(|j| 1.0 + j as f64 / 3.0),
        };
        assert_eq!(SensorPrecal::from_row(&s.to_row(2), "fluxgate-1"), s);
        assert_eq!(s.to_row(2).seq, 2);
    }
}
