//! Stage 1 of the calibration, docs/method.md §4: the nine-parameter scalar
//! pre-calibration of each vector sensor (eq. 5), from frames of the
//! pre-calibration sweep.
//!
//! Frames stream in; each sensor keeps constant-size sums ([`moments`]) from
//! which the paper's linearised normal equations (6)–(7) *and* the exact
//! non-linear problem `Σ (|C|² − T²)² → min` are solved at any time: the
//! paper's solution starts Gauss–Newton, which runs to convergence, so the
//! result does not keep the ~20 nT linearisation error. Spikes are removed by
//! a spike gate (`magpipe_physics::spike_gate`) and counted; flagged and non-finite samples are
//! skipped and counted. Standard errors come from the final normal matrix
//! scaled by the residual variance. A coverage check refuses a sweep whose
//! orientations do not determine all nine parameters (eq. 7a), naming the
//! turn it lacks; readings and reference in different units are refused.
//!
//! The reference magnitude `T` is the scalar magnetometer, or a fixed value
//! (from the configuration, or from the World Magnetic Model at the site and
//! date: [`Reference::from_site`]).

pub mod moments;
#[cfg(feature = "stage")]
pub mod stage;
pub mod standalone;
pub mod stream;

use magpipe_physics::geomagnetic::{Site, wmm_ned_nt};
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_schemas::calibration::{PRECAL_PARAMS, Param, PrecalResult};
use magpipe_schemas::frame::{N_SENSORS, Phase, RawFrame, flags};
use nalgebra::Vector3;

use magpipe_physics::spike_gate::{CHANNELS, GateConfig, HampelGate};
use moments::{Matrix9, Moments, Vector9};

/// Where the reference magnitude `T` of eq. (4) comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reference {
    /// The scalar (quantum) magnetometer of each frame.
    Scalar,
    /// A constant magnitude, nT (no scalar sensor).
    Fixed { magnitude_nt: f64 },
}

impl Reference {
    /// The WMM magnitude at a site and date.
    pub fn from_site(site: &Site) -> Result<Self, PrecalError> {
        let b = wmm_ned_nt(site).map_err(PrecalError::Reference)?;
        Ok(Reference::Fixed { magnitude_nt: b.norm() })
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct PrecalConfig {
    pub reference: Reference,
    /// Expected white noise of `|C| − T` (fluxgate and reference together),
    /// nT: only a prior, the spike gate's floor and first guess (σ come from
    /// the fit's residual, the coverage check from the attitudes).
    pub noise_nt: f64,
    /// Spike gate; `None` turns it off.
    pub gate: Option<GateConfig>,
    /// The coverage check refuses a sweep in which any parameter's standard
    /// error is more than this many times what it would be if that parameter
    /// were the only unknown (√ of its variance inflation factor): a
    /// property of the orientations alone, whatever the noise.
    pub coverage_max_inflation: f64,
    /// Gauss–Newton stops when no parameter moves by more than this
    /// fraction of its standard error.
    pub tolerance: f64,
    pub max_iterations: usize,
}

impl PrecalConfig {
    /// For the sensors of `inst` against `reference`: the noise of `|C| − T`
    /// is the fluxgate's, with the scalar magnetometer's added when it is the
    /// reference.
    pub fn for_instrument(inst: &magpipe_schemas::instrument::Instrument, reference: Reference) -> Self {
        let noise = inst.noise.fluxgate_nt;
        let noise = match reference {
            Reference::Scalar => noise.hypot(inst.noise.scalar_nt),
            Reference::Fixed { .. } => noise,
        };
        Self::new(reference, noise)
    }

    pub fn new(reference: Reference, noise_nt: f64) -> Self {
        let floor = 8.0 * noise_nt.max(1e-3);
        Self {
            reference,
            noise_nt,
            gate: Some(GateConfig { half_window: 5, k: 6.0, floor: [floor; CHANNELS] }),
            coverage_max_inflation: COVERAGE_MAX_INFLATION,
            tolerance: 1e-4,
            max_iterations: 50,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PrecalError {
    #[error(
        "sensor `{sensor}`: {used} usable pre-calibration frames ({flagged} flagged or non-finite, {no_reference} without a reference magnitude, {gated} spikes); at least {needed} are needed — does the session have a `precal` phase?"
    )]
    TooFewFrames { sensor: String, used: u64, flagged: u64, no_reference: u64, gated: u64, needed: u64 },
    #[error("sensor `{sensor}`: the pre-calibration sweep does not determine {detail}: {advice}")]
    Coverage { sensor: String, detail: String, advice: String },
    #[error(
        "none of the sensors ({sensors}) has a finite reading in the {frames} frames of the sweep (phase `precal`): are the columns named s1_x_nt, s1_y_nt, s1_z_nt, …?"
    )]
    NoReadings { sensors: String, frames: u64 },
    #[error("reference magnitude: {0}")]
    Reference(String),
    #[error(
        "sensor `{sensor}`: its readings (RMS magnitude {raw_rms_nt:.3e} nT) and the reference magnitude (RMS {reference_rms_nt:.3e} nT) differ by a factor of {factor:.2e}: {likely}. A sensor's passport errors change its magnitude by far less than 3×"
    )]
    Units { sensor: String, raw_rms_nt: f64, reference_rms_nt: f64, factor: f64, likely: String },
}

