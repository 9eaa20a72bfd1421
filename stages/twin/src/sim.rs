//! Frame generation: the schedule of a session and the signal chain of each
//! frame (see the crate documentation).

use magpipe_physics::coil::CurrentLoop;
use magpipe_physics::line_source::Segment;
use magpipe_physics::{
    dipole, rotation,
    sensor_model::{Conversion, TriangularCorrection},
};
use magpipe_schemas::frame::{N_SENSORS, Phase, RawFrame, TruthFrame, flags};
use magpipe_schemas::instrument::{Instrument, direction_ned};
use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::TwinError;
use crate::earth::EarthField;
use crate::scenario::{BenchRun, Coverage, LoadedScenario, SourceMode};

/// The true state of one fluxgate.
#[derive(Debug, Clone)]
pub struct TrueSensor {
    /// The true pre-calibration (docs/method.md eq. 5): raw → calibrated axes.
    pub precal: TriangularCorrection,
    /// `R_platform_cal`: calibrated axes → platform (mechanical) axes.
    pub r_platform_cal: Rotation3<f64>,
    /// True position, platform frame, m.
    pub position_m: Vector3<f64>,
    pub range_nt: f64,
}

/// One stop of the bench turn.
#[derive(Debug, Clone)]
pub struct Stop {
    /// What the encoder shows, deg.
    pub azimuth_cmd_deg: f64,
    /// The true turntable angle, deg.
    pub azimuth_true_deg: f64,
    pub r_lab_platform: Rotation3<f64>,
    /// Source field per unit (signed) moment at each sensor and the scalar,
    /// lab frame, nT per A·m².
    unit_field: [Vector3<f64>; N_SENSORS + 1],
}

/// The true bench.
#[derive(Debug, Clone)]
pub struct TrueBench {
    pub run: BenchRun,
    /// Dipole position, lab frame, from the rotation centre, m.
    pub dipole_ned_m: Vector3<f64>,
    pub moment_direction: Vector3<f64>,
    /// True moment magnitude when on, A·m².
    pub moment_am2: f64,
    /// Bias of the current measurement, relative.
    pub moment_bias_rel: f64,
    /// `R_lab_turntable` at angle 0: the axis tilt.
    pub r_tilt: Rotation3<f64>,
    pub stops: Vec<Stop>,
}

#[derive(Debug, Clone, Copy)]
enum BlockKind {
    Precal {
        attitude: usize,
    },
    Bench {
        stop: usize,
    },
    Survey {
        line: usize,
    },
    /// The half circle from line `line`'s end onto the next line.
    Turn {
        line: usize,
    },
}

#[derive(Debug, Clone, Copy)]
struct Block {
    kind: BlockKind,
    frames: u64,
}

/// A survey line.
#[derive(Debug, Clone)]
pub struct Line {
    pub start_ned_m: Vector3<f64>,
    pub heading_rad: f64,
}

/// A buried pipe or cable as its straight pieces (lab frame), each with
/// the pipe's current and moment per metre.
#[derive(Debug, Clone, PartialEq)]
pub struct Pipe {
    pub segments: Vec<Segment>,
}

impl Pipe {
    pub fn field_nt(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.segments.iter().map(|s| s.field_nt(x)).sum()
    }
}

/// A simulated session, ready to generate frames.
#[derive(Debug, Clone)]
pub struct Twin {
    pub loaded: LoadedScenario,
    pub earth: EarthField,
    pub sensors: Vec<TrueSensor>,
    pub scalar_position_m: Vector3<f64>,
    pub precal_attitudes: Vec<Rotation3<f64>>,
    pub bench: Option<TrueBench>,
    pub lines: Vec<Line>,
    /// Survey targets: position (lab, m) and moment (lab, A·m²).
    pub targets: Vec<(Vector3<f64>, Vector3<f64>)>,
    pub pipes: Vec<Pipe>,
    blocks: Vec<Block>,
}

fn matrix(k: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_row_slice(&k.concat())
}

fn deg3(v: [f64; 3]) -> Vector3<f64> {
    Vector3::from(v).map(f64::to_radians)
}

