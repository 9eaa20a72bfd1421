//! Sample frames: the fixed-size records that flow between stages.
//!
//! A frame is `#[repr(C)]`, has no padding and no pointers, so it can be
//! written straight into iceoryx2 shared memory (`ZeroCopySend`, feature `shm`). The
//! batch form is a slice `[RawFrame]` (an iceoryx2 slice service, or a `Vec`
//! over crossbeam).

// The derive names the trait unqualified.
#[cfg(feature = "shm")]
use iceoryx2::prelude::ZeroCopySend;

/// Number of vector sensors in a tensor magnetogradiometer frame.
pub const N_SENSORS: usize = 4;

/// A short text that fits in a fixed-size frame: at most 31 bytes of UTF-8,
/// zero-padded.
#[derive(Clone, Copy, PartialEq, Eq, Default, Hash)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct Name([u8; 32]);

impl Name {
    /// `text`, or `None` when it is longer than 31 bytes.
    pub fn new(text: &str) -> Option<Self> {
        let b = text.as_bytes();
        (b.len() < 32).then(|| {
            let mut n = [0u8; 32];
            n[..b.len()].copy_from_slice(b);
            Self(n)
        })
    }

    /// `text`, cut at 31 bytes (on a character boundary).
    pub fn truncated(text: &str) -> Self {
        let mut end = text.len().min(31);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        Self::new(&text[..end]).unwrap_or_default()
    }

    pub fn as_str(&self) -> &str {
        let len = self.0.iter().position(|&b| b == 0).unwrap_or(32);
        std::str::from_utf8(&self.0[..len]).unwrap_or("")
    }
}

impl std::fmt::Debug for Name {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

impl std::fmt::Display for Name {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What the instrument was doing when a frame was taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
#[repr(u8)]
pub enum Phase {
    /// Pre-calibration sweep in a uniform field (docs/method.md §4).
    Precal = 0,
    /// Rotating-bench experiment with the dipole source (§5–§6).
    Bench = 1,
    /// Survey: the calibrated instrument in use.
    Survey = 2,
    /// Anything else (warm-up, transport).
    #[default]
    Idle = 3,
}

impl Phase {
    pub const ALL: [Phase; 4] = [Phase::Precal, Phase::Bench, Phase::Survey, Phase::Idle];

    /// The name used in files (`precal`, `bench`, `survey`, `idle`).
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Precal => "precal",
            Phase::Bench => "bench",
            Phase::Survey => "survey",
            Phase::Idle => "idle",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.as_str() == s.trim())
    }

    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|p| *p as u8 == code)
    }
}

/// Bit flags of a frame (`RawFrame::flags`).
pub mod flags {
    /// Sensor `k` (0-based) saturated on at least one axis: bit `k`.
    pub const fn saturated(sensor: usize) -> u32 {
        1 << sensor
    }
    /// Sensor `k` (0-based) dropped out (its values are NaN): bit `4 + k`.
    pub const fn dropout(sensor: usize) -> u32 {
        1 << (4 + sensor)
    }
    /// The scalar magnetometer lost lock (its value is NaN): bit 8.
    pub const SCALAR_DROPOUT: u32 = 1 << 8;
    /// Corrected frames: one sensor was unusable, the tensor and centre
    /// field come from the other three (valid, less redundant): bit 9.
    pub const TENSOR_FROM_THREE: u32 = 1 << 9;
    /// Corrected frames: too few usable sensors, tensor and centre field are
    /// NaN: bit 10.
    pub const TENSOR_INVALID: u32 = 1 << 10;
    /// Geo frames: no navigation at the frame's time (before the first or
    /// after the last sample): position, attitude and NED values are NaN: bit 11.
    pub const NAV_MISSING: u32 = 1 << 11;
    /// All bits defined by this schema version.
    pub const KNOWN: u32 = 0xfff;
    /// Text for the schema metadata.
    pub const DESCRIPTION: &str = "bit k (0-3): sensor k+1 saturated; bit 4+k: sensor k+1 dropout (values NaN); bit 8: scalar dropout (NaN); bit 9: tensor from three sensors; bit 10: tensor invalid (NaN); bit 11: no navigation at this time (world-frame values NaN)";
}

