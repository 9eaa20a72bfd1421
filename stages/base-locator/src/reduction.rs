//! Reduction of the bench frames at each stop to the source field
//! (docs/method.md §5, first step).
//!
//! Within one stop every field component of every sensor is regressed on the
//! recorded moment `moment_am2` with an intercept: `Z = a + s·m`. The slope
//! `s` is the source field per unit measured moment; the intercept `a` is
//! what does not follow the source — the Earth field — so DC on/off and AC
//! sources are treated alike, and the residual scatter gives each stop its
//! own noise estimate. The reduction takes raw or pre-calibrated frames
//! ([`SensorFrame`]); since the pre-calibration `C = T Z − X_o` is affine,
//! the calibrated slope of raw sums is `T s` and the calibrated intercept
//! `T a − X_o` ([`SensorStop::calibrated`]); the calibration chain reduces
//! pre-calibrated frames, whose stops are already calibrated
//! ([`TriangularCorrection::identity`]).

use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_physics::spike_gate::{GateConfig, HampelGate};
#[cfg(test)]
use magpipe_schemas::frame::RawFrame;
use magpipe_schemas::frame::{N_SENSORS, Phase, SensorFrame};
use nalgebra::{Matrix3, Vector3};

/// Running regression sums of one sensor in one stop, about a reference
/// sample so the sums stay small.
#[derive(Debug, Clone, Default)]
struct Sums {
    n: f64,
    m: f64,
    mm: f64,
    z: Vector3<f64>,
    mz: Vector3<f64>,
    zz: Matrix3<f64>,
    z_ref: Option<Vector3<f64>>,
}

impl Sums {
    fn push(&mut self, z: &Vector3<f64>, m: f64) {
        let z = z - *self.z_ref.get_or_insert(*z);
        self.n += 1.0;
        self.m += m;
        self.mm += m * m;
        self.z += z;
        self.mz += z * m;
        self.zz += z * z.transpose();
    }
}

/// The regression of one sensor in one stop, raw units (nT, passport
/// conversion).
#[derive(Debug, Clone, PartialEq)]
pub struct SensorStop {
    pub frames: u64,
    /// `Σ (m − m̄)²`, (A·m²)².
    pub sxx: f64,
    pub mean_moment_am2: f64,
    /// nT per A·m².
    pub slope: Vector3<f64>,
    /// nT, at zero moment.
    pub intercept: Vector3<f64>,
    /// Covariance of one residual, nT².
    pub residual_cov: Matrix3<f64>,
}

/// One sensor's stop after its pre-calibration: the source field per unit
/// moment and the Earth field in the sensor's calibrated axes, with their
/// covariances.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibratedStop {
    pub slope: Vector3<f64>,
    pub slope_cov: Matrix3<f64>,
    pub intercept: Vector3<f64>,
    pub intercept_cov: Matrix3<f64>,
}

impl SensorStop {
    /// The same regression with `c` applied to the readings it was made of.
    pub fn through(&self, c: &TriangularCorrection) -> SensorStop {
        let t = c.matrix();
        SensorStop {
            slope: t * self.slope,
            intercept: t * self.intercept - c.offset_nt(),
            residual_cov: t * self.residual_cov * t.transpose(),
            ..self.clone()
        }
    }

    pub fn calibrated(&self, c: &TriangularCorrection) -> CalibratedStop {
        let s = self.through(c);
        let n = self.frames as f64;
        CalibratedStop {
            slope: s.slope,
            slope_cov: s.residual_cov / self.sxx,
            intercept: s.intercept,
            intercept_cov: s.residual_cov * (1.0 / n + self.mean_moment_am2.powi(2) / self.sxx),
        }
    }
}

/// One stop of the turn.
#[derive(Debug, Clone, PartialEq)]
pub struct StopData {
    /// Encoder azimuth, deg.
    pub azimuth_deg: f64,
    pub t_start_s: f64,
    /// Mean time of the stop's frames, s.
    pub t_mean_s: f64,
    pub frames: u64,
    /// Per sensor; `None` when the sensor had too few usable frames.
    pub sensors: Vec<Option<SensorStop>>,
}

