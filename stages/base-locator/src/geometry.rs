//! The bench geometry of the whole-turn model: where the base sensor is and
//! how it is turned at every encoder angle, where the dipole is, and the
//! field it makes at any point of the platform.
//!
//! Frames (see `magpipe_physics` conventions): *lab* NED with north along
//! the turntable's x axis at encoder 0, origin at the rotation centre;
//! *turntable* turns with the bench, `R_lab_tt(ψ) = R_tilt · Rz(ψ)`;
//! *platform* = the base sensor's calibrated axes,
//! `R_lab_platform(ψ) = R_lab_tt(ψ) · R_tt_base`, with `R_tt_base` from the
//! azimuth zero (heading) and the base tilts (pitch, roll).

use magpipe_physics::tensor_invariants::tensor;
use magpipe_physics::{coil, rotation};
use nalgebra::{DVector, Matrix3, Rotation3, Vector3};

/// Index of each global parameter in the state vector of the whole-turn
/// fit, in `magpipe_schemas::calibration::BENCH_PARAMS` order, except that
/// the lever arm's horizontal part is held as a radial and a tangential
/// component along the nominal lever (see [`LeverBasis`]).
pub mod index {
    pub const DIPOLE: usize = 0;
    pub const LEVER_RADIAL: usize = 3;
    pub const LEVER_TANGENTIAL: usize = 4;
    pub const LEVER_Z: usize = 5;
    pub const DECLINATION: usize = 6;
    pub const INCLINATION: usize = 7;
    pub const MOMENT: usize = 8;
    pub const AZIMUTH_ZERO: usize = 9;
    pub const BASE_TILT_X: usize = 10;
    pub const BASE_TILT_Y: usize = 11;
    pub const AXIS_TILT_N: usize = 12;
    pub const AXIS_TILT_E: usize = 13;
    pub const EARTH: usize = 14;
    pub const EARTH_DRIFT: usize = 17;
    /// The site gradient's five components `nn, ne, nd, ee, ed`.
    pub const GRADIENT: usize = 20;
    pub const MOMENT_DRIFT: usize = 25;
    /// Per-stop setting errors follow.
    pub const GLOBAL: usize = 26;
}

/// Horizontal lever directions: `u` along the nominal lever, `v` ⟂ to it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeverBasis {
    pub u: Vector3<f64>,
    pub v: Vector3<f64>,
}

impl LeverBasis {
    pub fn new(nominal_lever_m: &Vector3<f64>) -> Self {
        let h = Vector3::new(nominal_lever_m.x, nominal_lever_m.y, 0.0);
        let u = if h.norm() > 0.0 { h.normalize() } else { Vector3::x() };
        Self { u, v: Vector3::new(-u.y, u.x, 0.0) }
    }

    pub fn lever(&self, radial: f64, tangential: f64, z: f64) -> Vector3<f64> {
        self.u * radial + self.v * tangential + Vector3::z() * z
    }
}

/// The nominal bench from the instrument file.
#[derive(Debug, Clone, PartialEq)]
pub struct Nominal {
    pub rotation_centre_m: Vector3<f64>,
    /// Base sensor, platform frame.
    pub base_position_m: Vector3<f64>,
    pub dipole_m: Vector3<f64>,
    pub declination_rad: f64,
    pub inclination_rad: f64,
    pub moment_am2: f64,
    /// The source coil's radius, m (0: a point dipole).
    pub coil_radius_m: f64,
}

impl Nominal {
    pub fn from_instrument(inst: &magpipe_schemas::instrument::Instrument) -> Self {
        let b = &inst.bench;
        Self {
            rotation_centre_m: Vector3::from(b.rotation_centre_m),
            base_position_m: Vector3::from(inst.sensors[inst.base_index()].position_m),
            dipole_m: Vector3::from(b.dipole_position_m),
            declination_rad: b.dipole_declination_deg.to_radians(),
            inclination_rad: b.dipole_inclination_deg.to_radians(),
            moment_am2: b.moment_am2,
            coil_radius_m: b.coil_radius_m,
        }
    }

    pub fn lever_m(&self) -> Vector3<f64> {
        self.base_position_m - self.rotation_centre_m
    }
}

/// Unit moment direction of a declination and inclination (rad), NED.
pub fn direction(declination_rad: f64, inclination_rad: f64) -> Vector3<f64> {
    Vector3::new(
        inclination_rad.cos() * declination_rad.cos(),
        inclination_rad.cos() * declination_rad.sin(),
        inclination_rad.sin(),
    )
}

