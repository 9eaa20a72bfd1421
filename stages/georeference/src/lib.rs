//! Survey frames in the world frame (docs/method.md §9): the navigation
//! stream joined by time ([`nav`], eq. 19), each corrected frame's vectors,
//! centre field and gradient tensor turned into north-east-down at the
//! frame's attitude (eq. 21), the array centre placed in a local frame
//! around a stated origin and on WGS84 ([`geodesy`], eq. 20).

pub use magpipe_physics::geodesy;
pub mod dipole_fit;
pub mod join;
pub mod line_fit;
pub mod line_sources;
pub mod lines;
pub mod main_field;
pub mod nav;
#[cfg(feature = "stage")]
pub mod stage;
pub mod targets;

use magpipe_physics::rotation;
use magpipe_physics::tensor_invariants::nss_of_components;
use magpipe_schemas::frame::flags;
use magpipe_schemas::instrument::NavigationSpec;
use magpipe_schemas::{CorrectedFrame, GeoFrame};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

pub use join::{Join, JoinCounts};
pub use lines::{LineConfig, LineTracker};
pub use main_field::MainField;
pub use nav::{NavError, NavSample, NavTrack};

/// The array's mounting on the navigation: its axes into the navigation's
/// platform axes, and its centre from the reference point there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mounting {
    pub boresight: Rotation3<f64>,
    /// The same as a quaternion.
    pub boresight_q: UnitQuaternion<f64>,
    pub lever_m: Vector3<f64>,
}

impl Mounting {
    pub fn new(boresight: Rotation3<f64>, lever_m: Vector3<f64>) -> Self {
        Self { boresight, boresight_q: UnitQuaternion::from_rotation_matrix(&boresight), lever_m }
    }

    pub fn from_spec(spec: &NavigationSpec) -> Self {
        Self::new(rotation::exact(&Vector3::from(spec.boresight_deg).map(f64::to_radians)), Vector3::from(spec.lever_m))
    }
}

/// The symmetric, traceless tensor of the five components `correct` writes.
pub use magpipe_physics::tensor_invariants::tensor;

fn components(g: &Matrix3<f64>) -> [f64; 5] {
    [g[(0, 0)], g[(0, 1)], g[(0, 2)], g[(1, 1)], g[(1, 2)]]
}

/// Turns corrected frames into the world frame (eq. 21).
#[derive(Debug, Clone, Copy)]
pub struct Georeferencer {
    pub mounting: Mounting,
    /// The main field over the survey, when its date and origin are known.
    pub main_field: Option<MainField>,
}

impl Georeferencer {
    /// `f` at the platform pose `nav`: vectors `R b`, the tensor `R G Rᵀ`,
    /// with `R` the array's axes into NED (attitude after boresight); the
    /// centre at the reference point plus the lever arm turned the same way.
    #[inline]
    pub fn frame(&self, f: &CorrectedFrame, nav: &NavSample) -> GeoFrame {
        let r_platform = nav.attitude.to_rotation_matrix();
        let array = nav.attitude * self.mounting.boresight_q;
        let r = r_platform * self.mounting.boresight;
        let m = r.matrix();
        let lever_ned = r_platform * self.mounting.lever_m;
        let position = nav.position_ned_m + lever_ned;
        let [lat_rad, lon_rad, height_m] = nav.geodetic;
        let geodetic = [
            (lat_rad + lever_ned.x * nav.rad_per_m[0]).to_degrees(),
            (lon_rad + lever_ned.y * nav.rad_per_m[1]).to_degrees(),
            height_m - lever_ned.z,
        ];
        let centre = m * Vector3::from(f.centre_nt);
        let gradient = components(&(m * tensor(&f.gradient_nt_per_m) * m.transpose()));
        let (main, anomaly) = match &self.main_field {
            Some(mf) if lat_rad.is_finite() => {
                let b = mf.ned_nt(&position);
                (b.into(), centre.norm() - b.norm())
            }
            _ => ([f64::NAN; 3], f64::NAN),
        };
        GeoFrame {
            seq: f.seq,
            t_s: f.t_s,
            position_ned_m: position.into(),
            geodetic,
            quaternion: [array.w, array.i, array.j, array.k],
            b_ned_nt: std::array::from_fn(|k| (m * Vector3::from(f.b_nt[k])).into()),
            centre_ned_nt: centre.into(),
            gradient_ned_nt_per_m: gradient,
            nss_nt_per_m: if f.nss_nt_per_m.is_finite() { f.nss_nt_per_m } else { nss_of_components(&gradient) },
            main_field_ned_nt: main,
            anomaly_total_nt: anomaly,
            flags: f.flags,
            line: 0,
            phase: f.phase,
            _reserved: [0; 7],
        }
    }