/// Default of [`PrecalConfig::coverage_max_inflation`]. Measured (docs/method.md
/// §4): full-sphere sweeps, real and simulated, inflate no parameter by more
/// than 4.4×, a sweep confined to one hemisphere by 9×; a turn about one
/// axis, or level flight with ±20° of pitch and roll, by 40× or more even
/// with 1000 nT of noise.
pub const COVERAGE_MAX_INFLATION: f64 = 20.0;

/// A sweep whose readings spread less than this fraction of the field
/// along some direction turned the sensor about that direction only.
const FLAT_SPREAD: f64 = 0.15;

/// Readings and reference that disagree by more than this factor (either
/// way) are in different units, not a badly calibrated sensor.
const UNIT_FACTOR: f64 = 3.0;

/// The likely unit mistake behind readings `ratio` times the reference.
fn unit_mistake(ratio: f64) -> String {
    let near_one = |x: f64| x.ln().abs() < UNIT_FACTOR.ln();
    let units = || magpipe_schemas::units::FIELD_UNITS.iter().filter(|(unit, nt)| *nt > 1.0 && *unit != "uT");
    if let Some((unit, nt)) = units().find(|(_, nt)| near_one(ratio * nt)) {
        format!("the readings look like {unit} (1 {unit} = {nt:e} nT): convert them to nT")
    } else if let Some((unit, nt)) = units().find(|(_, nt)| near_one(ratio / nt)) {
        format!("the reference looks like {unit} (1 {unit} = {nt:e} nT): give it in nT")
    } else {
        "the readings are not in nT (raw counts, or a wrong scale factor): convert them to nT".into()
    }
}

/// Counts of one sensor's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counts {
    pub used: u64,
    /// Saturated, dropped out or non-finite.
    pub flagged: u64,
    /// No usable reference magnitude (scalar dropout).
    pub no_reference: u64,
    /// Rejected by the spike gate.
    pub gated: u64,
}

/// The pre-calibration of one sensor, nT units.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorPrecal {
    pub id: String,
    /// Exact least-squares solution.
    pub correction: TriangularCorrection,
    /// Covariance of `X1..X9` (offsets in nT).
    pub covariance: Matrix9,
    pub sigma: [f64; 9],
    /// RMS of `|C| − T` at the solution, nT.
    pub residual_rms_nt: f64,
    /// The paper's linearised solution (eqs. 6–7) and its residual.
    pub linearised: TriangularCorrection,
    pub linearised_residual_rms_nt: f64,
    pub iterations: usize,
    pub counts: Counts,
    /// Per parameter, σ over what it would be were it the only unknown
    /// (√ variance inflation): how well the orientations separate it.
    pub inflation: [f64; 9],
}

