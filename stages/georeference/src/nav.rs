//! The navigation stream joined to the magnetic frames by time (docs/method.md
//! §9 eq. 19): position linear between the two samples around a frame's
//! `t_s`, attitude by spherical interpolation (slerp) of their quaternions.

use magpipe_schemas::NavFrame;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::geodesy::{Geodetic, LocalFrame};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NavError {
    #[error("the navigation stream is empty")]
    Empty,
    #[error(
        "navigation row {row} (seq {seq}): t_s {t_s} s does not follow the previous row's {previous} s; navigation must be in time order without repeats"
    )]
    NotIncreasing { row: usize, seq: u64, t_s: f64, previous: f64 },
    #[error(
        "navigation row {row} (seq {seq}): no position (give lat_deg, lon_deg, height_m or east_m, north_m, up_m) or no attitude (give roll_deg, pitch_deg, heading_deg or q_w, q_x, q_y, q_z)"
    )]
    Incomplete { row: usize, seq: u64 },
    #[error(
        "navigation row {row} (seq {seq}) gives its position in the other form than the first row (geodetic, or local east/north/up): use one form throughout"
    )]
    MixedPositions { row: usize, seq: u64 },
    #[error(
        "the magnetic frames ({mag_start_s:.3}–{mag_end_s:.3} s) and the navigation ({nav_start_s:.3}–{nav_end_s:.3} s) do not overlap: are both on the same clock (the same time origin and unit)?"
    )]
    NoOverlap { mag_start_s: f64, mag_end_s: f64, nav_start_s: f64, nav_end_s: f64 },
    #[error("the main field: {0}")]
    MainField(String),
    #[error("t_s {t_s} s is outside the navigation ({nav_start_s:.3}–{nav_end_s:.3} s)")]
    Outside { t_s: f64, nav_start_s: f64, nav_end_s: f64 },
}

/// Where the platform is and how it lies at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavSample {
    /// The navigation reference point from the local origin, north-east-down, m.
    pub position_ned_m: Vector3<f64>,
    /// Turns platform axes into north-east-down.
    pub attitude: UnitQuaternion<f64>,
    /// The reference point on WGS84 (latitude, longitude in rad, height in
    /// m); NaN when the track has no geodetic origin.
    pub geodetic: [f64; 3],
    /// Radians of latitude per metre north and of longitude per metre east
    /// here (the radii of curvature): offsets of a few metres onto WGS84.
    pub rad_per_m: [f64; 2],
}

/// A navigation stream ready to be sampled at any time it spans; rows may
/// arrive while it is used ([`NavTrack::push`]).
#[derive(Debug, Clone)]
pub struct NavTrack {
    t_s: Vec<f64>,
    samples: Vec<NavSample>,
    /// The attitude's turn from each sample to the next, as a rotation
    /// vector in the first one's axes: slerp is `q_a · exp(w · step)`.
    steps: Vec<Vector3<f64>>,
    origin: Option<Geodetic>,
    frame: Option<LocalFrame>,
    /// Whether positions come as WGS84 (set by the first row).
    geodetic_input: Option<bool>,
    rows: usize,
}

impl NavTrack {
    /// From rows in time order ([`NavTrack::push`]).
    pub fn new(rows: &[NavFrame], origin: Option<Geodetic>) -> Result<Self, NavError> {
        let mut track = Self::empty(origin);
        for r in rows {
            track.push(r)?;
        }
        if track.is_empty() {
            return Err(NavError::Empty);
        }
        Ok(track)
    }