/// The global part of a whole-turn state, evaluated.
#[derive(Debug, Clone, PartialEq)]
pub struct Geometry {
    pub tilt: Rotation3<f64>,
    pub r_tt_base: Rotation3<f64>,
    /// Base sensor from the rotation centre, turntable frame, m.
    pub lever_m: Vector3<f64>,
    pub dipole_m: Vector3<f64>,
    /// Moment per unit measured moment at the first stop, lab frame:
    /// `dir · M / M_nominal`.
    pub moment_per_reading: Vector3<f64>,
    /// Its relative change per second, which the reading does not show.
    pub moment_drift_rel_per_s: f64,
    pub earth_nt: Vector3<f64>,
    /// nT/s.
    pub earth_drift: Vector3<f64>,
    /// The site gradient, bench frame, nT/m.
    pub gradient_nt_per_m: Matrix3<f64>,
    /// Base sensor's nominal position, platform frame, m.
    pub base_position_m: Vector3<f64>,
    /// The source coil's radius, m (0: a point dipole).
    pub coil_radius_m: f64,
}

impl Geometry {
    pub fn from_state(x: &DVector<f64>, basis: &LeverBasis, nominal: &Nominal) -> Self {
        use index::*;
        Self {
            tilt: rotation::exact(&Vector3::new(x[AXIS_TILT_N], x[AXIS_TILT_E], 0.0)),
            r_tt_base: rotation::from_heading_pitch_roll(x[AZIMUTH_ZERO], x[BASE_TILT_Y], x[BASE_TILT_X]),
            lever_m: basis.lever(x[LEVER_RADIAL], x[LEVER_TANGENTIAL], x[LEVER_Z]),
            dipole_m: Vector3::new(x[DIPOLE], x[DIPOLE + 1], x[DIPOLE + 2]),
            moment_per_reading: direction(x[DECLINATION], x[INCLINATION]) * (x[MOMENT] / nominal.moment_am2),
            moment_drift_rel_per_s: x[MOMENT_DRIFT],
            earth_nt: Vector3::new(x[EARTH], x[EARTH + 1], x[EARTH + 2]),
            earth_drift: Vector3::new(x[EARTH_DRIFT], x[EARTH_DRIFT + 1], x[EARTH_DRIFT + 2]),
            gradient_nt_per_m: tensor(&std::array::from_fn(|i| x[GRADIENT + i])),
            base_position_m: nominal.base_position_m,
            coil_radius_m: nominal.coil_radius_m,
        }
    }

    /// `R_lab_platform` at true turntable angle `psi_rad`.
    pub fn r_lab_platform(&self, psi_rad: f64) -> Rotation3<f64> {
        self.tilt * Rotation3::from_axis_angle(&Vector3::z_axis(), psi_rad) * self.r_tt_base
    }

    /// Lab position (from the rotation centre) of a point at `p_m` in the
    /// platform frame (base sensor at its nominal position).
    pub fn lab_position(&self, psi_rad: f64, p_m: &Vector3<f64>) -> Vector3<f64> {
        let base = self.tilt * Rotation3::from_axis_angle(&Vector3::z_axis(), psi_rad) * self.lever_m;
        base + self.r_lab_platform(psi_rad) * (p_m - self.base_position_m)
    }

    /// Source field per unit measured moment at platform point `p_m`, `dt_s`
    /// after the first stop, in the platform frame, nT per A·m²: a point
    /// dipole (eq. 2), or the coil's circular loop (eq. 2a; a 10 cm coil at
    /// 2.5 m is 1.2e-3 off a dipole, which biases the dipole's distance by
    /// millimetres), with the moment's drift (eq. 13b).
    pub fn source_field(&self, psi_rad: f64, dt_s: f64, p_m: &Vector3<f64>) -> Vector3<f64> {
        let r = self.r_lab_platform(psi_rad);
        let m = self.moment_per_reading * (1.0 + self.moment_drift_rel_per_s * dt_s);
        r.inverse() * self.source_at(&(self.lab_position(psi_rad, p_m) - self.dipole_m), &m)
    }

    /// The source's field at `r_m` from its centre (lab axes) for moment `m_am2`.
    pub fn source_at(&self, r_m: &Vector3<f64>, m_am2: &Vector3<f64>) -> Vector3<f64> {
        coil::circular_loop_field_nt(r_m, m_am2, self.coil_radius_m)
    }

    /// The Earth field at the base sensor `dt_s` after the reference time,
    /// platform frame (docs/method.md eq. 13a): the field on the axis, its
    /// drift, and the site gradient across the base sensor's circle.
    pub fn earth_field(&self, psi_rad: f64, dt_s: f64) -> Vector3<f64> {
        let at_base = self.gradient_nt_per_m * self.lab_position(psi_rad, &self.base_position_m);
        self.r_lab_platform(psi_rad).inverse() * (self.earth_nt + self.earth_drift * dt_s + at_base)
    }
}
