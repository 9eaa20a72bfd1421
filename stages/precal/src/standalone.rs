//! The pre-calibration of a recorded sweep on its own (`magpipe precal`):
//! one to four sensors, whichever the recording has readings for, and the
//! calibration file's pre-calibration part as the result.

use magpipe_schemas::calibration::{Calibration, CalibrationKind, PRECAL_PARAMS, Provenance, SensorCalibration};
use magpipe_schemas::frame::{N_SENSORS, Phase, RawFrame, SensorFrame};
use nalgebra::Vector3;

use crate::{PrecalConfig, PrecalError, Precalibrator, Reference, SensorPrecal};

/// One sensor's pre-calibration, with its misfit before and after.
#[derive(Debug, Clone)]
pub struct SweepSensor {
    /// Position in the frame (0 for `s1_*`).
    pub index: usize,
    pub precal: SensorPrecal,
    /// RMS of `|Z| − T` (the readings as delivered) and of `|C| − T`, nT,
    /// over every usable sample (spikes included).
    pub before_rms_nt: f64,
    pub after_rms_nt: f64,
    pub usable: u64,
}

/// The pre-calibration of every sensor a sweep has readings for.
#[derive(Debug, Clone)]
pub struct SweepPrecal {
    pub sensors: Vec<SweepSensor>,
    /// Sensors left out, with the reason.
    pub skipped: Vec<(String, String)>,
    /// Frames of the sweep (phase `precal`).
    pub frames: u64,
    pub noise_nt: f64,
}

/// Pre-calibrates the sensors of `frames` (those of phase `precal`) that
/// have any finite reading; `ids` names `s1..`, in order.
pub fn precal_sweep(frames: &[RawFrame], ids: &[String], cfg: &PrecalConfig) -> Result<SweepPrecal, PrecalError> {
    let sweep: Vec<&RawFrame> = frames.iter().filter(|f| f.phase() == Some(Phase::Precal)).collect();
    let has_readings = |k: usize| sweep.iter().any(|f| f.b_nt[k].iter().any(|v| v.is_finite()));
    let (used, skipped): (Vec<usize>, Vec<usize>) = (0..ids.len().min(N_SENSORS)).partition(|&k| has_readings(k));
    if used.is_empty() {
        return Err(PrecalError::NoReadings { sensors: ids.join(", "), frames: sweep.len() as u64 });
    }
    if cfg.reference == Reference::Scalar && !sweep.iter().any(|f| f.scalar_nt.is_finite()) {
        return Err(PrecalError::Reference(
            "the sweep has no scalar_nt readings: give a fixed magnitude in nT or wmm:LAT,LON,ALT_M,YYYY-MM-DD".into(),
        ));
    }
    let slots: Vec<(usize, String)> = used.iter().map(|&k| (k, ids[k].clone())).collect();
    let mut p = Precalibrator::for_slots(cfg.clone(), &slots);
    for f in &sweep {
        p.push(f);
    }
    let solved = p.finish()?;
    let sensors = used
        .iter()
        .zip(solved)
        .map(|(&k, precal)| {
            let (mut before, mut after, mut n) = (0.0, 0.0, 0u64);
            for f in &sweep {
                let t = match cfg.reference {
                    Reference::Scalar => f.scalar_nt,
                    Reference::Fixed { magnitude_nt } => magnitude_nt,
                };
                if !SensorFrame::sensor_ok(*f, k) || !t.is_finite() {
                    continue;
                }
                let z = Vector3::from(f.b_nt[k]);
                before += (z.norm() - t).powi(2);
                after += (precal.correction.apply(&z).norm() - t).powi(2);
                n += 1;
            }
            let rms = |s: f64| (s / n.max(1) as f64).sqrt();
            SweepSensor { index: k, before_rms_nt: rms(before), after_rms_nt: rms(after), usable: n, precal }
        })
        .collect();
    Ok(SweepPrecal {
        sensors,
        skipped: skipped.iter().map(|&k| (ids[k].clone(), "no readings in the sweep".to_string())).collect(),
        frames: sweep.len() as u64,
        noise_nt: cfg.noise_nt,
    })
}

impl SweepPrecal {
    /// The calibration file's pre-calibration part: one `[[sensor]]` with
    /// `precal` per sensor calibrated, the first of them as base sensor.
    pub fn to_calibration(&self, instrument_id: &str, provenance: Provenance) -> Calibration {
        let base = self.sensors.first().map_or("", |s| s.precal.id.as_str());
        let mut cal = Calibration::new(CalibrationKind::Estimate, instrument_id, base, provenance);
        cal.sensors = self
            .sensors
            .iter()
            .map(|s| SensorCalibration {
                id: s.precal.id.clone(),
                precal: Some(s.precal.to_result()),
                pose: None,
                pose_variants: Vec::new(),
            })
            .collect();
        cal
    }

    /// Every parameter with σ, the misfit before and after, what was left
    /// out and why, as printed by `magpipe precal`.
    pub fn summary(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(s, "pre-calibration (docs/method.md §4) of {} sweep frames", self.frames);
        for x in &self.sensors {
            let p = &x.precal;
            let c = p.counts;
            let _ = writeln!(
                s,
                "{}: |C| − T RMS {:.1} nT before, {:.2} nT after, over {} usable samples",
                p.id, x.before_rms_nt, x.after_rms_nt, x.usable
            );
            let _ = writeln!(
                s,
                "  fit on {} samples: residual {:.2} nT (noise stated {} nT: σ below come from the residual), paper's linearised (6)-(7) {:.2} nT, {} iterations",
                c.used, p.residual_rms_nt, self.noise_nt, p.linearised_residual_rms_nt, p.iterations
            );
            let _ = writeln!(
                s,
                "  left out: {} flagged or not finite, {} without a reference magnitude, {} spikes (gate)",
                c.flagged, c.no_reference, c.gated
            );
            let _ = writeln!(s, "  {:<14} {:>14} {:>12}  σ ÷ σ alone", "parameter", "value", "σ");
            for (j, name) in PRECAL_PARAMS.iter().enumerate() {
                let _ = writeln!(
                    s,
                    "  {name:<14} {:>14.6e} {:>12.3e}  {:>6.2}",
                    p.correction.x[j], p.sigma[j], p.inflation[j]
                );
            }
        }
        for (id, why) in &self.skipped {
            let _ = writeln!(s, "{id}: not calibrated: {why}");
        }
        s
    }
}