/// One sample of the instrument, as delivered (docs/method.md §1).
///
/// The vector readings are in nT in each sensor's own axes after the
/// nominal (passport) conversion; nothing of the calibration is applied.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct RawFrame {
    /// Sequence number, increasing by one per frame from the source.
    pub seq: u64,
    /// Time of the sample, seconds since the start of the session.
    pub t_s: f64,
    /// `b_nt[k][axis]`: sensor `k+1`, axis x/y/z, nT, sensor `k+1` axes.
    pub b_nt: [[f64; 3]; N_SENSORS],
    /// Scalar (quantum) magnetometer, nT; NaN when absent.
    pub scalar_nt: f64,
    /// Bench encoder azimuth, degrees; NaN off the bench.
    pub azimuth_deg: f64,
    /// Signed instantaneous dipole moment from the measured coil current,
    /// A·m²; 0 when the source is off.
    pub moment_am2: f64,
    /// See [`flags`].
    pub flags: u32,
    /// A [`Phase`] code; read it with [`RawFrame::phase`].
    pub phase: u8,
    pub _reserved: [u8; 3],
}

impl Default for RawFrame {
    fn default() -> Self {
        Self {
            seq: 0,
            t_s: 0.0,
            b_nt: [[0.0; 3]; N_SENSORS],
            scalar_nt: f64::NAN,
            azimuth_deg: f64::NAN,
            moment_am2: 0.0,
            flags: 0,
            phase: Phase::Idle as u8,
            _reserved: [0; 3],
        }
    }
}

impl RawFrame {
    /// The phase, or `None` for a code this schema version does not define.
    pub fn phase(&self) -> Option<Phase> {
        Phase::from_code(self.phase)
    }

    pub fn set_phase(&mut self, phase: Phase) {
        self.phase = phase as u8;
    }

    /// Whether sensor `k` (0-based) is usable ([`SensorFrame::sensor_ok`]).
    #[inline(always)]
    pub fn sensor_ok(&self, k: usize) -> bool {
        SensorFrame::sensor_ok(self, k)
    }
}

/// One frame after the calibration (issue: survey correction): every
/// sensor's field in the common platform frame (the base sensor's calibrated
/// axes), and the linear-field fit across the array — the field at the
/// array centre and the gradient tensor — with its invariants.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct CorrectedFrame {
    pub seq: u64,
    pub t_s: f64,
    /// Sensor `k+1`'s calibrated field, platform frame, nT (NaN when unusable).
    pub b_nt: [[f64; 3]; N_SENSORS],
    /// Field at the array centre, platform frame, nT.
    pub centre_nt: [f64; 3],
    /// Gradient tensor `G_ij = ∂B_i/∂x_j`, platform frame, nT/m, its five
    /// independent components `xx, xy, xz, yy, yz` (`zz = −xx − yy`).
    pub gradient_nt_per_m: [f64; 5],
    /// Frobenius norm of `G`, nT/m.
    pub tensor_norm_nt_per_m: f64,
    /// Clark's normalised source strength `√(−λ₂² − λ₁λ₃)`, nT/m.
    pub nss_nt_per_m: f64,
    /// RMS misfit of the linear-field model over the sensors' components, nT.
    pub fit_residual_nt: f64,
    /// The raw frame's flags plus [`flags::TENSOR_FROM_THREE`], [`flags::TENSOR_INVALID`].
    pub flags: u32,
    pub phase: u8,
    pub _reserved: [u8; 3],
}

impl Default for CorrectedFrame {
    fn default() -> Self {
        Self {
            seq: 0,
            t_s: 0.0,
            b_nt: [[f64::NAN; 3]; N_SENSORS],
            centre_nt: [f64::NAN; 3],
            gradient_nt_per_m: [f64::NAN; 5],
            tensor_norm_nt_per_m: f64::NAN,
            nss_nt_per_m: f64::NAN,
            fit_residual_nt: f64::NAN,
            flags: 0,
            phase: Phase::Idle as u8,
            _reserved: [0; 3],
        }
    }
}

impl CorrectedFrame {
    /// The full 3×3 tensor, row-major.
    pub fn gradient_matrix(&self) -> [[f64; 3]; 3] {
        let g = self.gradient_nt_per_m;
        [[g[0], g[1], g[2]], [g[1], g[3], g[4]], [g[2], g[4], -g[0] - g[3]]]
    }
}