    /// A track without rows yet. Geodetic positions are taken relative to
    /// `origin` (default: the first row's position); local east/north/up as
    /// they are, placed on WGS84 around `origin` when one is given.
    pub fn empty(origin: Option<Geodetic>) -> Self {
        Self {
            t_s: Vec::new(),
            samples: Vec::new(),
            steps: Vec::new(),
            origin,
            frame: origin.map(LocalFrame::new),
            geodetic_input: None,
            rows: 0,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }

    /// Appends one row, after the last in time; refuses it naming its row
    /// number (from the first ever pushed) and seq.
    pub fn push(&mut self, r: &NavFrame) -> Result<(), NavError> {
        let row = self.rows;
        self.rows += 1;
        let previous = self.t_s.last().copied().unwrap_or(f64::NEG_INFINITY);
        if !r.t_s.is_finite() || r.t_s <= previous {
            return Err(NavError::NotIncreasing { row, seq: r.seq, t_s: r.t_s, previous });
        }
        let has_geodetic = r.geodetic.iter().all(|v| v.is_finite());
        let has_local = r.enu_m.iter().all(|v| v.is_finite());
        if !has_geodetic && !has_local {
            return Err(NavError::Incomplete { row, seq: r.seq });
        }
        let geodetic_input = *self.geodetic_input.get_or_insert(has_geodetic);
        let position_ned_m = if geodetic_input {
            let g = Geodetic::from_deg(r.geodetic[0], r.geodetic[1], r.geodetic[2]);
            if !has_geodetic {
                return Err(NavError::MixedPositions { row, seq: r.seq });
            }
            self.frame.get_or_insert_with(|| LocalFrame::new(self.origin.unwrap_or(g))).ned_of(&g)
        } else {
            if !has_local {
                return Err(NavError::MixedPositions { row, seq: r.seq });
            }
            Vector3::new(r.enu_m[1], r.enu_m[0], -r.enu_m[2])
        };
        let geodetic = match (&self.frame, geodetic_input) {
            (_, true) => [r.geodetic[0].to_radians(), r.geodetic[1].to_radians(), r.geodetic[2]],
            (Some(f), false) => {
                let g = f.geodetic_of(&position_ned_m);
                [g.lat_rad, g.lon_rad, g.height_m]
            }
            (None, false) => [f64::NAN; 3],
        };
        let attitude = attitude_of(r).ok_or(NavError::Incomplete { row, seq: r.seq })?;
        let rad_per_m = Geodetic { lat_rad: geodetic[0], lon_rad: geodetic[1], height_m: geodetic[2] }.rad_per_m();
        if let Some(last) = self.samples.last() {
            self.steps.push(small_log(&(last.attitude.inverse() * attitude)));
        }
        self.t_s.push(r.t_s);
        self.samples.push(NavSample { position_ned_m, attitude, geodetic, rad_per_m });
        Ok(())
    }

    /// Drops the samples that no time from `t_s` on needs (all but the last
    /// one before it): a live join keeps only the navigation it still needs.
    /// Returns how many it dropped.
    pub fn forget_before(&mut self, t_s: f64) -> usize {
        let j = self.t_s.partition_point(|&t| t < t_s).saturating_sub(1);
        if j <= 1024 {
            return 0;
        }
        self.t_s.drain(..j);
        self.samples.drain(..j);
        self.steps.drain(..j);
        j
    }

    /// First and last time, s.
    pub fn span_s(&self) -> (f64, f64) {
        match (self.t_s.first(), self.t_s.last()) {
            (Some(&a), Some(&b)) => (a, b),
            _ => (f64::NAN, f64::NAN),
        }
    }

    /// The local frame positions are placed on WGS84 with (`None`: local
    /// input without a stated origin).
    pub fn frame(&self) -> Option<&LocalFrame> {
        self.frame.as_ref()
    }

    /// Refuses magnetic frames spanning `mag_start_s..=mag_end_s` that this
    /// track does not overlap at all, naming both time ranges.
    pub fn check_overlap(&self, mag_start_s: f64, mag_end_s: f64) -> Result<(), NavError> {
        let (nav_start_s, nav_end_s) = self.span_s();
        if !(mag_end_s >= nav_start_s && mag_start_s <= nav_end_s) {
            return Err(NavError::NoOverlap { mag_start_s, mag_end_s, nav_start_s, nav_end_s });
        }
        Ok(())
    }

    /// The platform at `t_s` (eq. 19): linear in position, slerp in attitude.
    pub fn at(&self, t_s: f64) -> Result<NavSample, NavError> {
        self.at_near(t_s, &mut 0)
    }

    /// [`NavTrack::at`], the search starting at `hint` (the index of the
    /// sample at or after the last time asked for; updated): times asked
    /// for in order cost no search.
    pub fn at_near(&self, t_s: f64, hint: &mut usize) -> Result<NavSample, NavError> {
        let (nav_start_s, nav_end_s) = self.span_s();
        if !(nav_start_s..=nav_end_s).contains(&t_s) {
            return Err(NavError::Outside { t_s, nav_start_s, nav_end_s });
        }
        // The first sample at or after t_s.
        let mut j = (*hint).min(self.t_s.len() - 1);
        if self.t_s[j] < t_s || (j > 0 && self.t_s[j - 1] >= t_s) {
            j = if j + 1 < self.t_s.len() && self.t_s[j] < t_s && self.t_s[j + 1] >= t_s {
                j + 1
            } else {
                self.t_s.partition_point(|&t| t < t_s)
            };
        }
        *hint = j;
        if self.t_s[j] == t_s {
            return Ok(self.samples[j]);
        }
        let (a, b) = (&self.samples[j - 1], &self.samples[j]);
        let w = (t_s - self.t_s[j - 1]) / (self.t_s[j] - self.t_s[j - 1]);
        let lerp = |x: &[f64], y: &[f64], i: usize| x[i] + w * (y[i] - x[i]);
        Ok(NavSample {
            position_ned_m: a.position_ned_m.lerp(&b.position_ned_m, w),
            attitude: a.attitude * small_turn(&(self.steps[j - 1] * w)),
            geodetic: std::array::from_fn(|i| lerp(&a.geodetic, &b.geodetic, i)),
            rad_per_m: std::array::from_fn(|i| lerp(&a.rad_per_m, &b.rad_per_m, i)),
        })
    }
}

/// `exp` of the rotation vector `v`: for the small turns between two
/// navigation samples by its series (exact to 1e-12 below 0.2 rad), no
/// trigonometry per frame.
fn small_turn(v: &Vector3<f64>) -> UnitQuaternion<f64> {
    let x2 = v.norm_squared() / 4.0;
    if x2 > 0.01 {
        return UnitQuaternion::from_scaled_axis(*v);
    }
    // q = (cos x, sin x · v/|v|) with x = |v|/2.
    let cos = 1.0 - x2 / 2.0 * (1.0 - x2 / 12.0 * (1.0 - x2 / 30.0));
    let sin_over = 0.5 * (1.0 - x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0)));
    UnitQuaternion::new_unchecked(Quaternion::new(cos, v.x * sin_over, v.y * sin_over, v.z * sin_over))
}

