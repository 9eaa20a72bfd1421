//! Pose of a sensor relative to the base sensor: method.md eq. (15).
//!
//! The platform frame is the base sensor's calibrated axes. Sensor `i`'s
//! calibrated reading `C` (after its own pre-calibration, eq. 5) of a field
//! whose platform-frame value at the sensor is `B` is
//!
//! ```text
//! C = (I + E(β)) · R(α)ᵀ · B
//! ```
//!
//! * `α` (rad): rotation vector of the sensor's axes relative to the
//!   platform, `R(α) = R_platform_sensor` (active; see [`crate::rotation`]).
//! * `β_ij` (rad): cross-angle of axis `i` of the sensor towards axis `j` of
//!   the base sensor, the off-diagonal of `E` in `C_i = B_i + Σ_j E_ij B_j`
//!   (diagonal zero). Order as in eq. (15): `β12, β13, β21, β23, β31, β32`.
//! * `x` (m): displacement of the sensor from its nominal position, platform
//!   frame; it enters through where `B` is evaluated.
//!
//! A small rotation alone is the antisymmetric `E = −[α]×`:
//! `β12 = α3, β13 = −α2, β21 = −α3, β23 = α1, β31 = α2, β32 = −α1`.
//! Rotation and the antisymmetric part of `β` therefore describe the same
//! motion; an estimator fits one or the other (the 9-parameter variant of
//! method.md §6 keeps only `β`). In this convention a field with no
//! z-component cannot reveal `β13` and `β23` (they multiply `B_z`); these are
//! the paper's `β31, β32` in its own index order.

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::rotation;

/// `(row, column)` of each cross-angle in `E`, in eq. (15) order.
pub const CROSS_ANGLE_INDEX: [(usize, usize); 6] = [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)];
/// Names of the cross-angles, in eq. (15) order.
pub const CROSS_ANGLE_NAMES: [&str; 6] = ["beta12", "beta13", "beta21", "beta23", "beta31", "beta32"];

/// The state of eq. (15).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RelativePose {
    pub rotation_rad: Vector3<f64>,
    pub displacement_m: Vector3<f64>,
    pub cross_angles_rad: [f64; 6],
}

impl RelativePose {
    /// `E(β)`.
    pub fn cross_matrix(&self) -> Matrix3<f64> {
        let mut e = Matrix3::zeros();
        for (k, &(i, j)) in CROSS_ANGLE_INDEX.iter().enumerate() {
            e[(i, j)] = self.cross_angles_rad[k];
        }
        e
    }

    /// The matrix mapping the platform-frame field to the sensor reading,
    /// with the rotation exact (`exact = true`) or first-order.
    pub fn reading_matrix(&self, exact: bool) -> Matrix3<f64> {
        let r_t = if exact {
            rotation::exact(&self.rotation_rad).matrix().transpose()
        } else {
            rotation::small_angle(&self.rotation_rad).transpose()
        };
        (Matrix3::identity() + self.cross_matrix()) * r_t
    }

    /// The sensor's calibrated reading of platform-frame field `b_nt`.
    pub fn reading(&self, b_nt: &Vector3<f64>, exact: bool) -> Vector3<f64> {
        self.reading_matrix(exact) * b_nt
    }
}

/// The cross-angles that describe a rotation `R_platform_sensor` to first
/// order: the off-diagonal of `Rᵀ − I`.
pub fn cross_angles_of_rotation(r: &Rotation3<f64>) -> [f64; 6] {
    let e = r.matrix().transpose() - Matrix3::identity();
    CROSS_ANGLE_INDEX.map(|(i, j)| e[(i, j)])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_rotation_equals_its_antisymmetric_cross_angles() {
        let a = Vector3::new(2e-3, -1e-3, 3e-3);
        let rot = RelativePose { rotation_rad: a, ..Default::default() };
        let beta = cross_angles_of_rotation(&rotation::exact(&a));
        let want = [a.z, -a.y, -a.z, a.x, a.y, -a.x];
        for k in 0..6 {
            assert!((beta[k] - want[k]).abs() < 1e-5, "{k}: {} vs {}", beta[k], want[k]);
        }
        let crossed = RelativePose { cross_angles_rad: want, ..Default::default() };
        let b = Vector3::new(20e3, -3e3, 45e3);
        // First-order agreement: the difference is O(|α|² |B|).
        let diff = (rot.reading(&b, true) - crossed.reading(&b, false)).norm();
        assert!(diff < 2.0 * a.norm_squared() * b.norm(), "{diff}");
    }

    #[test]
    fn horizontal_field_hides_the_terms_multiplying_bz() {
        let b = Vector3::new(600.0, 80.0, 0.0);
        let base = RelativePose::default().reading(&b, true);
        for (k, name) in CROSS_ANGLE_NAMES.iter().enumerate() {
            let mut p = RelativePose::default();
            p.cross_angles_rad[k] = 1e-2;
            let visible = (p.reading(&b, true) - base).norm() > 0.0;
            let multiplies_bz = CROSS_ANGLE_INDEX[k].1 == 2;
            assert_eq!(visible, !multiplies_bz, "{name}");
        }
    }
}