/// A dipole target located from the tensor and the field as the platform
/// passes it (one per pass: a run of frames whose normalised source strength
/// exceeds the locator's threshold), at the pass's strongest frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct TargetFrame {
    /// `seq` of the frame with the strongest signal.
    pub seq: u64,
    pub t_s: f64,
    /// Target position from the array centre, platform frame at `seq`, m.
    pub position_m: [f64; 3],
    pub position_sigma_m: [f64; 3],
    /// Moment, platform frame, A·m².
    pub moment_am2: [f64; 3],
    pub moment_sigma_am2: [f64; 3],
    /// Peak normalised source strength of the pass, nT/m.
    pub nss_peak_nt_per_m: f64,
    /// Frames in the pass.
    pub frames: u32,
    /// Frames used for the estimate (around the peak).
    pub frames_used: u32,
}

/// A navigation sample of the platform (GNSS position, INS attitude), on
/// the magnetic frames' clock (`t_s`). A position is either geodetic or
/// local, an attitude either angles or a quaternion: the other form's
/// columns are NaN (or absent from a file).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct NavFrame {
    /// Sequence number, +1 per sample of the navigation source.
    pub seq: u64,
    pub t_s: f64,
    /// WGS84 latitude and longitude, deg, and ellipsoidal height, m, of the
    /// navigation reference point.
    pub geodetic: [f64; 3],
    /// East, north, up of the reference point from the survey's origin, m.
    pub enu_m: [f64; 3],
    /// Roll, pitch, heading of the platform axes in north-east-down, deg
    /// (heading from north towards east).
    pub attitude_deg: [f64; 3],
    /// The same as a unit quaternion `w, x, y, z` turning platform axes
    /// into north-east-down.
    pub quaternion: [f64; 4],
    /// Velocity north, east, down, m/s.
    pub velocity_ned_m_s: [f64; 3],
}

impl Default for NavFrame {
    fn default() -> Self {
        Self {
            seq: 0,
            t_s: 0.0,
            geodetic: [f64::NAN; 3],
            enu_m: [f64::NAN; 3],
            attitude_deg: [f64::NAN; 3],
            quaternion: [f64::NAN; 4],
            velocity_ned_m_s: [f64::NAN; 3],
        }
    }
}

/// A corrected frame in the world frame (docs/method.md §9): the array
/// centre placed from the navigation, vectors and tensor turned into
/// north-east-down at the frame's attitude, the main field beside them.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct GeoFrame {
    /// `seq` of the corrected frame.
    pub seq: u64,
    pub t_s: f64,
    /// The array centre from the survey's origin, north-east-down, m.
    pub position_ned_m: [f64; 3],
    /// The array centre on WGS84: latitude, longitude (deg), ellipsoidal
    /// height (m); NaN when the navigation is local without a stated origin.
    pub geodetic: [f64; 3],
    /// The array's axes into north-east-down as a unit quaternion `w, x,
    /// y, z` (no trigonometry per frame; heading is `atan2(2(wz + xy),
    /// 1 − 2(y² + z²))`).
    pub quaternion: [f64; 4],
    /// Each sensor's calibrated field, NED, nT.
    pub b_ned_nt: [[f64; 3]; N_SENSORS],
    pub centre_ned_nt: [f64; 3],
    /// `G_ij = ∂B_i/∂x_j` in NED, nT/m: `nn, ne, nd, ee, ed` (`dd = −nn − ee`).
    pub gradient_ned_nt_per_m: [f64; 5],
    /// Normalised source strength (rotation invariant), nT/m.
    pub nss_nt_per_m: f64,
    /// The World Magnetic Model's main field at the centre, NED, nT; NaN
    /// without a survey date and a geodetic position.
    pub main_field_ned_nt: [f64; 3],
    /// Total-field anomaly `|B_centre| − |B_main|`, nT.
    pub anomaly_total_nt: f64,
    /// The corrected frame's flags plus [`flags::NAV_MISSING`].
    pub flags: u32,
    /// The survey line, 1, 2, … in the order flown; 0 in a turn or without
    /// navigation (docs/method.md §9, *Lines*: the track split at its turns).
    pub line: u32,
    pub phase: u8,
    pub _reserved: [u8; 7],
}

impl Default for GeoFrame {
    fn default() -> Self {
        Self {
            seq: 0,
            t_s: 0.0,
            position_ned_m: [f64::NAN; 3],
            geodetic: [f64::NAN; 3],
            quaternion: [f64::NAN; 4],
            b_ned_nt: [[f64::NAN; 3]; N_SENSORS],
            centre_ned_nt: [f64::NAN; 3],
            gradient_ned_nt_per_m: [f64::NAN; 5],
            nss_nt_per_m: f64::NAN,
            main_field_ned_nt: [f64::NAN; 3],
            anomaly_total_nt: f64::NAN,
            flags: 0,
            phase: Phase::Idle as u8,
            line: 0,
            _reserved: [0; 7],
        }
    }
}

