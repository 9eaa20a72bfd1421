//! Survey correction: a calibration file applied to every raw frame.
//!
//! Each sensor's reading goes through its pre-calibration (docs/method.md eq. 5)
//! and its relative pose (eq. 15) into the common platform frame (the base
//! sensor's calibrated axes); both are affine, so per sensor the whole chain
//! is one precomputed `B = W Z + w`. The array's linear-field fit
//! ([`tensor`]) then gives the field at the array centre and the gradient
//! tensor, with its norm and normalised source strength. A saturated or
//! missing sensor is left out of the fit and the frame says so
//! (`flags::TENSOR_FROM_THREE`); with fewer than three the tensor is NaN and
//! flagged `TENSOR_INVALID` — never silently wrong.

#[cfg(feature = "stage")]
#[cfg(feature = "stage")]
pub mod stage;
pub mod tensor;

use magpipe_physics::pose::RelativePose;
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_schemas::calibration::{Calibration, POSE_PARAMS, PRECAL_PARAMS};
use magpipe_schemas::frame::{CorrectedFrame, N_SENSORS, RawFrame, flags};
use magpipe_schemas::instrument::Instrument;
use nalgebra::{Matrix3, Vector3};

use magpipe_physics::tensor_invariants::nss_of_components;
use tensor::TensorFit;

/// How much of the calibration to apply (for comparisons).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// Pre-calibration, pose and calibrated positions.
    Full,
    /// Pre-calibration only: axes assumed parallel, nominal positions.
    PrecalOnly,
    /// The data as delivered (passport conversion), nominal positions.
    Passport,
}