impl StopData {
    /// The same stop with each sensor's correction applied to its readings
    /// (`None`: left as it is).
    pub fn through(&self, corrections: &[Option<TriangularCorrection>]) -> StopData {
        let sensors = self
            .sensors
            .iter()
            .zip(corrections)
            .map(|(stop, c)| stop.as_ref().map(|st| c.as_ref().map_or_else(|| st.clone(), |c| st.through(c))))
            .collect();
        StopData { sensors, ..self.clone() }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReductionConfig {
    /// A new stop begins when the encoder moves by more than this, deg.
    pub stop_tolerance_deg: f64,
    pub min_stop_frames: u64,
    /// A stop whose moment varies by less than this RMS, A·m², carries no
    /// source signal.
    pub min_moment_rms_am2: f64,
    /// Spike gate on the three axes and the moment.
    pub gate: Option<GateConfig>,
}

impl ReductionConfig {
    /// For the bench of `inst`: a stop ends when the encoder moves by more
    /// than 0.05°, at least 20 frames, a moment that varies by 0.1 % of the
    /// nominal, and a spike gate at 8× the fluxgate noise (1 % of the
    /// nominal moment on the moment channel).
    pub fn for_instrument(inst: &magpipe_schemas::instrument::Instrument) -> Self {
        let floor = 8.0 * inst.noise.fluxgate_nt.max(1e-3);
        Self {
            stop_tolerance_deg: 0.05,
            min_stop_frames: 20,
            min_moment_rms_am2: 1e-3 * inst.bench.moment_am2,
            gate: Some(GateConfig {
                half_window: 5,
                k: 6.0,
                floor: [floor, floor, floor, 0.01 * inst.bench.moment_am2],
            }),
        }
    }
}

/// Counts over the bench phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReductionCounts {
    pub frames: u64,
    /// Sensor samples skipped: saturated, dropped out or non-finite.
    pub flagged: u64,
    /// Frames without a finite moment or azimuth.
    pub no_moment: u64,
    /// Sensor samples rejected by the spike gate.
    pub gated: u64,
    /// Stops left out: too short or without moment variation.
    pub stops_unusable: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum ReductionError {
    #[error(
        "the session has no bench frames (phase `bench` with a finite azimuth_deg and moment_am2); a sweep alone is pre-calibrated with `magpipe precal SWEEP --reference … --out precal.toml`"
    )]
    NoBenchFrames,
    #[error(
        "no bench stop has a varying source moment ({stops} stops): moment_am2 must switch (DC on/off) or alternate (AC) within each stop — is the moment column recorded?"
    )]
    NoModulation { stops: usize },
}

struct Current {
    azimuth_deg: f64,
    t_start_s: f64,
    t_sum_s: f64,
    frames: u64,
    sums: Vec<Sums>,
    gates: Vec<Option<HampelGate>>,
}

/// Streaming reduction: push frames, then [`BenchReducer::finish`].
pub struct BenchReducer {
    cfg: ReductionConfig,
    current: Option<Current>,
    stops: Vec<StopData>,
    counts: ReductionCounts,
}

impl BenchReducer {
    pub fn new(cfg: ReductionConfig) -> Self {
        Self { cfg, current: None, stops: Vec::new(), counts: ReductionCounts::default() }
    }

    pub fn counts(&self) -> ReductionCounts {
        self.counts
    }

    /// Takes a frame; frames of other phases are ignored.
    pub fn push<F: SensorFrame>(&mut self, f: &F) {
        if f.phase() != Some(Phase::Bench) {
            return;
        }
        self.counts.frames += 1;
        let (azimuth_deg, moment_am2) = (f.azimuth_deg(), f.moment_am2());
        if !(azimuth_deg.is_finite() && moment_am2.is_finite()) {
            self.counts.no_moment += 1;
            return;
        }
        let moved = self.current.as_ref().is_none_or(|c| {
            let d = (azimuth_deg - c.azimuth_deg + 180.0).rem_euclid(360.0) - 180.0;
            d.abs() > self.cfg.stop_tolerance_deg
        });
        if moved {
            self.close_stop();
            self.current = Some(Current {
                azimuth_deg,
                t_start_s: f.t_s(),
                t_sum_s: 0.0,
                frames: 0,
                sums: vec![Sums::default(); N_SENSORS],
                gates: (0..N_SENSORS).map(|_| self.cfg.gate.map(HampelGate::new)).collect(),
            });
        }
        let Some(c) = self.current.as_mut() else { return };
        c.frames += 1;
        c.t_sum_s += f.t_s();
        for k in 0..N_SENSORS {
            if !f.sensor_ok(k) {
                self.counts.flagged += 1;
                continue;
            }
            let z = f.vector_nt(k);
            let sample = [z[0], z[1], z[2], moment_am2];
            let decided = match c.gates[k].as_mut() {
                Some(g) => g.push(sample),
                None => Some((sample, true)),
            };
            if let Some((s, ok)) = decided {
                take(&mut c.sums[k], &mut self.counts, s, ok);
            }
        }
    }

