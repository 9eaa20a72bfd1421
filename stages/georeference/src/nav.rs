//! The navigation stream joined to the magnetic frames by time (docs/method.md
//! §9 eq. 19): position linear between the two samples around a frame's
//! `t_s`, attitude by spherical interpolation (slerp) of their quaternions.

use magpipe_physics::rotation;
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
}

/// A navigation stream ready to be sampled at any time it spans.
#[derive(Debug, Clone)]
pub struct NavTrack {
    t_s: Vec<f64>,
    samples: Vec<NavSample>,
    frame: Option<LocalFrame>,
}

impl NavTrack {
    /// From rows in time order. Geodetic positions are taken relative to
    /// `origin` (default: the first row's position); local east/north/up as
    /// they are.
    pub fn new(rows: &[NavFrame], origin: Option<Geodetic>) -> Result<Self, NavError> {
        let first = rows.first().ok_or(NavError::Empty)?;
        let geodetic = first.geodetic.iter().all(|v| v.is_finite());
        let frame = geodetic.then(|| {
            LocalFrame::new(origin.unwrap_or(Geodetic::from_deg(
                first.geodetic[0],
                first.geodetic[1],
                first.geodetic[2],
            )))
        });
        let mut t_s = Vec::with_capacity(rows.len());
        let mut samples = Vec::with_capacity(rows.len());
        for (row, r) in rows.iter().enumerate() {
            let previous = t_s.last().copied().unwrap_or(f64::NEG_INFINITY);
            if !r.t_s.is_finite() || r.t_s <= previous {
                return Err(NavError::NotIncreasing { row, seq: r.seq, t_s: r.t_s, previous });
            }
            let position_ned_m = match &frame {
                Some(f) if r.geodetic.iter().all(|v| v.is_finite()) => {
                    f.ned_of(&Geodetic::from_deg(r.geodetic[0], r.geodetic[1], r.geodetic[2]))
                }
                None if r.enu_m.iter().all(|v| v.is_finite()) => Vector3::new(r.enu_m[1], r.enu_m[0], -r.enu_m[2]),
                Some(_) if r.enu_m.iter().all(|v| v.is_finite()) => {
                    return Err(NavError::MixedPositions { row, seq: r.seq });
                }
                None if r.geodetic.iter().all(|v| v.is_finite()) => {
                    return Err(NavError::MixedPositions { row, seq: r.seq });
                }
                _ => return Err(NavError::Incomplete { row, seq: r.seq }),
            };
            let attitude = attitude_of(r).ok_or(NavError::Incomplete { row, seq: r.seq })?;
            t_s.push(r.t_s);
            samples.push(NavSample { position_ned_m, attitude });
        }
        Ok(Self { t_s, samples, frame })
    }

    /// First and last time, s.
    pub fn span_s(&self) -> (f64, f64) {
        (self.t_s[0], self.t_s[self.t_s.len() - 1])
    }

    /// The local frame geodetic positions are taken in (`None`: local input).
    pub fn frame(&self) -> Option<&LocalFrame> {
        self.frame.as_ref()
    }

    /// Refuses magnetic frames spanning `mag_start_s..=mag_end_s` that this
    /// track does not overlap at all, naming both time ranges.
    pub fn check_overlap(&self, mag_start_s: f64, mag_end_s: f64) -> Result<(), NavError> {
        let (nav_start_s, nav_end_s) = self.span_s();
        if mag_end_s < nav_start_s || mag_start_s > nav_end_s {
            return Err(NavError::NoOverlap { mag_start_s, mag_end_s, nav_start_s, nav_end_s });
        }
        Ok(())
    }

    /// The platform at `t_s` (eq. 19): linear in position, slerp in attitude.
    pub fn at(&self, t_s: f64) -> Result<NavSample, NavError> {
        let (nav_start_s, nav_end_s) = self.span_s();
        if !(nav_start_s..=nav_end_s).contains(&t_s) {
            return Err(NavError::Outside { t_s, nav_start_s, nav_end_s });
        }
        // The first sample at or after t_s.
        let j = self.t_s.partition_point(|&t| t < t_s);
        if self.t_s[j] == t_s {
            return Ok(self.samples[j]);
        }
        let (a, b) = (&self.samples[j - 1], &self.samples[j]);
        let w = (t_s - self.t_s[j - 1]) / (self.t_s[j] - self.t_s[j - 1]);
        Ok(NavSample {
            position_ned_m: a.position_ned_m.lerp(&b.position_ned_m, w),
            attitude: a.attitude.slerp(&b.attitude, w),
        })
    }
}

/// The row's attitude, from its quaternion if it has one, else its angles.
fn attitude_of(r: &NavFrame) -> Option<UnitQuaternion<f64>> {
    let q = r.quaternion;
    if q.iter().all(|v| v.is_finite()) {
        let q = Quaternion::new(q[0], q[1], q[2], q[3]);
        return (q.norm() > 0.5).then(|| UnitQuaternion::from_quaternion(q));
    }
    let [roll, pitch, heading] = r.attitude_deg;
    [roll, pitch, heading].iter().all(|v| v.is_finite()).then(|| {
        UnitQuaternion::from_rotation_matrix(&rotation::from_heading_pitch_roll(
            heading.to_radians(),
            pitch.to_radians(),
            roll.to_radians(),
        ))
    })
}