    /// `f` where `track` has the platform at its time (`hint` as in
    /// [`NavTrack::at_near`]); `None` outside the track or at a NaN time.
    pub fn on_track(&self, track: &NavTrack, f: &CorrectedFrame, hint: &mut usize) -> Option<GeoFrame> {
        track.at_near(f.t_s, hint).ok().map(|nav| self.frame(f, &nav))
    }

    /// A frame the navigation does not cover: its own values, the world
    /// ones NaN, flagged.
    pub fn without_navigation(f: &CorrectedFrame) -> GeoFrame {
        GeoFrame {
            seq: f.seq,
            t_s: f.t_s,
            nss_nt_per_m: f.nss_nt_per_m,
            flags: f.flags | flags::NAV_MISSING,
            phase: f.phase,
            ..GeoFrame::default()
        }
    }
}

/// The array's axes into north-east-down of a geo frame (its quaternion).
pub fn array_axes(f: &GeoFrame) -> Rotation3<f64> {
    let [w, x, y, z] = f.quaternion;
    UnitQuaternion::new_normalize(nalgebra::Quaternion::new(w, x, y, z)).to_rotation_matrix()
}

/// `f` at the pose `nav` without a main-field model ([`Georeferencer::frame`]).
pub fn georeference(f: &CorrectedFrame, nav: &NavSample, mounting: &Mounting) -> GeoFrame {
    Georeferencer { mounting: *mounting, main_field: None }.frame(f, nav)
}

#[cfg(test)]
mod tests {
    use super::*;
    use magpipe_schemas::NavFrame;

    #[test]
    fn a_heading_of_90_degrees_turns_platform_x_to_east_and_keeps_the_invariants() {
        let rows: Vec<NavFrame> = [0.0, 1.0]
            .iter()
            .map(|&t| NavFrame { t_s: t, enu_m: [0.0, 0.0, 0.0], attitude_deg: [0.0, 0.0, 90.0], ..Default::default() })
            .collect();
        let track = NavTrack::new(&rows, None).unwrap();
        let nav = track.at(0.5).unwrap();
        let f = CorrectedFrame {
            centre_nt: [100.0, 0.0, 0.0],
            gradient_nt_per_m: [1.0, 2.0, 3.0, 4.0, 5.0],
            ..Default::default()
        };
        let lever = Mounting::new(Rotation3::identity(), Vector3::new(2.0, 0.0, 0.0));
        let g = georeference(&f, &nav, &lever);
        assert!(
            (Vector3::from(g.centre_ned_nt) - Vector3::new(0.0, 100.0, 0.0)).norm() < 1e-9,
            "{:?}",
            g.centre_ned_nt
        );
        assert!(
            (Vector3::from(g.position_ned_m) - Vector3::new(0.0, 2.0, 0.0)).norm() < 1e-12,
            "a lever ahead points east"
        );
        let q = nalgebra::Quaternion::new(g.quaternion[0], g.quaternion[1], g.quaternion[2], g.quaternion[3]);
        let (_, _, heading) = UnitQuaternion::new_unchecked(q).euler_angles();
        assert!((heading.to_degrees() - 90.0).abs() < 1e-9 && g.geodetic[0].is_nan());
        let (p, n) = (tensor(&f.gradient_nt_per_m), tensor(&g.gradient_ned_nt_per_m));
        assert!((p.trace() - n.trace()).abs() < 1e-12 && (p.norm() - n.norm()).abs() < 1e-12);
        assert!((n[(1, 1)] - p[(0, 0)]).abs() < 1e-12, "∂B_e/∂e is the platform's ∂B_x/∂x");
    }
}