/// The rotation vector of `q` (its `log`, the inverse of [`small_turn`]):
/// for a small turn by its series, `2 v asin(|v|)/|v|` with `v` the vector
/// part (`w > 0`), exact to 1e-13 below 0.02 rad.
fn small_log(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let (w, v) = (q.w, q.imag());
    let s2 = v.norm_squared();
    if s2 > 1e-4 || w <= 0.0 {
        return q.scaled_axis();
    }
    v * (2.0 * (1.0 + s2 / 6.0 * (1.0 + 0.45 * s2)))
}

/// The row's attitude, from its quaternion if it has one, else its angles.
fn attitude_of(r: &NavFrame) -> Option<UnitQuaternion<f64>> {
    let q = r.quaternion;
    if q.iter().all(|v| v.is_finite()) {
        let q = Quaternion::new(q[0], q[1], q[2], q[3]);
        return (q.norm() > 0.5).then(|| UnitQuaternion::from_quaternion(q));
    }
    let [roll, pitch, heading] = r.attitude_deg;
    // Rz(heading)·Ry(pitch)·Rx(roll), as `rotation::from_heading_pitch_roll`.
    [roll, pitch, heading]
        .iter()
        .all(|v| v.is_finite())
        .then(|| UnitQuaternion::from_euler_angles(roll.to_radians(), pitch.to_radians(), heading.to_radians()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use magpipe_physics::rotation;

    #[test]
    fn the_series_turn_is_the_exact_one() {
        for v in [Vector3::new(0.1, -0.05, 0.12), Vector3::new(1e-9, 0.0, 0.0), Vector3::new(0.0, 0.19, 0.0)] {
            let d = small_turn(&v).angle_to(&UnitQuaternion::from_scaled_axis(v));
            assert!(d < 1e-12, "{v}: {d}");
        }
    }

    #[test]
    fn the_series_log_is_the_exact_one() {
        for v in [Vector3::new(0.01, -0.005, 0.012), Vector3::new(1e-9, 0.0, 0.0), Vector3::new(0.0, 0.019, 0.0)] {
            let q = UnitQuaternion::from_scaled_axis(v);
            assert!((small_log(&q) - v).norm() < 1e-13, "{v}: {}", small_log(&q));
            assert!((small_log(&q) - q.scaled_axis()).norm() < 1e-13);
        }
    }

    #[test]
    fn angles_turn_platform_axes_into_north_east_down_as_the_rotation_module_does() {
        let (roll, pitch, heading) = (12.0f64, -7.0f64, 233.0f64);
        let row = NavFrame { attitude_deg: [roll, pitch, heading], enu_m: [0.0; 3], ..Default::default() };
        let q = attitude_of(&row).unwrap();
        let r = rotation::from_heading_pitch_roll(heading.to_radians(), pitch.to_radians(), roll.to_radians());
        assert!((q.to_rotation_matrix().matrix() - r.matrix()).norm() < 1e-12);
    }
}
