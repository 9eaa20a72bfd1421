//! Pose of a sensor relative to the base sensor: docs/method.md eq. (15).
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
//! docs/method.md §6 keeps only `β`). In this convention a field with no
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

/// First-order effective misalignment `E' = E(β) − [α]×`, off-diagonal, in
/// eq. (15) cross-angle order: what the data see of rotation and
/// cross-angles together.
fn effective(values: &[f64; 12]) -> [f64; 6] {
    let a = Vector3::new(values[0], values[1], values[2]);
    let s = rotation::skew(&a);
    std::array::from_fn(|k| {
        let (i, j) = CROSS_ANGLE_INDEX[k];
        values[6 + k] - s[(i, j)]
    })
}

/// The truth of a pose in the parameters an estimate kept.
///
/// `truth` and `estimate` are eq. (15) vectors (rotation, displacement,
/// cross-angles); `retained[i]` says whether the estimate fitted parameter
/// `i` (the others are held at the estimate's values). Displacements compare
/// as they are. When the estimate kept no cross-angle, the rotation compares
/// as it is. Otherwise the retained angles are the minimum-norm least-squares
/// solution of `E'(retained) = E'(truth)` — the first-order motion both
/// describe — which is also what a filter with equal priors on rotation and
/// cross-angles converges to.
pub fn equivalent_truth(truth: &[f64; 12], estimate: &[f64; 12], retained: &[bool; 12]) -> [f64; 12] {
    let mut out = *truth;
    if !retained[6..].iter().any(|&r| r) {
        return out;
    }
    let angles: Vec<usize> = (0..12).filter(|&i| !(3..6).contains(&i) && retained[i]).collect();
    let mut base = *estimate;
    for &i in &angles {
        base[i] = 0.0;
    }
    let target = effective(truth);
    let offset = effective(&base);
    // E' is linear in the angles: one column per retained angle.
    let mut a = nalgebra::DMatrix::zeros(6, angles.len());
    for (c, &i) in angles.iter().enumerate() {
        let mut unit = [0.0; 12];
        unit[i] = 1.0;
        let col = effective(&unit);
        for r in 0..6 {
            a[(r, c)] = col[r];
        }
    }
    let b = nalgebra::DVector::from_iterator(6, (0..6).map(|r| target[r] - offset[r]));
    if let Ok(x) = a.svd(true, true).solve(&b, 1e-12) {
        for (c, &i) in angles.iter().enumerate() {
            out[i] = x[c];
        }
    }
    out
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
    fn equivalent_truth_maps_a_rotation_onto_cross_angles() {
        let mut truth = [0.0; 12];
        truth[..3].copy_from_slice(&[2e-3, -1e-3, 3e-3]);
        // Variant 9: cross-angles only; they carry the rotation.
        let mut retained = [false; 12];
        retained[6..].iter_mut().for_each(|r| *r = true);
        let eq = equivalent_truth(&truth, &[0.0; 12], &retained);
        let want = [3e-3, 1e-3, -3e-3, 2e-3, -1e-3, -2e-3];
        for k in 0..6 {
            assert!((eq[6 + k] - want[k]).abs() < 1e-12, "{k}");
        }
        // Variant 12 after the decomposition: the rotation and beta21 kept;
        // alpha3 and beta21 together describe E'12 and E'21.
        let mut retained = [true; 12];
        for k in [6, 7, 9, 10, 11] {
            retained[k] = false;
        }
        let eq = equivalent_truth(&truth, &[0.0; 12], &retained);
        assert!((eq[2] - 3e-3).abs() < 1e-12 && eq[8].abs() < 1e-12, "{eq:?}");
        // No cross-angle kept: the truth as it is.
        assert_eq!(equivalent_truth(&truth, &[0.0; 12], &[true; 12].map(|_| false)), truth);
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
