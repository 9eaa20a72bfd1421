//! Rotations, exact and small-angle.
//!
//! A rotation is parameterised by its rotation vector `α` (axis × angle, rad):
//! `R = exp([α]×)`, active (see the crate conventions). For small angles
//! `R ≈ I + [α]×`, error `O(|α|²)`.

use nalgebra::{Matrix3, Rotation3, Vector3};

/// The cross-product matrix: `skew(a) · v = a × v`.
pub fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// The exact rotation `exp([α]×)` of rotation vector `alpha_rad`.
pub fn exact(alpha_rad: &Vector3<f64>) -> Rotation3<f64> {
    Rotation3::new(*alpha_rad)
}

/// The first-order rotation matrix `I + [α]×` (not orthonormal).
pub fn small_angle(alpha_rad: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::identity() + skew(alpha_rad)
}

/// The rotation vector of `r`: the inverse of [`exact`] for angles below π.
pub fn rotation_vector(r: &Rotation3<f64>) -> Vector3<f64> {
    r.scaled_axis()
}

/// `R_lab_platform = Rz(heading) · Ry(pitch) · Rx(roll)`, angles in radians.
pub fn from_heading_pitch_roll(heading_rad: f64, pitch_rad: f64, roll_rad: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), heading_rad)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), pitch_rad)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), roll_rad)
}

/// Heading, pitch and roll (rad) of `r`, the inverse of
/// [`from_heading_pitch_roll`] for |pitch| < 90°.
pub fn heading_pitch_roll(r: &Rotation3<f64>) -> (f64, f64, f64) {
    let m = r.matrix();
    let pitch = (-m[(2, 0)]).clamp(-1.0, 1.0).asin();
    let heading = m[(1, 0)].atan2(m[(0, 0)]);
    let roll = m[(2, 1)].atan2(m[(2, 2)]);
    (heading, pitch, roll)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn exact_rotations_stay_orthonormal_and_invert(
            x in -3.0f64..3.0, y in -3.0f64..3.0, z in -3.0f64..3.0
        ) {
            let a = Vector3::new(x, y, z);
            prop_assume!(a.norm() < 3.1);
            let r = exact(&a);
            let m = r.matrix();
            prop_assert!((m.transpose() * m - Matrix3::identity()).norm() < 1e-12);
            prop_assert!((m.determinant() - 1.0).abs() < 1e-12);
            prop_assert!((rotation_vector(&r) - a).norm() < 1e-9);
        }

        #[test]
        fn attitude_angles_round_trip(
            h in -3.1f64..3.1, p in -1.5f64..1.5, r in -3.1f64..3.1
        ) {
            let rot = from_heading_pitch_roll(h, p, r);
            let (h2, p2, r2) = heading_pitch_roll(&rot);
            prop_assert!((from_heading_pitch_roll(h2, p2, r2).matrix() - rot.matrix()).norm() < 1e-9);
        }
    }

    #[test]
    fn small_angle_error_is_second_order() {
        for scale in [1e-2, 1e-3, 1e-4] {
            let a = Vector3::new(0.3, -0.5, 0.8) * scale;
            let err = (small_angle(&a) - exact(&a).matrix()).norm();
            assert!(err < a.norm_squared(), "{err} at {scale}");
        }
    }

    #[test]
    fn positive_heading_turns_north_to_east() {
        let r = from_heading_pitch_roll(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        assert!((r * Vector3::x() - Vector3::y()).norm() < 1e-12);
    }
}