impl Level {
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "full" => Some(Level::Full),
            "precal" => Some(Level::PrecalOnly),
            "passport" => Some(Level::Passport),
            _ => None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CorrectionError {
    #[error("the calibration is for instrument `{calibration}`, the instrument file is `{instrument}`")]
    WrongInstrument { calibration: String, instrument: String },
    #[error("the calibration has no {what} for sensor `{sensor}`; calibrate the instrument first (magpipe calibrate)")]
    Missing { sensor: String, what: &'static str },
    #[error("sensor `{sensor}`: the calibration's {what} is singular")]
    Singular { sensor: String, what: &'static str },
    #[error("the sensors' calibrated positions do not determine a gradient tensor (collinear?)")]
    Geometry,
}

/// The per-frame correction, ready to apply.
#[derive(Debug, Clone)]
pub struct Correction {
    /// `B = W Z + w` per sensor, platform frame.
    w: [Matrix3<f64>; N_SENSORS],
    offset: [Vector3<f64>; N_SENSORS],
    fit: TensorFit,
    /// Bit `k`: sensor `k` is corrected (a pre-calibration-only file may
    /// cover some sensors; the others are left out of every frame).
    covered: usize,
    /// Ids of the sensors left out, for the log.
    pub left_out: Vec<String>,
    /// Id of the calibration applied (`passport` for none).
    pub calibration_id: String,
    pub level: Level,
}

fn group_values<const N: usize>(
    group: &magpipe_schemas::calibration::ParamGroup,
    names: &[&str; N],
    sensor: &str,
    what: &'static str,
) -> Result<[f64; N], CorrectionError> {
    let mut out = [0.0; N];
    for (v, n) in out.iter_mut().zip(names) {
        *v = group.get(*n).map(|p| p.value).ok_or_else(|| CorrectionError::Missing { sensor: sensor.into(), what })?;
    }
    Ok(out)
}

impl Correction {
    /// The correction of `cal` for `inst` at `level`.
    pub fn new(cal: &Calibration, inst: &Instrument, level: Level) -> Result<Self, CorrectionError> {
        if cal.instrument_id != inst.id {
            return Err(CorrectionError::WrongInstrument {
                calibration: cal.instrument_id.clone(),
                instrument: inst.id.clone(),
            });
        }
        let mut w = [Matrix3::identity(); N_SENSORS];
        let mut offset = [Vector3::zeros(); N_SENSORS];
        let mut positions = [Vector3::zeros(); N_SENSORS];
        let mut covered = 0;
        let mut left_out = Vec::new();
        for (k, spec) in inst.sensors.iter().enumerate().take(N_SENSORS) {
            positions[k] = Vector3::from(spec.position_m);
            if level == Level::Passport {
                covered |= 1 << k;
                continue;
            }
            let missing = |what| CorrectionError::Missing { sensor: spec.id.clone(), what };
            let Some(s) = cal.sensor(&spec.id) else {
                // A pre-calibration of some sensors corrects those; a full
                // calibration must cover the whole array.
                if level == Level::PrecalOnly {
                    left_out.push(spec.id.clone());
                    continue;
                }
                return Err(missing("entry"));
            };
            covered |= 1 << k;
            let p = s.precal.as_ref().ok_or_else(|| missing("pre-calibration"))?;
            let precal =
                TriangularCorrection { x: group_values(&p.params, &PRECAL_PARAMS, &spec.id, "pre-calibration")? };
            // Platform field from the reading: B = M⁻¹ C (identity for the base).
            let mut m = Matrix3::identity();
            if level == Level::Full && spec.id != cal.base_sensor {
                let pose = s.pose.as_ref().ok_or_else(|| missing("pose"))?;
                let v = group_values(&pose.params, &POSE_PARAMS, &spec.id, "pose")?;
                let rp = RelativePose {
                    rotation_rad: Vector3::new(v[0], v[1], v[2]),
                    displacement_m: Vector3::new(v[3], v[4], v[5]),
                    cross_angles_rad: std::array::from_fn(|i| v[6 + i]),
                };
                // Variants with cross-angles were fitted with the paper's
                // first-order model; the others with the exact rotation.
                m = if pose.variant == "9" || pose.variant == "12" {
                    Matrix3::identity() + rp.cross_matrix() - magpipe_physics::rotation::skew(&rp.rotation_rad)
                } else {
                    rp.reading_matrix(true)
                };
                positions[k] = Vector3::from(pose.position_m);
            }
            let a =
                m.try_inverse().ok_or_else(|| CorrectionError::Singular { sensor: spec.id.clone(), what: "pose" })?;
            w[k] = a * precal.matrix();
            offset[k] = -(a * precal.offset_nt());
        }
        let fit = TensorFit::new(&positions);
        if fit.fit(&[[0.0; 3]; N_SENSORS], (1 << N_SENSORS) - 1).is_none() {
            return Err(CorrectionError::Geometry);
        }
        let calibration_id = if level == Level::Passport { "passport".to_string() } else { cal.id.clone() };
        Ok(Self { w, offset, fit, covered, left_out, calibration_id, level })
    }

    /// For data with no calibration at all: the passport conversion and the
    /// nominal geometry.
    pub fn passport(inst: &Instrument) -> Result<Self, CorrectionError> {
        let mut cal = Calibration::new(Default::default(), &inst.id, &inst.base_sensor, Default::default());
        cal.id = "passport".into();
        Self::new(&cal, inst, Level::Passport)
    }

    /// Calibrated positions relative to the array centre, platform frame.
    pub fn offsets_m(&self) -> &[Vector3<f64>; N_SENSORS] {
        &self.fit.offsets_m
    }

    pub fn centre_m(&self) -> Vector3<f64> {
        self.fit.centre_m
    }

    /// One raw frame corrected.
    pub fn apply(&self, f: &RawFrame) -> CorrectedFrame {
        let mut out = CorrectedFrame::default();
        self.apply_into(f, &mut out);
        out
    }

    /// One raw frame corrected into `out` (every field written).
    pub fn apply_into(&self, f: &RawFrame, out: &mut CorrectedFrame) {
        let squares = self.fit_into(f, out);
        finish(out, squares);
    }

    /// Everything of [`Self::apply_into`] but the square roots and the
    /// normalised source strength, left to [`finish`].
    #[inline(always)]
    fn fit_into(&self, f: &RawFrame, out: &mut CorrectedFrame) -> Squares {
        out.seq = f.seq;
        out.t_s = f.t_s;
        out.flags = f.flags;
        out.phase = f.phase;
        out._reserved = [0; 3];
        let mut mask = 0usize;
        for k in 0..N_SENSORS {
            out.b_nt[k] = if f.sensor_ok(k) && self.covered & (1 << k) != 0 {
                mask |= 1 << k;
                (self.w[k] * Vector3::from(f.b_nt[k]) + self.offset[k]).into()
            } else {
                [f64::NAN; 3]
            };
        }
        match self.fit.fit(&out.b_nt, mask) {
            Some(fitted) => {
                let [xx, xy, xz, yy, yz] = fitted.gradient;
                let zz = -xx - yy;
                out.centre_nt = fitted.centre_nt.into();
                out.gradient_nt_per_m = fitted.gradient;
                if fitted.sensors_used < N_SENSORS {
                    out.flags |= flags::TENSOR_FROM_THREE;
                }
                Squares {
                    residual_nt2: fitted.residual_sq_nt2,
                    norm_nt2_per_m2: xx * xx + yy * yy + zz * zz + 2.0 * (xy * xy + xz * xz + yz * yz),
                }
            }
            None => {
                out.centre_nt = [f64::NAN; 3];
                out.gradient_nt_per_m = [f64::NAN; 5];
                out.flags |= flags::TENSOR_INVALID;
                Squares { residual_nt2: f64::NAN, norm_nt2_per_m2: f64::NAN }
            }
        }
    }

    /// Corrects `frames` into `out`, one for one (equal lengths).
    ///
    /// On x86-64 processors with AVX2 the same code runs compiled for
    /// 4-wide vectors (the 12×12 product dominates). Neither build contracts
    /// to fused multiply-adds, so both give the same bits.
    pub fn apply_slice(&self, frames: &[RawFrame], out: &mut [CorrectedFrame]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the processor has AVX2, checked just above.
            return unsafe { self.apply_slice_avx2(frames, out) };
        }
        self.apply_slice_portable(frames, out);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn apply_slice_avx2(&self, frames: &[RawFrame], out: &mut [CorrectedFrame]) {
        self.apply_slice_portable(frames, out);
    }

    /// [`Self::apply_slice`] without the AVX2 build (for comparisons).
    #[inline(always)]
    pub fn apply_slice_portable(&self, frames: &[RawFrame], out: &mut [CorrectedFrame]) {
        assert_eq!(frames.len(), out.len(), "one output frame per input frame");
        // The square roots and the normalised source strength end each frame
        // in a chain of dependent square roots and divisions; run as a second
        // tight loop over a chunk of frames, the processor overlaps the chains
        // of many frames instead of waiting on each
        // (`cargo bench -p magpipe-correction --bench correction`).
        const CHUNK: usize = 64;
        let mut squares = [Squares { residual_nt2: 0.0, norm_nt2_per_m2: 0.0 }; CHUNK];
        for (fs, os) in frames.chunks(CHUNK).zip(out.chunks_mut(CHUNK)) {
            for ((f, o), sq) in fs.iter().zip(os.iter_mut()).zip(&mut squares) {
                *sq = self.fit_into(f, o);
            }
            for (o, sq) in os.iter_mut().zip(&squares) {
                finish(o, *sq);
            }
        }
    }

    /// Corrects a batch into `out` (resized to the batch).
    pub fn apply_all(&self, frames: &[RawFrame], out: &mut Vec<CorrectedFrame>) {
        out.resize(frames.len(), CorrectedFrame::default());
        self.apply_slice(frames, out);
    }
}

/// What [`Correction::fit_into`] leaves for [`finish`].
#[derive(Debug, Clone, Copy)]
struct Squares {
    residual_nt2: f64,
    norm_nt2_per_m2: f64,
}

#[inline(always)]
fn finish(out: &mut CorrectedFrame, sq: Squares) {
    out.fit_residual_nt = sq.residual_nt2.sqrt();
    out.tensor_norm_nt_per_m = sq.norm_nt2_per_m2.sqrt();
    out.nss_nt_per_m = nss_of_components(&out.gradient_nt_per_m);
}
