//! The ground truth of a session in the calibration-file format
//! (`truth.toml`), so an estimate compares with truth name by name.

use magpipe_physics::pose::cross_angles_of_rotation;
use magpipe_physics::rotation;
use magpipe_schemas::calibration::{
    AzimuthResult, BENCH_PARAMS, BenchCalibration, Calibration, CalibrationKind, POSE_PARAMS, PRECAL_PARAMS, Param,
    PoseResult, PrecalResult, Provenance, SensorCalibration,
};
use magpipe_schemas::provenance::utc_now_rfc3339;
use nalgebra::Vector3;

use crate::sim::Twin;

impl Twin {
    /// The truth of everything the three calibration stages estimate.
    ///
    /// The platform frame of a calibration is the base sensor's calibrated
    /// axes; its origin is placed so that the base sensor sits at its nominal
    /// position. Sensor positions and displacements are in that frame.
    pub fn truth_calibration(&self) -> Calibration {
        let inst = &self.loaded.instrument;
        let sc = &self.loaded.scenario;
        let provenance = Provenance {
            software_version: magpipe_schemas::columns::SOFTWARE_VERSION.into(),
            created_utc: utc_now_rfc3339(),
            source: format!("magpipe simulate {} (seed {})", self.loaded.scenario_path.display(), sc.seed),
            inputs_sha256: [
                ("scenario".to_string(), self.loaded.scenario_sha256.clone()),
                ("instrument".to_string(), self.loaded.instrument_sha256.clone()),
            ]
            .into_iter()
            .collect(),
        };
        let mut cal = Calibration::new(CalibrationKind::Truth, &inst.id, &inst.base_sensor, provenance);
        let b = inst.base_index();
        let base = &self.sensors[b];
        let base_nominal = Vector3::from(inst.sensors[b].position_m);
        let r_base_inv = base.r_platform_cal.inverse();
        for (k, (spec, s)) in inst.sensors.iter().zip(&self.sensors).enumerate() {
            let params = PRECAL_PARAMS.iter().zip(s.precal.x).map(|(n, v)| (n.to_string(), Param::truth(v))).collect();
            let precal = Some(PrecalResult { residual_rms_nt: None, frames_used: None, params });
            let pose = (k != b).then(|| {
                let r_rel = r_base_inv * s.r_platform_cal;
                let alpha = rotation::rotation_vector(&r_rel);
                let position = r_base_inv * (s.position_m - base.position_m) + base_nominal;
                let displacement = position - Vector3::from(spec.position_m);
                let beta = cross_angles_of_rotation(&r_rel);
                let values = alpha.iter().chain(displacement.iter()).chain(beta.iter());
                PoseResult {
                    variant: "truth".into(),
                    position_m: position.into(),
                    params: POSE_PARAMS.iter().zip(values).map(|(n, v)| (n.to_string(), Param::truth(*v))).collect(),
                    dropped: Vec::new(),
                    restriction: "cross-angles are the first-order (Rᵀ − I) form of the true rotation".into(),
                }
            });
            cal.sensors.push(SensorCalibration { id: spec.id.clone(), precal, pose });
        }
        if let Some(bench) = &self.bench {
            let centre = Vector3::from(inst.bench.rotation_centre_m);
            let lever = base.position_m - centre;
            let d = bench.moment_direction;
            let (heading, pitch, roll) = rotation::heading_pitch_roll(&base.r_platform_cal);
            let tilt = rotation::rotation_vector(&bench.r_tilt);
            let values = [
                bench.dipole_ned_m.x,
                bench.dipole_ned_m.y,
                bench.dipole_ned_m.z,
                lever.x,
                lever.y,
                lever.z,
                d.y.atan2(d.x),
                d.z.clamp(-1.0, 1.0).asin(),
                bench.moment_am2,
                heading,
                roll,
                pitch,
                tilt.x,
                tilt.y,
            ];
            let joint = BENCH_PARAMS.iter().zip(values).map(|(n, v)| (n.to_string(), Param::truth(v))).collect();
            let azimuths = bench
                .stops
                .iter()
                .map(|s| AzimuthResult {
                    azimuth_deg: s.azimuth_cmd_deg,
                    position_m: (s.r_lab_platform * lever - bench.dipole_ned_m).into(),
                    correction_m: [0.0; 3],
                    residual_nt: None,
                    sigma_m: None,
                })
                .collect();
            cal.bench = Some(BenchCalibration { joint, azimuths });
        }
        cal
    }
}