impl SensorPrecal {
    /// The calibration-file form.
    pub fn to_result(&self) -> PrecalResult {
        let params = PRECAL_PARAMS
            .iter()
            .enumerate()
            .map(|(j, n)| (n.to_string(), Param::estimate(self.correction.x[j], self.sigma[j], None)))
            .collect();
        PrecalResult { residual_rms_nt: Some(self.residual_rms_nt), frames_used: Some(self.counts.used), params }
    }
}

struct SensorState {
    id: String,
    /// Which of the frame's sensors (`b_nt[slot]`) this is.
    slot: usize,
    gate: Option<HampelGate>,
    moments: Option<Moments>,
    counts: Counts,
}

/// Streaming pre-calibration of every sensor of a frame.
pub struct Precalibrator {
    cfg: PrecalConfig,
    sensors: Vec<SensorState>,
}

/// Fewest frames accepted for nine parameters.
const MIN_FRAMES: u64 = 30;

impl Precalibrator {
    /// For the frame's sensors `s1, s2, …`, named `sensor_ids`.
    pub fn new(cfg: PrecalConfig, sensor_ids: &[String]) -> Self {
        let slots: Vec<(usize, String)> = sensor_ids.iter().cloned().enumerate().collect();
        Self::for_slots(cfg, &slots)
    }

    /// For some of the frame's sensors: `(slot, id)` reads `b_nt[slot]`.
    pub fn for_slots(cfg: PrecalConfig, slots: &[(usize, String)]) -> Self {
        let sensors = slots
            .iter()
            .filter(|(slot, _)| *slot < N_SENSORS)
            .map(|(slot, id)| SensorState {
                id: id.clone(),
                slot: *slot,
                gate: cfg.gate.map(HampelGate::new),
                moments: None,
                counts: Counts::default(),
            })
            .collect();
        Self { cfg, sensors }
    }

    /// The frame slot of each sensor, in the order of the solutions.
    pub fn slots(&self) -> Vec<usize> {
        self.sensors.iter().map(|s| s.slot).collect()
    }

    /// Takes a frame; frames of other phases than `precal` are ignored.
    pub fn push(&mut self, f: &RawFrame) {
        if f.phase() != Some(Phase::Precal) {
            return;
        }
        let t = match self.cfg.reference {
            Reference::Scalar if f.flags & flags::SCALAR_DROPOUT == 0 && f.scalar_nt.is_finite() => Some(f.scalar_nt),
            Reference::Scalar => None,
            Reference::Fixed { magnitude_nt } => Some(magnitude_nt),
        };
        for s in &mut self.sensors {
            let k = s.slot;
            if !f.sensor_ok(k) {
                s.counts.flagged += 1;
                continue;
            }
            let Some(t) = t else {
                s.counts.no_reference += 1;
                continue;
            };
            let z = f.b_nt[k];
            let sample = [z[0], z[1], z[2], t];
            match s.gate.as_mut() {
                Some(g) => {
                    if let Some(decided) = g.push(sample) {
                        accept(s, decided);
                    }
                }
                None => accept(s, (sample, true)),
            }
        }
    }

    /// Solves every sensor on the frames so far (the gate's last few
    /// samples are still waiting). For a live view while the sweep runs.
    pub fn snapshot(&self) -> Vec<Result<SensorPrecal, PrecalError>> {
        self.sensors.iter().map(|s| solve(&self.cfg, s)).collect()
    }

    /// Flushes the gates and solves every sensor.
    pub fn finish(mut self) -> Result<Vec<SensorPrecal>, PrecalError> {
        for s in &mut self.sensors {
            if let Some(mut g) = s.gate.take() {
                for d in g.flush() {
                    accept(s, d);
                }
            }
        }
        self.sensors.iter().map(|s| solve(&self.cfg, s)).collect()
    }
}

