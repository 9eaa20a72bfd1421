//! The Earth's main field over a survey from the World Magnetic Model
//! (docs/method.md §9 eq. 23c): the model is evaluated at the survey's
//! origin and a kilometre around it once, and linear in between. Over a
//! survey of a few kilometres the model's curvature (its field varies on the
//! scale of the Earth's radius) leaves well under 0.1 nT, and a frame costs
//! a 3×3 product instead of a degree-12 spherical-harmonic sum.

use magpipe_physics::geomagnetic::{Site, wmm_ned_nt};
use nalgebra::{Matrix3, Vector3};

use crate::geodesy::{Geodetic, LocalFrame};

/// The main field, linear around an origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MainField {
    at_origin_ned_nt: Vector3<f64>,
    /// `∂B_i/∂x_j` of the model in the local frame, nT/m (the model's own
    /// gradient and the turn of local north-east-down along the Earth).
    gradient_nt_per_m: Matrix3<f64>,
}

/// Half the step of the central differences, m.
const STEP_M: f64 = 500.0;

impl MainField {
    /// The model at `frame`'s origin on `date` (`YYYY-MM-DD`); the error
    /// says what is wrong in words.
    pub fn new(frame: &LocalFrame, date: &str) -> Result<Self, String> {
        let at = |ned_m: Vector3<f64>| {
            let g: Geodetic = frame.geodetic_of(&ned_m);
            wmm_ned_nt(&Site {
                latitude_deg: g.lat_rad.to_degrees(),
                longitude_deg: g.lon_rad.to_degrees(),
                altitude_m: g.height_m,
                date: date.into(),
            })
        };
        let at_origin_ned_nt = at(Vector3::zeros())?;
        let mut gradient_nt_per_m = Matrix3::zeros();
        for j in 0..3 {
            let step = Vector3::ith(j, STEP_M);
            let column = (at(step)? - at(-step)?) / (2.0 * STEP_M);
            gradient_nt_per_m.set_column(j, &column);
        }
        Ok(Self { at_origin_ned_nt, gradient_nt_per_m })
    }

    /// The main field at `position_ned_m` from the origin, nT.
    pub fn ned_nt(&self, position_ned_m: &Vector3<f64>) -> Vector3<f64> {
        self.at_origin_ned_nt + self.gradient_nt_per_m * position_ned_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_linear_model_matches_the_world_magnetic_model_across_a_survey() {
        let frame = LocalFrame::new(Geodetic::from_deg(55.75, 37.62, 150.0));
        let m = MainField::new(&frame, "2026-06-01").unwrap();
        let direct = |p: Vector3<f64>| {
            let g = frame.geodetic_of(&p);
            wmm_ned_nt(&Site {
                latitude_deg: g.lat_rad.to_degrees(),
                longitude_deg: g.lon_rad.to_degrees(),
                altitude_m: g.height_m,
                date: "2026-06-01".into(),
            })
            .unwrap()
        };
        // At the origin: the model itself (Moscow, 2026: about 52 000 nT, steeply down).
        let b0 = m.ned_nt(&Vector3::zeros());
        assert!((b0 - direct(Vector3::zeros())).norm() < 1e-9);
        assert!((50_000.0..56_000.0).contains(&b0.norm()) && b0.z > 0.9 * b0.norm(), "{b0}");
        // 2 km away: the linear model within 0.05 nT of the full one (the
        // model's f32 arithmetic alone is ~0.005 nT).
        for p in [Vector3::new(2000.0, 0.0, 0.0), Vector3::new(-1400.0, 1400.0, -50.0)] {
            let e = (m.ned_nt(&p) - direct(p)).norm();
            assert!(e < 0.05, "{p}: {e} nT");
        }
        // The field changes there by nT, so the gradient is not nothing.
        assert!((m.ned_nt(&Vector3::new(2000.0, 0.0, 0.0)) - b0).norm() > 1.0);
        assert!(MainField::new(&frame, "2019-13-01").unwrap_err().contains("2019-13-01"));
    }
}