/// A target in the world frame: the passes that saw one source, merged
/// (docs/method.md §9 eq. 22).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct GeoTargetFrame {
    /// Target number, 0, 1, … in the order the survey found them.
    pub seq: u64,
    /// Time of the peak of its first pass.
    pub t_s: f64,
    /// From the survey's origin, north-east-down, m, and 1σ per axis (for
    /// a target that is not a dipole, at least the distance it was seen
    /// from).
    pub position_ned_m: [f64; 3],
    pub position_sigma_m: [f64; 3],
    /// Latitude, longitude (deg), ellipsoidal height (m); NaN without a
    /// geodetic origin.
    pub geodetic: [f64; 3],
    /// Moment, NED, A·m², and 1σ per axis.
    pub moment_ned_am2: [f64; 3],
    pub moment_sigma_am2: [f64; 3],
    /// Strongest normalised source strength over its passes, nT/m.
    pub nss_peak_nt_per_m: f64,
    /// `χ²/dof` of the passes' positions about the merged one; NaN for one pass.
    pub chi2_per_dof: f64,
    /// How far the field is from a dipole's: what the dipole fit leaves of
    /// the sensors' differences beyond their noise, over what it explains
    /// (RMS, best pass): below 0.15 for a dipole, 0.3 and more for a line.
    pub misfit_rel: f64,
    /// The tensor's middle eigenvalue over its largest (magnitudes, the
    /// largest over the passes): a line's field does not change along it,
    /// so near 0; 0.3–0.5 for a dipole.
    pub middle_eigenvalue_ratio: f64,
    /// Passes merged into it.
    pub passes: u32,
    /// [`target_quality`] bits.
    pub quality: u32,
}

impl Default for GeoTargetFrame {
    fn default() -> Self {
        Self {
            seq: 0,
            t_s: 0.0,
            position_ned_m: [f64::NAN; 3],
            position_sigma_m: [f64::NAN; 3],
            geodetic: [f64::NAN; 3],
            moment_ned_am2: [f64::NAN; 3],
            moment_sigma_am2: [f64::NAN; 3],
            nss_peak_nt_per_m: f64::NAN,
            chi2_per_dof: f64::NAN,
            misfit_rel: f64::NAN,
            middle_eigenvalue_ratio: f64::NAN,
            passes: 0,
            quality: 0,
        }
    }
}

/// One straight segment of a line source — a pipe or a cable — in the world
/// frame: the passes over it fitted together (docs/method.md §9 eqs. 27–28).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct GeoLineFrame {
    /// Segment number, 0, 1, … in the order the survey found them.
    pub seq: u64,
    /// Time of the peak of its first pass.
    pub t_s: f64,
    /// Its ends, from the survey's origin, north-east-down, m: its first
    /// and last crossings, or the bend where it joins another segment.
    pub a_ned_m: [f64; 3],
    pub b_ned_m: [f64; 3],
    /// The ends on WGS84: latitude, longitude (deg), ellipsoidal height (m);
    /// NaN without a geodetic origin.
    pub a_geodetic: [f64; 3],
    pub b_geodetic: [f64; 3],
    /// From north towards east, in [0°, 180°), and 1σ, deg.
    pub azimuth_deg: f64,
    pub azimuth_sigma_deg: f64,
    /// Below the horizontal towards `b`, and 1σ (0 and 0: held level when
    /// fewer than three passes saw it), deg.
    pub dip_deg: f64,
    pub dip_sigma_deg: f64,
    /// 1σ of its position across it (horizontal) and in depth, at the
    /// middle of its crossings, m.
    pub across_sigma_m: f64,
    pub down_sigma_m: f64,
    /// Current along the azimuth and 1σ, A; NaN for a line without one (a
    /// magnetised pipe).
    pub current_a: f64,
    pub current_sigma_a: f64,
    /// Magnetic moment per length across the line (horizontal, to the right
    /// of the azimuth) and normal to it (down for a level line), and 1σ,
    /// A·m²/m; NaN for a line without one (a current).
    pub moment_across_am: f64,
    pub moment_normal_am: f64,
    pub moment_sigma_across_am: f64,
    pub moment_sigma_normal_am: f64,
    /// Strongest normalised source strength over its passes, nT/m.
    pub nss_peak_nt_per_m: f64,
    /// Of the joint fit to its passes' frames; and what it leaves of the
    /// sensors' differences beyond their noise over what it explains.
    pub chi2_per_dof: f64,
    pub misfit_rel: f64,
    /// Passes fitted together.
    pub passes: u32,
    /// Line source number: the segments of one pipe, joined at its bends,
    /// share it.
    pub source: u32,
    /// Bit 0: end `a` is joined to another segment; bit 1: end `b`.
    pub joined: u32,
    pub _reserved: [u8; 4],
}