fn accept(s: &mut SensorState, (sample, ok): ([f64; CHANNELS], bool)) {
    if !ok {
        s.counts.gated += 1;
        return;
    }
    let m = s.moments.get_or_insert_with(|| Moments::new(sample[3].abs().max(1.0)));
    m.push(&Vector3::new(sample[0], sample[1], sample[2]), sample[3]);
    s.counts.used += 1;
}

fn solve(cfg: &PrecalConfig, s: &SensorState) -> Result<SensorPrecal, PrecalError> {
    let too_few = || PrecalError::TooFewFrames {
        sensor: s.id.clone(),
        used: s.counts.used,
        flagged: s.counts.flagged,
        no_reference: s.counts.no_reference,
        gated: s.counts.gated,
        needed: MIN_FRAMES,
    };
    let m = s.moments.as_ref().filter(|m| m.frames >= MIN_FRAMES).ok_or_else(too_few)?;
    let s0 = m.scale_nt;
    let t_rms = m.t_rms();
    let ratio = m.z_rms() / t_rms;
    if ratio.is_finite() && !(1.0 / UNIT_FACTOR..=UNIT_FACTOR).contains(&ratio) {
        return Err(PrecalError::Units {
            sensor: s.id.clone(),
            raw_rms_nt: m.z_rms() * s0,
            reference_rms_nt: t_rms * s0,
            factor: ratio,
            likely: unit_mistake(ratio),
        });
    }
    let coverage = |detail: String| PrecalError::Coverage { sensor: s.id.clone(), detail, advice: turn_advice(m) };
    let singular = || coverage("any parameter (singular normal equations)".into());
    // Start from the paper's linearised solution (6)–(7) or the quadric fit,
    // whichever fits better: the paper's is good for passport errors of
    // ~1000 nT, the quadric for errors as large as the field.
    let x_lin = m.linearised().map(|(x, _)| x);
    let start = [x_lin, m.ellipsoid()]
        .into_iter()
        .flatten()
        .min_by(|a, b| m.cost(a).total_cmp(&m.cost(b)))
        .ok_or_else(singular)?;
    let sol = m.solve(&start, cfg.tolerance, cfg.max_iterations).ok_or_else(singular)?;
    let inv = sol.normal.try_inverse().ok_or_else(singular)?;
    // Coverage from the orientations alone, eq. (7a): √ of each parameter's
    // variance inflation `N_jj (N⁻¹)_jj` (1 when it is independent of the
    // others). Noise scales N and N⁻¹ oppositely, so no noise level, stated
    // or estimated, can make a degenerate sweep pass or a full one fail. A
    // negative product (rounding in a near-singular inverse) gives NaN,
    // which counts as poor.
    let inflation: [f64; 9] = std::array::from_fn(|j| (sol.normal[(j, j)] * inv[(j, j)]).sqrt());
    let mut poor: Vec<usize> =
        (0..9).filter(|&j| inflation[j].is_nan() || inflation[j] > cfg.coverage_max_inflation).collect();
    if !poor.is_empty() {
        // The worst three name the trouble; the rest are counted.
        poor.sort_by(|&a, &b| inflation[b].total_cmp(&inflation[a]));
        let mut detail: Vec<String> = poor
            .iter()
            .take(3)
            .map(|&j| format!("{} (σ {:.0}× what it would be alone)", PRECAL_PARAMS[j], inflation[j]))
            .collect();
        if poor.len() > 3 {
            detail.push(format!("{} more parameters", poor.len() - 3));
        }
        return Err(coverage(detail.join(", ")));
    }
    let x_lin = x_lin.unwrap_or(start);
    let n = m.frames as f64;
    let var = sol.cost / (n - 9.0).max(1.0);
    let cov_scaled = inv * var;
    let unit = Vector9::from_fn(|j, _| if j < 3 { s0 } else { 1.0 });
    let covariance = Matrix9::from_fn(|i, j| cov_scaled[(i, j)] * unit[i] * unit[j]);
    let to_nt = |x: &Vector9| TriangularCorrection { x: std::array::from_fn(|j| x[j] * unit[j]) };
    let geo_rms = |cost: f64| (cost / n).sqrt() / (2.0 * t_rms) * s0;
    Ok(SensorPrecal {
        id: s.id.clone(),
        correction: to_nt(&sol.x),
        sigma: std::array::from_fn(|j| covariance[(j, j)].max(0.0).sqrt()),
        covariance,
        residual_rms_nt: geo_rms(sol.cost),
        linearised: to_nt(&x_lin),
        linearised_residual_rms_nt: geo_rms(m.cost(&x_lin)),
        iterations: sol.iterations,
        counts: s.counts,
        inflation,
    })
}

