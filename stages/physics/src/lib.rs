//! Physics and estimators shared by every magpipe stage: the dipole source
//! (docs/method.md §2), the sensor error models (eq. 5 and eq. 15), rotations, the
//! World Magnetic Model, Potter's square-root filter (eq. 10–11), dense
//! least squares with priors and a spike gate.
//!
//! # Conventions (used by the whole project)
//!
//! * **Units.** Lengths in metres, magnetic induction in **nanotesla**, dipole
//!   moments in A·m², angles in **radians** (degrees only at the edges: file
//!   columns and printed reports say `_deg`). The medium is air, `μ = 1`.
//! * **Vectors and frames.** A field vector is a [`nalgebra::Vector3`], a
//!   position a [`nalgebra::Point3`] (or a displacement `Vector3` where a
//!   difference of points is meant). Frames are right-handed:
//!   - *lab* (bench or survey site): x north, y east, z down (NED), origin at
//!     the bench rotation centre (or the survey origin);
//!   - *platform*: the gradiometer body; x forward, y right, z down when the
//!     platform is level at heading 0. After calibration the platform axes
//!     are the base sensor's calibrated axes (see [`pose`]);
//!   - *sensor k*: the three sensitivity axes of fluxgate k.
//! * **Rotations are active.** `R_a_b` maps the coordinates of a vector in
//!   frame `b` to its coordinates in frame `a`: `v_a = R_a_b · v_b`.
//!   Attitude angles are heading (yaw, about z), then pitch (about the new
//!   y), then roll (about the new x): `R_lab_platform = Rz(ψ)·Ry(θ)·Rx(φ)`.
//!   A positive heading turns x from north towards east (clockwise seen from
//!   above, since z points down).

pub mod coil;
pub mod dipole;
pub mod geodesy;
pub mod geomagnetic;
pub mod least_squares;
pub mod line_source;
pub mod pose;
pub mod potter;
pub mod rotation;
pub mod sensor_model;
pub mod spike_gate;
pub mod tensor_invariants;

pub use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