    fn close_stop(&mut self) {
        let Some(mut c) = self.current.take() else { return };
        for k in 0..N_SENSORS {
            if let Some(g) = c.gates[k].as_mut() {
                for (s, ok) in g.flush() {
                    take(&mut c.sums[k], &mut self.counts, s, ok);
                }
            }
        }
        let sensors: Vec<Option<SensorStop>> = c.sums.iter().map(|s| regress(s, &self.cfg)).collect();
        if sensors.iter().all(Option::is_none) {
            self.counts.stops_unusable += 1;
            return;
        }
        self.stops.push(StopData {
            azimuth_deg: c.azimuth_deg,
            t_start_s: c.t_start_s,
            t_mean_s: c.t_sum_s / c.frames.max(1) as f64,
            frames: c.frames,
            sensors,
        });
    }

    pub fn finish(mut self) -> Result<(Vec<StopData>, ReductionCounts), ReductionError> {
        self.close_stop();
        if self.counts.frames == self.counts.no_moment {
            return Err(ReductionError::NoBenchFrames);
        }
        if self.stops.is_empty() {
            return Err(ReductionError::NoModulation { stops: self.counts.stops_unusable as usize });
        }
        Ok((self.stops, self.counts))
    }
}

fn take(sums: &mut Sums, counts: &mut ReductionCounts, s: [f64; 4], ok: bool) {
    if ok {
        sums.push(&Vector3::new(s[0], s[1], s[2]), s[3]);
    } else {
        counts.gated += 1;
    }
}

fn regress(s: &Sums, cfg: &ReductionConfig) -> Option<SensorStop> {
    if (s.n as u64) < cfg.min_stop_frames.max(3) {
        return None;
    }
    let n = s.n;
    let m_mean = s.m / n;
    let sxx = s.mm - s.m * m_mean;
    if sxx.is_nan() || sxx / n < cfg.min_moment_rms_am2.powi(2) {
        return None;
    }
    let z_mean = s.z / n;
    let sxz = s.mz - z_mean * s.m;
    let slope = sxz / sxx;
    let intercept = z_mean - slope * m_mean;
    // Residual scatter: S_zz − s sᵀ S_xx, over n − 2 degrees of freedom.
    let szz = s.zz - z_mean * s.z.transpose();
    let residual_cov = (szz - slope * slope.transpose() * sxx) / (n - 2.0);
    Some(SensorStop {
        frames: n as u64,
        sxx,
        mean_moment_am2: m_mean,
        slope,
        intercept: intercept + s.z_ref.unwrap_or_default(),
        residual_cov,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regression_recovers_slope_intercept_and_noise() {
        // Independent truth: z = a + s·m exactly, plus a known ±δ alternation.
        let (a, s) = (Vector3::new(17_000.0, -2_000.0, 48_000.0), Vector3::new(12.5, -0.4, 3.0));
        let mut r = BenchReducer::new(ReductionConfig {
            stop_tolerance_deg: 0.05,
            min_stop_frames: 10,
            min_moment_rms_am2: 1.0,
            gate: None,
        });
        for i in 0..400u64 {
            let m = if (i / 50) % 2 == 0 { 100.0 } else { 0.0 };
            let noise = if i % 2 == 0 { 0.5 } else { -0.5 };
            let z = a + s * m + Vector3::repeat(noise);
            let mut f =
                RawFrame { seq: i, azimuth_deg: if i < 200 { 0.0 } else { 30.0 }, moment_am2: m, ..Default::default() };
            f.set_phase(Phase::Bench);
            for k in 0..N_SENSORS {
                f.b_nt[k] = z.into();
            }
            r.push(&f);
        }
        let (stops, counts) = r.finish().unwrap();
        assert_eq!(stops.len(), 2);
        assert_eq!(counts.frames, 400);
        let st = stops[1].sensors[2].as_ref().unwrap();
        assert_eq!(st.frames, 200);
        assert!((st.slope - s).norm() < 1e-9 && (st.intercept - a).norm() < 1e-7, "{} {}", st.slope, st.intercept);
        // Variance 0.25 per axis, fully correlated across axes, n − 2 dof.
        assert!((st.residual_cov[(0, 1)] - 0.25 * 200.0 / 198.0).abs() < 1e-9, "{}", st.residual_cov);
    }

    #[test]
    fn a_constant_moment_is_refused() {
        let mut r = BenchReducer::new(ReductionConfig {
            stop_tolerance_deg: 0.05,
            min_stop_frames: 10,
            min_moment_rms_am2: 1.0,
            gate: None,
        });
        for i in 0..100u64 {
            let mut f = RawFrame { seq: i, azimuth_deg: 0.0, moment_am2: 100.0, ..Default::default() };
            f.set_phase(Phase::Bench);
            r.push(&f);
        }
        let e = r.finish().unwrap_err().to_string();
        assert!(e.contains("moment_am2"), "{e}");
    }
}