/// What turn the sweep lacks, from the spread of its raw readings.
fn turn_advice(m: &Moments) -> String {
    let (_, cov) = m.reading_spread();
    let eig = cov.symmetric_eigen();
    let k = eig.eigenvalues.imin();
    let mut axis: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
    let i = axis.iamax();
    if axis[i] < 0.0 {
        axis = -axis;
    }
    let spread = eig.eigenvalues[k].max(0.0).sqrt() / m.t_rms();
    let name = if axis[i] > 0.9 { format!(" (about its {} axis)", ["x", "y", "z"][i]) } else { String::new() };
    let dir = format!("({:.2}, {:.2}, {:.2}){name}", axis.x, axis.y, axis.z);
    if spread < FLAT_SPREAD {
        format!(
            "along the sensor direction {dir} its readings hardly change ({:.1} % of the field): the sweep turned it about that direction only (level flight, a turntable). Also tilt it, so that this direction points along and against the field",
            100.0 * spread
        )
    } else {
        format!(
            "its orientations cover too little of the sphere (the readings spread least along {dir}, {:.0} % of the field). Turn it through more orientations, every axis pointing both along and against the field",
            100.0 * spread
        )
    }
}

/// The Cramér–Rao bound of `X1..X9` (offsets in nT) for a sweep: the
/// noise-free raw readings `z_nt` with their true magnitudes `t_nt`, the
/// true correction, and white noise `sigma_nt` on `|C| − T`.
pub fn cramer_rao(truth: &TriangularCorrection, samples: &[(Vector3<f64>, f64)], sigma_nt: f64) -> Option<Matrix9> {
    let s0 = samples.first()?.1.abs().max(1.0);
    let mut m = Moments::new(s0);
    for (z, t) in samples {
        m.push(z, *t);
    }
    let unit = Vector9::from_fn(|j, _| if j < 3 { s0 } else { 1.0 });
    let x = Vector9::from_fn(|j, _| truth.x[j] / unit[j]);
    // |C|² − T² ≈ 2T (|C| − T): the algebraic residual's variance.
    let var = (2.0 * m.t_rms() * sigma_nt / s0).powi(2);
    let cov = m.normal_at(&x).try_inverse()? * var;
    Some(Matrix9::from_fn(|i, j| cov[(i, j)] * unit[i] * unit[j]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wmm_reference_is_the_model_magnitude_and_a_bad_date_is_named() {
        let site = Site { latitude_deg: 55.75, longitude_deg: 37.62, altitude_m: 150.0, date: "2026-06-01".into() };
        let Reference::Fixed { magnitude_nt } = Reference::from_site(&site).expect("in the model's span") else {
            panic!("a fixed magnitude");
        };
        // NOAA's published total intensity at Moscow: about 52–53 µT.
        assert!((50_000.0..55_000.0).contains(&magnitude_nt), "{magnitude_nt}");
        let e = Reference::from_site(&Site { date: "2026-02-30".into(), ..site }).unwrap_err().to_string();
        assert!(e.contains("2026-02-30"), "{e}");
    }
}
