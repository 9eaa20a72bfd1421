//! Survey frames in the world frame (docs/method.md §9): the navigation
//! stream joined by time ([`nav`], eq. 19), each corrected frame's vectors,
//! centre field and gradient tensor turned into north-east-down at the
//! frame's attitude (eq. 21), the array centre placed in a local frame
//! around a stated origin and on WGS84 ([`geodesy`], eq. 20).

pub mod geodesy;
pub mod nav;
pub mod targets;

use magpipe_physics::rotation;
use magpipe_schemas::instrument::NavigationSpec;
use magpipe_schemas::{CorrectedFrame, N_SENSORS};
use nalgebra::{Matrix3, Rotation3, Vector3};

pub use nav::{NavError, NavSample, NavTrack};

/// One corrected frame in the world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeoFrame {
    pub seq: u64,
    pub t_s: f64,
    /// The array centre from the local origin, north-east-down, m.
    pub position_ned_m: Vector3<f64>,
    /// Each sensor's field, NED, nT (NaN where the frame had none).
    pub b_ned_nt: [Vector3<f64>; N_SENSORS],
    pub centre_ned_nt: Vector3<f64>,
    /// `G_ij = ∂B_i/∂x_j` in NED, nT/m.
    pub gradient_ned_nt_per_m: Matrix3<f64>,
}

/// The array's mounting on the navigation: its axes into the navigation's
/// platform axes, and its centre from the reference point there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mounting {
    pub boresight: Rotation3<f64>,
    pub lever_m: Vector3<f64>,
}

impl Mounting {
    pub fn from_spec(spec: &NavigationSpec) -> Self {
        Self {
            boresight: rotation::exact(&Vector3::from(spec.boresight_deg).map(f64::to_radians)),
            lever_m: Vector3::from(spec.lever_m),
        }
    }
}

/// The symmetric, traceless tensor of the five components `correct` writes.
pub fn tensor(g: &[f64; 5]) -> Matrix3<f64> {
    let [xx, xy, xz, yy, yz] = *g;
    Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, -xx - yy)
}

/// `f` at the platform pose `nav` (eq. 21): vectors `R b`, the tensor
/// `R G Rᵀ`, with `R` the array's axes into NED (attitude after boresight);
/// the centre at the reference point plus the lever arm turned the same way.
pub fn georeference(f: &CorrectedFrame, nav: &NavSample, mounting: &Mounting) -> GeoFrame {
    let r_platform = nav.attitude.to_rotation_matrix();
    let r = r_platform * mounting.boresight;
    let m = r.matrix();
    GeoFrame {
        seq: f.seq,
        t_s: f.t_s,
        position_ned_m: nav.position_ned_m + r_platform * mounting.lever_m,
        b_ned_nt: std::array::from_fn(|k| m * Vector3::from(f.b_nt[k])),
        centre_ned_nt: m * Vector3::from(f.centre_nt),
        gradient_ned_nt_per_m: m * tensor(&f.gradient_nt_per_m) * m.transpose(),
    }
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
        let lever = Mounting { boresight: Rotation3::identity(), lever_m: Vector3::new(2.0, 0.0, 0.0) };
        let g = georeference(&f, &nav, &lever);
        assert!((g.centre_ned_nt - Vector3::new(0.0, 100.0, 0.0)).norm() < 1e-9, "{}", g.centre_ned_nt);
        assert!((g.position_ned_m - Vector3::new(0.0, 2.0, 0.0)).norm() < 1e-12, "a lever ahead points east");
        let (p, n) = (tensor(&f.gradient_nt_per_m), g.gradient_ned_nt_per_m);
        assert!((p.trace() - n.trace()).abs() < 1e-12 && (p.norm() - n.norm()).abs() < 1e-12);
        assert!((n[(1, 1)] - p[(0, 0)]).abs() < 1e-12, "∂B_e/∂e is the platform's ∂B_x/∂x");
    }
}