impl Twin {
    pub fn new(loaded: LoadedScenario) -> Result<Self, TwinError> {
        let sc = &loaded.scenario;
        let inst: &Instrument = &loaded.instrument;
        let bad = |field: &str, message: String| TwinError::Invalid {
            path: loaded.scenario_path.clone(),
            field: field.into(),
            message,
        };
        let earth = EarthField::from_spec(&sc.earth, &loaded.scenario_path)?;
        let mut setup = ChaCha8Rng::seed_from_u64(sc.seed);
        setup.set_stream(1);

        let mut sensors = Vec::with_capacity(N_SENSORS);
        for spec in &inst.sensors {
            let t = sc
                .truth
                .sensors
                .iter()
                .find(|t| t.id == spec.id)
                .ok_or_else(|| bad("truth.sensor", format!("no entry for `{}`", spec.id)))?;
            let passport =
                Conversion { k: matrix(&spec.passport.k), offset_nt: Vector3::from(spec.passport.offset_nt) };
            let truth = Conversion { k: matrix(&t.k), offset_nt: Vector3::from(t.offset_nt) };
            let (precal, q) = truth
                .triangular_part(&passport)
                .ok_or_else(|| bad("truth.sensor.k", format!("sensor `{}`: singular conversion", spec.id)))?;
            let q = Rotation3::from_matrix_unchecked(q);
            sensors.push(TrueSensor {
                precal,
                r_platform_cal: rotation::exact(&deg3(t.rotation_deg)) * q,
                position_m: Vector3::from(spec.position_m) + Vector3::from(t.displacement_m),
                range_nt: spec.range_nt,
            });
        }

        let mut precal_attitudes = Vec::new();
        if let Some(p) = &sc.precal {
            match p.coverage {
                Coverage::Sphere => {
                    for _ in 0..p.attitudes.unwrap_or(0) {
                        // Uniform on SO(3): a normalised 4-D Gaussian is a uniform unit quaternion.
                        let q: [f64; 4] = std::array::from_fn(|_| setup.sample(StandardNormal));
                        let uq = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                            q[0], q[1], q[2], q[3],
                        ));
                        precal_attitudes.push(uq.to_rotation_matrix());
                    }
                }
                Coverage::TwoAxis => {
                    let step = p.heading_step_deg.unwrap_or(30.0);
                    let n = (360.0 / step - 1e-9).ceil() as usize;
                    for pitch in p.pitch_deg.clone().unwrap_or_default() {
                        for k in 0..n {
                            precal_attitudes.push(rotation::from_heading_pitch_roll(
                                (k as f64 * step).to_radians(),
                                pitch.to_radians(),
                                0.0,
                            ));
                        }
                    }
                }
            }
        }

        let mut twin = Self {
            earth,
            sensors,
            scalar_position_m: Vector3::from(inst.scalar.position_m),
            precal_attitudes,
            bench: None,
            lines: Vec::new(),
            targets: Vec::new(),
            pipes: Vec::new(),
            blocks: Vec::new(),
            loaded: loaded.clone(),
        };
        if let Some(run) = &sc.bench {
            twin.bench = Some(twin.build_bench(run, &mut setup));
        }
        if let Some(s) = &sc.survey {
            let h = s.heading_deg.to_radians();
            let right = Vector3::new(-h.sin(), h.cos(), 0.0);
            let along = Vector3::new(h.cos(), h.sin(), 0.0);
            for k in 0..s.lines {
                let base = Vector3::from(s.origin_ned_m) + right * (k as f64 * s.line_spacing_m);
                // Boustrophedon: odd lines run back.
                twin.lines.push(if k % 2 == 0 {
                    Line { start_ned_m: base, heading_rad: h }
                } else {
                    Line { start_ned_m: base + along * s.line_length_m, heading_rad: h + std::f64::consts::PI }
                });
            }
            twin.targets = s
                .targets
                .iter()
                .map(|t| {
                    (
                        Vector3::from(t.position_ned_m),
                        Vector3::from(direction_ned(t.declination_deg, t.inclination_deg)) * t.moment_am2,
                    )
                })
                .collect();
            twin.pipes = s
                .pipes
                .iter()
                .map(|p| Pipe {
                    segments: p
                        .points_ned_m
                        .windows(2)
                        .map(|w| Segment {
                            a: Vector3::from(w[0]),
                            b: Vector3::from(w[1]),
                            current_a: p.current_a,
                            moment_am: Vector3::from(p.moment_per_length_am),
                        })
                        .collect(),
                })
                .collect();
        }
        twin.blocks = twin.schedule();
        Ok(twin)
    }

    fn build_bench(&self, run: &BenchRun, rng: &mut ChaCha8Rng) -> TrueBench {
        let b = &self.loaded.instrument.bench;
        let dipole = Vector3::from(b.dipole_position_m) + Vector3::from(run.dipole_position_error_m);
        let dir = Vector3::from(direction_ned(
            b.dipole_declination_deg + run.dipole_direction_error_deg[0],
            b.dipole_inclination_deg + run.dipole_direction_error_deg[1],
        ));
        let moment_bias_rel = run.moment_scale_error_rel * rng.sample::<f64, _>(StandardNormal);
        let r_tilt =
            rotation::exact(&Vector3::new(run.axis_tilt_deg[0].to_radians(), run.axis_tilt_deg[1].to_radians(), 0.0));
        let coil = run.coil.map(|c| CurrentLoop::new(Point3::from(dipole), dir, c.radius_m, c.segments));
        let centre = Vector3::from(b.rotation_centre_m);
        let n = (360.0 / run.azimuth_step_deg - 1e-9).ceil() as usize;
        let stops = (0..=n)
            .map(|k| {
                let cmd = run.start_azimuth_deg + (k as f64 * run.azimuth_step_deg).min(360.0);
                let err = run.azimuth_error_deg_rms * rng.sample::<f64, _>(StandardNormal);
                let r = r_tilt * Rotation3::from_axis_angle(&Vector3::z_axis(), (cmd + err).to_radians());
                let points: Vec<Vector3<f64>> =
                    self.sensors.iter().map(|s| s.position_m).chain([self.scalar_position_m]).collect();
                let unit_field = std::array::from_fn(|i| {
                    let x = r * (points[i] - centre);
                    match &coil {
                        Some(c) => c.field_nt(&Point3::from(x), 1.0),
                        None => dipole::field_nt(&(x - dipole), &dir),
                    }
                });
                Stop {
                    azimuth_cmd_deg: cmd.rem_euclid(360.0),
                    azimuth_true_deg: (cmd + err).rem_euclid(360.0),
                    r_lab_platform: r,
                    unit_field,
                }
            })
            .collect();
        TrueBench {
            run: run.clone(),
            dipole_ned_m: dipole,
            moment_direction: dir,
            moment_am2: b.moment_am2,
            moment_bias_rel,
            r_tilt,
            stops,
        }
    }

    fn schedule(&self) -> Vec<Block> {
        let sc = &self.loaded.scenario;
        let frames = |s: f64| (s * sc.rate_hz).round().max(1.0) as u64;
        let mut blocks = Vec::new();
        if let Some(p) = &sc.precal {
            blocks.extend(
                (0..self.precal_attitudes.len())
                    .map(|attitude| Block { kind: BlockKind::Precal { attitude }, frames: frames(p.dwell_s) }),
            );
        }
        if let Some(b) = &self.bench {
            blocks.extend(
                (0..b.stops.len()).map(|stop| Block { kind: BlockKind::Bench { stop }, frames: frames(b.run.dwell_s) }),
            );
        }
        if let Some(s) = &sc.survey {
            for line in 0..self.lines.len() {
                blocks.push(Block { kind: BlockKind::Survey { line }, frames: frames(s.line_length_m / s.speed_m_s) });
                if s.turns && line + 1 < self.lines.len() {
                    let half_circle_m = std::f64::consts::PI * s.line_spacing_m / 2.0;
                    blocks.push(Block { kind: BlockKind::Turn { line }, frames: frames(half_circle_m / s.speed_m_s) });
                }
            }
        }
        blocks
    }

    /// Mean time of the first bench stop's frames, s (the reference time of
    /// the whole-turn fit's Earth drift); 0 without a bench.
    pub fn first_stop_mean_time_s(&self) -> f64 {
        self.first_stop().map_or(0.0, |(start, frames)| (start as f64 + (frames as f64 - 1.0) / 2.0) / self.rate_hz())
    }

    /// When the first bench stop begins, s (0 without a bench).
    pub fn first_stop_start_s(&self) -> f64 {
        self.first_stop().map_or(0.0, |(start, _)| start as f64 / self.rate_hz())
    }

    /// The first bench stop's first frame and its number of frames.
    fn first_stop(&self) -> Option<(u64, u64)> {
        let mut start = 0;
        for b in &self.blocks {
            if let BlockKind::Bench { .. } = b.kind {
                return Some((start, b.frames));
            }
            start += b.frames;
        }
        None
    }

    fn rate_hz(&self) -> f64 {
        self.loaded.scenario.rate_hz
    }

    /// Total number of frames the session holds.
    pub fn frame_count(&self) -> u64 {
        self.blocks.iter().map(|b| b.frames).sum()
    }

    /// Every frame and its truth, in memory (tests, benchmarks).
    pub fn generate_all(&self) -> (Vec<RawFrame>, Vec<TruthFrame>) {
        let n = self.frame_count() as usize;
        let (mut raw, mut truth) = (Vec::with_capacity(n), Vec::with_capacity(n));
        let done: Result<(), std::convert::Infallible> = self.generate(4096, |r, t| {
            raw.extend_from_slice(r);
            truth.extend_from_slice(t);
            Ok(())
        });
        let Ok(()) = done;
        (raw, truth)
    }

    /// Generates every frame in order, handing them to `sink` in chunks of
    /// at most `chunk` frames.
    pub fn generate<E>(
        &self,
        chunk: usize,
        mut sink: impl FnMut(&[RawFrame], &[TruthFrame]) -> Result<(), E>,
    ) -> Result<(), E> {
        let sc = &self.loaded.scenario;
        let inst = &self.loaded.instrument;
        let mut noise = ChaCha8Rng::seed_from_u64(sc.seed);
        noise.set_stream(2);
        let (sigma, sigma_s) = (inst.noise.fluxgate_nt, inst.noise.scalar_nt);
        let chunk = chunk.max(1);
        let mut raw = Vec::with_capacity(chunk);
        let mut truth = Vec::with_capacity(chunk);
        let mut seq = 0u64;
        let centre = Vector3::from(inst.bench.rotation_centre_m);
        // The coil's moment drifts from when it is first switched on.
        let t_bench_s = self.first_stop_start_s();
        let points: Vec<Vector3<f64>> =
            self.sensors.iter().map(|s| s.position_m).chain([self.scalar_position_m]).collect();
        for block in &self.blocks {
            for j in 0..block.frames {
                let t_s = seq as f64 / sc.rate_hz;
                let t_block = j as f64 / sc.rate_hz;
                let mut rf = RawFrame { seq, t_s, ..RawFrame::default() };
                let mut tf = TruthFrame { seq, t_s, ..TruthFrame::default() };
                // Platform pose and the source field at each point (lab frame).
                let (phase, r_lab, origin, source): (
                    Phase,
                    Rotation3<f64>,
                    Vector3<f64>,
                    [Vector3<f64>; N_SENSORS + 1],
                ) = match block.kind {
                    BlockKind::Precal { attitude } => {
                        let loc = Vector3::from(sc.precal.as_ref().map(|p| p.location_ned_m).unwrap_or_default());
                        (Phase::Precal, self.precal_attitudes[attitude], loc, [Vector3::zeros(); N_SENSORS + 1])
                    }
                    BlockKind::Bench { stop } => {
                        let b = self.bench.as_ref().expect("bench blocks exist only with a bench");
                        let s = &b.stops[stop];
                        let pattern = moment_pattern(&b.run, t_block);
                        let m_true = b.moment_am2
                            * pattern
                            * (1.0 + b.run.moment_drift_rel_per_hour * (t_s - t_bench_s) / 3600.0);
                        let m_meas = b.moment_am2
                            * pattern
                            * (1.0 + b.moment_bias_rel)
                            * (1.0 + b.run.moment_noise_rel * noise.sample::<f64, _>(StandardNormal));
                        rf.azimuth_deg = s.azimuth_cmd_deg;
                        rf.moment_am2 = m_meas;
                        tf.azimuth_true_deg = s.azimuth_true_deg;
                        tf.moment_true_am2 = m_true;
                        (Phase::Bench, s.r_lab_platform, -(s.r_lab_platform * centre), s.unit_field.map(|u| u * m_true))
                    }
                    BlockKind::Survey { line } | BlockKind::Turn { line } => {
                        let s = sc.survey.as_ref().expect("survey blocks exist only with a survey");
                        let l = &self.lines[line];
                        let along = |h: f64| Vector3::new(h.cos(), h.sin(), 0.0);
                        let travelled_m = s.speed_m_s * t_block;
                        let (pos, heading) = match block.kind {
                            BlockKind::Turn { .. } => {
                                // From the line's end onto the next line's start:
                                // a half circle, to the right after an even line.
                                let end = l.start_ned_m + along(l.heading_rad) * s.line_length_m;
                                let (r, turn) = (s.line_spacing_m / 2.0, if line % 2 == 0 { 1.0 } else { -1.0 });
                                let h = l.heading_rad + turn * travelled_m / r;
                                let (h0, h1) = (l.heading_rad, h);
                                (end + Vector3::new(h1.sin() - h0.sin(), h0.cos() - h1.cos(), 0.0) * (turn * r), h)
                            }
                            _ => (l.start_ned_m + along(l.heading_rad) * travelled_m, l.heading_rad),
                        };
                        let wob = |rng: &mut ChaCha8Rng| {
                            s.attitude_noise_deg.to_radians() * rng.sample::<f64, _>(StandardNormal)
                        };
                        let (dh, dp, dr) = (wob(&mut noise), wob(&mut noise), wob(&mut noise));
                        let sway = |k: usize| {
                            s.sway_deg[k].to_radians() * (2.0 * std::f64::consts::PI * t_s / s.sway_period_s[k]).sin()
                        };
                        let r = rotation::from_heading_pitch_roll(heading + dh, sway(1) + dp, sway(0) + dr);
                        let src = std::array::from_fn(|i| {
                            let x = pos + r * points[i];
                            let dipoles: Vector3<f64> =
                                self.targets.iter().map(|(p, m)| dipole::field_nt(&(x - p), m)).sum();
                            let pipes: Vector3<f64> = self.pipes.iter().map(|p| p.field_nt(&x)).sum();
                            dipoles + pipes
                        });
                        (Phase::Survey, r, pos, src)
                    }
                };
                rf.set_phase(phase);
                tf.phase = phase as u8;
                let (h, p, r) = rotation::heading_pitch_roll(&r_lab);
                tf.attitude_deg = [h.to_degrees(), p.to_degrees(), r.to_degrees()];
                tf.position_ned_m = origin.into();
                tf.earth_ned_nt = self.earth.field_nt(t_s, &origin).into();
                for (k, s) in self.sensors.iter().enumerate() {
                    let x = origin + r_lab * points[k];
                    let to_cal = (r_lab * s.r_platform_cal).inverse();
                    let c = to_cal * (self.earth.field_nt(t_s, &x) + source[k]);
                    tf.b_true_nt[k] = c.into();
                    tf.b_source_nt[k] = (to_cal * source[k]).into();
                    let n = Vector3::from_fn(|_, _| sigma * noise.sample::<f64, _>(StandardNormal));
                    let mut z = s.precal.invert(&(c + n)).unwrap_or_else(|| Vector3::repeat(f64::NAN));
                    for a in 0..3 {
                        if z[a].abs() > s.range_nt {
                            z[a] = s.range_nt.copysign(z[a]);
                            rf.flags |= flags::saturated(k);
                        }
                    }
                    rf.b_nt[k] = z.into();
                }
                let xs = origin + r_lab * points[N_SENSORS];
                let b_scalar = (self.earth.field_nt(t_s, &xs) + source[N_SENSORS]).norm();
                tf.scalar_true_nt = b_scalar;
                rf.scalar_nt = b_scalar + sigma_s * noise.sample::<f64, _>(StandardNormal);
                self.inject_faults(&mut rf, &mut noise);
                raw.push(rf);
                truth.push(tf);
                seq += 1;
                if raw.len() == chunk {
                    sink(&raw, &truth)?;
                    raw.clear();
                    truth.clear();
                }
            }
        }
        if !raw.is_empty() {
            sink(&raw, &truth)?;
        }
        Ok(())
    }

    fn inject_faults(&self, rf: &mut RawFrame, rng: &mut ChaCha8Rng) {
        let f = &self.loaded.scenario.faults;
        if f.sensor_dropout_rate == 0.0 && f.scalar_dropout_rate == 0.0 && f.spike_rate == 0.0 {
            return;
        }
        for k in 0..N_SENSORS {
            if rng.random::<f64>() < f.spike_rate {
                let axis = rng.random_range(0..3);
                rf.b_nt[k][axis] += f.spike_nt;
            }
            if rng.random::<f64>() < f.sensor_dropout_rate {
                rf.b_nt[k] = [f64::NAN; 3];
                rf.flags |= flags::dropout(k);
            }
        }
        if rng.random::<f64>() < f.scalar_dropout_rate {
            rf.scalar_nt = f64::NAN;
            rf.flags |= flags::SCALAR_DROPOUT;
        }
    }
}

/// The source pattern at time `t` since the start of a stop: 0/1 for DC
/// on/off, a unit sine for AC.
fn moment_pattern(run: &BenchRun, t: f64) -> f64 {
    match run.source {
        SourceMode::Dc => {
            let (on, off) = (run.dc_on_s.unwrap_or(1.0), run.dc_off_s.unwrap_or(0.0));
            if t.rem_euclid(on + off) < on { 1.0 } else { 0.0 }
        }
        SourceMode::Ac => (2.0 * std::f64::consts::PI * run.ac_frequency_hz.unwrap_or(1.0) * t).sin(),
    }
}