impl Default for GeoLineFrame {
    fn default() -> Self {
        Self {
            seq: 0,
            t_s: 0.0,
            a_ned_m: [f64::NAN; 3],
            b_ned_m: [f64::NAN; 3],
            a_geodetic: [f64::NAN; 3],
            b_geodetic: [f64::NAN; 3],
            azimuth_deg: f64::NAN,
            azimuth_sigma_deg: f64::NAN,
            dip_deg: f64::NAN,
            dip_sigma_deg: f64::NAN,
            across_sigma_m: f64::NAN,
            down_sigma_m: f64::NAN,
            current_a: f64::NAN,
            current_sigma_a: f64::NAN,
            moment_across_am: f64::NAN,
            moment_normal_am: f64::NAN,
            moment_sigma_across_am: f64::NAN,
            moment_sigma_normal_am: f64::NAN,
            nss_peak_nt_per_m: f64::NAN,
            chi2_per_dof: f64::NAN,
            misfit_rel: f64::NAN,
            passes: 0,
            source: 0,
            joined: 0,
            _reserved: [0; 4],
        }
    }
}

/// Bits of [`GeoTargetFrame::quality`].
pub mod target_quality {
    /// The field is not a dipole's (`misfit_rel` above the locator's
    /// limit, or `middle_eigenvalue_ratio` below its: a line): a pipe, a
    /// cable, several sources; the position is where the fit put it, not a
    /// point to dig at: bit 0.
    pub const NOT_A_DIPOLE: u32 = 1;
    /// The passes disagree more than their σ (`χ²/dof` above 10): bit 1.
    pub const PASSES_DISAGREE: u32 = 1 << 1;
    pub const DESCRIPTION: &str = "bit 0: the field is not a dipole's (misfit_rel above, or middle_eigenvalue_ratio below, its limit: a line or several sources, not a point target); bit 1: the passes disagree beyond their sigma (chi2_per_dof > 10)";
}

/// Ground truth of the digital twin for one frame (same `seq`).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct TruthFrame {
    pub seq: u64,
    pub t_s: f64,
    /// True total field at sensor `k+1`, nT, in that sensor's calibrated
    /// axes (the frame its true pre-calibration maps to), before noise.
    pub b_true_nt: [[f64; 3]; N_SENSORS],
    /// The part of `b_true_nt` due to the source (bench dipole or survey
    /// targets), same axes.
    pub b_source_nt: [[f64; 3]; N_SENSORS],
    /// Earth field at the platform origin, lab frame (north, east, down), nT.
    pub earth_ned_nt: [f64; 3],
    /// True field magnitude at the scalar sensor, nT, before noise.
    pub scalar_true_nt: f64,
    /// Attitude of the platform (mechanical) frame in the lab: heading,
    /// pitch, roll, degrees (see `magpipe_physics::rotation`).
    pub attitude_deg: [f64; 3],
    /// Platform origin in the lab frame (north, east, down), m.
    pub position_ned_m: [f64; 3],
    /// True turntable angle, degrees (NaN off the bench).
    pub azimuth_true_deg: f64,
    /// True dipole moment magnitude (signed), A·m².
    pub moment_true_am2: f64,
    pub phase: u8,
    pub _reserved: [u8; 7],
}

impl Default for TruthFrame {
    fn default() -> Self {
        Self {
            seq: 0,
            t_s: 0.0,
            b_true_nt: [[0.0; 3]; N_SENSORS],
            b_source_nt: [[0.0; 3]; N_SENSORS],
            earth_ned_nt: [0.0; 3],
            scalar_true_nt: 0.0,
            attitude_deg: [0.0; 3],
            position_ned_m: [0.0; 3],
            azimuth_true_deg: f64::NAN,
            moment_true_am2: 0.0,
            phase: Phase::Idle as u8,
            _reserved: [0; 7],
        }
    }
}

/// One frame after each sensor's pre-calibration (docs/method.md §4, eq. 5):
/// `C = T Z − X_o` per sensor, still in that sensor's own axes, and how far
/// `|C|` is from the reference magnitude.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "shm", derive(ZeroCopySend))]
#[repr(C)]
pub struct PrecalibratedFrame {
    /// `seq` of the raw frame.
    pub seq: u64,
    pub t_s: f64,
    /// `c_nt[k][axis]`: sensor `k+1` after its pre-calibration, its own
    /// (calibrated) axes, nT; NaN when the sensor is unusable.
    pub c_nt: [[f64; 3]; N_SENSORS],
    /// `|C| − T` of sensor `k+1`, nT; NaN without a reference magnitude.
    pub misfit_nt: [f64; N_SENSORS],
    pub scalar_nt: f64,
    pub azimuth_deg: f64,
    pub moment_am2: f64,
    /// The raw frame's [`flags`].
    pub flags: u32,
    pub phase: u8,
    pub _reserved: [u8; 3],
}

impl Default for PrecalibratedFrame {
    fn default() -> Self {
        Self {
            seq: 0,
            t_s: 0.0,
            c_nt: [[f64::NAN; 3]; N_SENSORS],
            misfit_nt: [f64::NAN; N_SENSORS],
            scalar_nt: f64::NAN,
            azimuth_deg: f64::NAN,
            moment_am2: 0.0,
            flags: 0,
            phase: Phase::Idle as u8,
            _reserved: [0; 3],
        }
    }
}

/// What the calibration's reductions read of a frame: one vector per
/// sensor and the bench channels. Raw and pre-calibrated frames both have
/// them, so a reduction is written once.
pub trait SensorFrame {
    fn phase(&self) -> Option<Phase>;
    fn t_s(&self) -> f64;
    fn azimuth_deg(&self) -> f64;
    fn moment_am2(&self) -> f64;
    /// Sensor `k`'s vector, nT.
    fn vector_nt(&self, k: usize) -> [f64; 3];
    /// Whether sensor `k` (0-based) is usable: not saturated, not dropped
    /// out, all three axes finite.
    fn sensor_ok(&self, k: usize) -> bool;
}

macro_rules! sensor_frame {
    ($ty:ident, $field:ident) => {
        impl SensorFrame for $ty {
            fn phase(&self) -> Option<Phase> {
                Phase::from_code(self.phase)
            }
            fn t_s(&self) -> f64 {
                self.t_s
            }
            fn azimuth_deg(&self) -> f64 {
                self.azimuth_deg
            }
            fn moment_am2(&self) -> f64 {
                self.moment_am2
            }
            fn vector_nt(&self, k: usize) -> [f64; 3] {
                self.$field[k]
            }
            #[inline(always)]
            fn sensor_ok(&self, k: usize) -> bool {
                self.flags & (flags::saturated(k) | flags::dropout(k)) == 0
                    && self.$field[k].iter().all(|v| v.is_finite())
            }
        }
    };
}

sensor_frame!(RawFrame, b_nt);
sensor_frame!(PrecalibratedFrame, c_nt);

/// The frame types a stream can carry, keyed by their schema name
/// (`raw_frame`, …): what `pipeline.toml` and file metadata call them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FrameType {
    Raw,
    Corrected,
    Target,
    Truth,
    Precalibrated,
    PrecalSolution,
    BenchStop,
    BaseSolution,
    PoseSolution,
    Nav,
    Geo,
    GeoTarget,
    GeoLine,
}

impl FrameType {
    pub const ALL: [FrameType; 13] = [
        FrameType::Raw,
        FrameType::Corrected,
        FrameType::Target,
        FrameType::Truth,
        FrameType::Precalibrated,
        FrameType::PrecalSolution,
        FrameType::BenchStop,
        FrameType::BaseSolution,
        FrameType::PoseSolution,
        FrameType::Nav,
        FrameType::Geo,
        FrameType::GeoTarget,
        FrameType::GeoLine,
    ];

    pub fn schema_name(self) -> &'static str {
        use crate::columns::Record;
        use crate::solution::*;
        match self {
            FrameType::Raw => RawFrame::SCHEMA_NAME,
            FrameType::Corrected => CorrectedFrame::SCHEMA_NAME,
            FrameType::Target => TargetFrame::SCHEMA_NAME,
            FrameType::Truth => TruthFrame::SCHEMA_NAME,
            FrameType::Precalibrated => PrecalibratedFrame::SCHEMA_NAME,
            FrameType::PrecalSolution => PrecalRow::SCHEMA_NAME,
            FrameType::BenchStop => StopRow::SCHEMA_NAME,
            FrameType::BaseSolution => BaseRow::SCHEMA_NAME,
            FrameType::PoseSolution => PoseRow::SCHEMA_NAME,
            FrameType::Nav => NavFrame::SCHEMA_NAME,
            FrameType::Geo => GeoFrame::SCHEMA_NAME,
            FrameType::GeoTarget => GeoTargetFrame::SCHEMA_NAME,
            FrameType::GeoLine => GeoLineFrame::SCHEMA_NAME,
        }
    }

    /// Whether a stream of this type carries every `seq` ([`crate::columns::Record::CONTIGUOUS_SEQ`]).
    pub fn contiguous_seq(self) -> bool {
        use crate::columns::Record;
        use crate::solution::*;
        match self {
            FrameType::Raw => RawFrame::CONTIGUOUS_SEQ,
            FrameType::Corrected => CorrectedFrame::CONTIGUOUS_SEQ,
            FrameType::Target => TargetFrame::CONTIGUOUS_SEQ,
            FrameType::Truth => TruthFrame::CONTIGUOUS_SEQ,
            FrameType::Precalibrated => PrecalibratedFrame::CONTIGUOUS_SEQ,
            FrameType::PrecalSolution => PrecalRow::CONTIGUOUS_SEQ,
            FrameType::BenchStop => StopRow::CONTIGUOUS_SEQ,
            FrameType::BaseSolution => BaseRow::CONTIGUOUS_SEQ,
            FrameType::PoseSolution => PoseRow::CONTIGUOUS_SEQ,
            FrameType::Nav => NavFrame::CONTIGUOUS_SEQ,
            FrameType::Geo => GeoFrame::CONTIGUOUS_SEQ,
            FrameType::GeoTarget => GeoTargetFrame::CONTIGUOUS_SEQ,
            FrameType::GeoLine => GeoLineFrame::CONTIGUOUS_SEQ,
        }
    }

    pub fn from_schema_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.schema_name() == name)
    }

    /// `raw_frame, corrected_frame, …`, for error messages.
    pub fn names() -> String {
        Self::ALL.map(Self::schema_name).join(", ")
    }
}

impl std::fmt::Display for FrameType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.schema_name())
    }
}

impl<'de> serde::Deserialize<'de> for FrameType {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        Self::from_schema_name(&name).ok_or_else(|| {
            serde::de::Error::custom(format!("unknown frame type `{name}`; use one of {}", Self::names()))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_have_no_implicit_padding() {
        // 8 + 8 + 96 + 3·8 + 4 + 1 + 3 bytes.
        assert_eq!(std::mem::size_of::<RawFrame>(), 144);
        assert_eq!(std::mem::align_of::<RawFrame>(), 8);
        // 8 + 8 + 96 + 96 + 24 + 8 + 24 + 24 + 8 + 8 + 8 bytes.
        assert_eq!(std::mem::size_of::<TruthFrame>(), 312);
        // 8 + 8 + 96 + 24 + 40 + 3·8 + 4 + 1 + 3 bytes.
        assert_eq!(std::mem::size_of::<CorrectedFrame>(), 208);
        // 8 + 8 + 4·24 + 8 + 4 + 4 bytes.
        assert_eq!(std::mem::size_of::<TargetFrame>(), 128);
        // 8 + 8 + 96 + 32 + 3·8 + 4 + 1 + 3 bytes.
        assert_eq!(std::mem::size_of::<PrecalibratedFrame>(), 176);
        // 8 + 8 + 3·24 + 32 + 24 bytes.
        assert_eq!(std::mem::size_of::<NavFrame>(), 144);
    }

    #[test]
    fn phase_names_and_codes_round_trip() {
        for p in Phase::ALL {
            assert_eq!(Phase::from_name(p.as_str()), Some(p));
            assert_eq!(Phase::from_code(p as u8), Some(p));
        }
        assert_eq!(Phase::from_code(9), None);
        assert_eq!(Phase::from_name("calibration"), None);
    }
}
