//! The instrument description (`instrument.toml`): the nominal geometry and
//! passport values of a tensor magnetogradiometer and its bench.
//!
//! ```toml
//! format = "magpipe-instrument"
//! version = 1
//! id = "tmg-paper"
//! base_sensor = "s2"
//!
//! [[sensor]]                       # exactly four, in frame order s1..s4
//! id = "s1"
//! position_m = [0.25, 0.0, 0.0]    # nominal, platform frame
//! range_nt = 100000.0              # saturation limit per axis
//! [sensor.passport]                # B = K (u − Δ), docs/method.md §7
//! offset_nt = [1200.0, 2100.0, 2200.0]
//! k = [[0.987, -0.0435, -0.0178], [0.0, 0.988, -0.0093], [0.0214, 0.0, 0.906]]
//!
//! [scalar]
//! position_m = [0.0, 0.0, -0.3]
//!
//! [noise]
//! fluxgate_nt = 1.0                # 1σ per axis
//! scalar_nt = 0.1
//!
//! [bench]
//! rotation_centre_m = [0.0, 0.0, 0.0]   # point of the rotation axis, platform frame
//! dipole_position_m = [2.5, 0.0, 0.0]   # lab frame (NED), from the rotation centre
//! dipole_declination_deg = 5.2          # moment direction, from north towards east
//! dipole_inclination_deg = 0.0          # positive down
//! moment_am2 = 100.0
//! moment_sigma_rel = 2e-4              # coil-current accuracy (default 1e-3)
//! azimuth_sigma_deg = 0.01             # setting accuracy per stop (default 0.05)
//! dipole_position_sigma_m = 0.05       # accuracy of dipole_position_m (default)
//! field_model_sigma_nt = 0.5           # Earth field non-uniformity over a turn, at most (default)
//! coil_radius_m = 0.1                  # source coil's radius (default 0: a point dipole)
//!
//! [tolerance]                     # a pose parameter known worse is not applied (defaults)
//! rotation_rad = 1e-3
//! cross_angle_rad = 1e-3
//! displacement_m = 1e-3
//!
//! [navigation]                    # GNSS/INS reference point and axes (defaults 0)
//! lever_m = [0.0, 0.0, -0.4]      # the array centre from the reference point, its axes, m
//! boresight_deg = [0.0, 0.0, 0.0] # array axes turned into the navigation's (rotation vector)
//! ```
//!
//! A file may start from another and change only what differs (a second
//! lab's bench for the same instrument): `base = "paper-instrument.toml"`
//! (relative to this file) takes that file's tables, and this file's keys
//! replace theirs, table by table; an array (`[[sensor]]`) is replaced whole.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::SchemaError;
use crate::frame::N_SENSORS;

pub const FORMAT: &str = "magpipe-instrument";
pub const VERSION: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Instrument {
    pub format: String,
    pub version: u32,
    pub id: String,
    #[serde(default)]
    pub description: String,
    /// Id of the base sensor (docs/method.md §5; sensor 2 in the paper).
    pub base_sensor: String,
    #[serde(rename = "sensor")]
    pub sensors: Vec<SensorSpec>,
    pub scalar: ScalarSpec,
    pub noise: NoiseSpec,
    pub bench: BenchSpec,
    #[serde(default)]
    pub tolerance: ToleranceSpec,
    #[serde(default)]
    pub navigation: NavigationSpec,
}

/// How the array sits relative to the navigation (GNSS/INS) reference
/// point and axes: the array centre is `lever_m` from the reference point,
/// in the navigation's platform axes; the array's axes (the base sensor's
/// calibrated axes, in which `correct` writes its frames) turn into the
/// navigation's by the rotation vector `boresight_deg`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct NavigationSpec {
    pub lever_m: [f64; 3],
    pub boresight_deg: [f64; 3],
}

/// How well a pose parameter must be known to be applied (σ, 1σ): one
/// known worse is held at its nominal value and reported as dropped. The
/// defaults are what a machined mounting guarantees without any
/// calibration, a milliradian and a millimetre: an estimate looser than the
/// drawing adds nothing but its error (and the closing check then says
/// whether the calibration is fit for use).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ToleranceSpec {
    /// Rotation angles of a sensor's axes, rad.
    pub rotation_rad: f64,
    /// Cross-angles (non-orthogonality between sensors' axes), rad.
    pub cross_angle_rad: f64,
    /// Sensor displacements, m.
    pub displacement_m: f64,
}

impl Default for ToleranceSpec {
    fn default() -> Self {
        Self { rotation_rad: 1e-3, cross_angle_rad: 1e-3, displacement_m: 1e-3 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    pub id: String,
    /// Nominal position in the platform frame, m.
    pub position_m: [f64; 3],
    /// Saturation limit of each axis, nT.
    pub range_nt: f64,
    pub passport: Passport,
}

/// Factory conversion `B = K (u − Δ)`: `k[row][column]`, offset in nT.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Passport {
    pub offset_nt: [f64; 3],
    pub k: [[f64; 3]; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScalarSpec {
    /// Position in the platform frame, m.
    pub position_m: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseSpec {
    /// White noise of each fluxgate axis, 1σ, nT.
    pub fluxgate_nt: f64,
    /// White noise of the scalar magnetometer, 1σ, nT.
    pub scalar_nt: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchSpec {
    /// The point of the rotation axis, platform frame, m.
    pub rotation_centre_m: [f64; 3],
    /// Nominal dipole position, lab frame (NED) from the rotation centre, m.
    pub dipole_position_m: [f64; 3],
    /// Nominal moment direction: declination from north towards east, deg.
    pub dipole_declination_deg: f64,
    /// Nominal moment direction: inclination, positive down, deg.
    pub dipole_inclination_deg: f64,
    /// Nominal moment magnitude when on, A·m².
    pub moment_am2: f64,
    /// Accuracy of the moment from the measured coil current, relative, 1σ.
    #[serde(default = "default_moment_sigma_rel")]
    pub moment_sigma_rel: f64,
    /// Setting accuracy of each bench stop, deg, 1σ.
    #[serde(default = "default_azimuth_sigma_deg")]
    pub azimuth_sigma_deg: f64,
    /// Accuracy of the nominal dipole position, m, 1σ per axis.
    #[serde(default = "default_dipole_position_sigma_m")]
    pub dipole_position_sigma_m: f64,
    /// How far at most the Earth field at the bench departs from a uniform
    /// gradient with a linear drift over one turn (irregular variation from
    /// stop to stop), nT, 1σ per component: the turn's intercepts show how
    /// much of it there is (docs/method.md eq. 13c).
    #[serde(default = "default_field_model_sigma_nt")]
    pub field_model_sigma_nt: f64,
    /// Radius of the source coil, m: the base locator fits a circular loop
    /// of this radius (docs/method.md eq. 2a); 0 is a point dipole.
    #[serde(default)]
    pub coil_radius_m: f64,
}

fn default_field_model_sigma_nt() -> f64 {
    0.5
}

fn default_moment_sigma_rel() -> f64 {
    1e-3
}
fn default_azimuth_sigma_deg() -> f64 {
    0.05
}
fn default_dipole_position_sigma_m() -> f64 {
    0.05
}

impl BenchSpec {
    /// Unit moment direction in the lab frame (north, east, down).
    pub fn dipole_direction(&self) -> [f64; 3] {
        direction_ned(self.dipole_declination_deg, self.dipole_inclination_deg)
    }
}

/// Unit vector (north, east, down) of a declination and inclination in degrees.
pub fn direction_ned(declination_deg: f64, inclination_deg: f64) -> [f64; 3] {
    let (d, i) = (declination_deg.to_radians(), inclination_deg.to_radians());
    [i.cos() * d.cos(), i.cos() * d.sin(), i.sin()]
}

impl Instrument {
    pub fn load(path: &Path) -> Result<Self, SchemaError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| SchemaError::Io { path: path.to_path_buf(), source })?;
        Self::parse(path, &text)
    }

    /// Parses and validates; `path` names the source in errors, and its
    /// folder is where a `base` file is found.
    pub fn parse(path: &Path, text: &str) -> Result<Self, SchemaError> {
        let table = with_base(path, text)?;
        let inst: Self = table.try_into().map_err(|source| SchemaError::Toml { path: path.to_path_buf(), source })?;
        inst.validate(path)?;
        Ok(inst)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// Index (0-based, frame order) of the base sensor.
    pub fn base_index(&self) -> usize {
        self.sensors.iter().position(|s| s.id == self.base_sensor).unwrap_or(0)
    }

    pub fn validate(&self, path: &Path) -> Result<(), SchemaError> {
        let bad = |field: &str, message: String| {
            Err(SchemaError::Invalid { path: path.to_path_buf(), field: field.into(), message })
        };
        if self.format != FORMAT {
            return bad("format", format!("is `{}`, expected `{FORMAT}`", self.format));
        }
        if self.version != VERSION {
            return bad("version", format!("{} is not supported; this magpipe reads version {VERSION}", self.version));
        }
        if self.sensors.len() != N_SENSORS {
            return bad(
                "sensor",
                format!("{} sensors listed; a frame carries exactly {N_SENSORS}", self.sensors.len()),
            );
        }
        for (i, s) in self.sensors.iter().enumerate() {
            if self.sensors[..i].iter().any(|o| o.id == s.id) {
                return bad("sensor.id", format!("`{}` appears twice", s.id));
            }
            let finite = s
                .position_m
                .iter()
                .chain(&s.passport.offset_nt)
                .chain(s.passport.k.iter().flatten())
                .all(|v| v.is_finite());
            if !finite {
                return bad(&format!("sensor `{}`", s.id), "every number must be finite".into());
            }
            if det3(&s.passport.k).abs() < 1e-6 {
                return bad(
                    &format!("sensor `{}`.passport.k", s.id),
                    "is singular: a conversion matrix must be invertible".into(),
                );
            }
            if s.range_nt.is_nan() || s.range_nt <= 0.0 {
                return bad(&format!("sensor `{}`.range_nt", s.id), "must be positive".into());
            }
        }
        if !self.sensors.iter().any(|s| s.id == self.base_sensor) {
            let ids: Vec<_> = self.sensors.iter().map(|s| s.id.as_str()).collect();
            return bad("base_sensor", format!("`{}` is not one of the sensors {ids:?}", self.base_sensor));
        }
        if !(self.noise.fluxgate_nt > 0.0 && self.noise.scalar_nt > 0.0) {
            return bad("noise", "noise levels must be positive (they weight the estimators)".into());
        }
        let b = &self.bench;
        let bench_numbers = b.rotation_centre_m.iter().chain(&b.dipole_position_m).chain([
            &b.dipole_declination_deg,
            &b.dipole_inclination_deg,
            &b.moment_am2,
        ]);
        if !bench_numbers.into_iter().all(|v| v.is_finite()) || b.moment_am2 <= 0.0 {
            return bad("bench", "every number must be finite and moment_am2 positive".into());
        }
        let t = &self.tolerance;
        if ![t.rotation_rad, t.cross_angle_rad, t.displacement_m].iter().all(|v| *v > 0.0 && v.is_finite()) {
            return bad("tolerance", "rotation_rad, cross_angle_rad and displacement_m must be positive".into());
        }
        let dipole_distance_m = b.dipole_position_m.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(b.coil_radius_m >= 0.0 && b.coil_radius_m < 0.5 * dipole_distance_m) {
            return bad(
                "bench.coil_radius_m",
                format!(
                    "{} m: must be at least 0 (a point dipole) and well below the coil's distance ({dipole_distance_m:.3} m)",
                    b.coil_radius_m
                ),
            );
        }
        if ![b.moment_sigma_rel, b.azimuth_sigma_deg, b.dipole_position_sigma_m, b.field_model_sigma_nt]
            .iter()
            .all(|v| *v > 0.0 && v.is_finite())
        {
            return bad(
                "bench",
                "moment_sigma_rel, azimuth_sigma_deg, dipole_position_sigma_m and field_model_sigma_nt must be positive"
                    .into(),
            );
        }
        Ok(())
    }
}

/// Files a `base` chain may hold (a loop of bases is refused at this depth).
const MAX_BASES: usize = 8;

/// `text` (of the file `path`) as a table, over the table of its `base`
/// file if it names one (relative to `path`'s folder), and so on: a file
/// changes only what it names, table by table (instrument and scenario
/// files both).
pub fn with_base(path: &Path, text: &str) -> Result<toml::Table, SchemaError> {
    with_base_at(path, text, 0)
}

fn with_base_at(path: &Path, text: &str, depth: usize) -> Result<toml::Table, SchemaError> {
    let mut table: toml::Table =
        toml::from_str(text).map_err(|source| SchemaError::Toml { path: path.to_path_buf(), source })?;
    let Some(base) = table.remove("base") else { return Ok(table) };
    let bad = |message: String| SchemaError::Invalid { path: path.to_path_buf(), field: "base".into(), message };
    let toml::Value::String(base) = base else { return Err(bad("must be a file name".into())) };
    if depth >= MAX_BASES {
        return Err(bad(format!("more than {MAX_BASES} files deep: do the bases name each other?")));
    }
    let base_path = path.parent().unwrap_or(Path::new(".")).join(base);
    let base_text =
        std::fs::read_to_string(&base_path).map_err(|source| SchemaError::Io { path: base_path.clone(), source })?;
    let mut merged = with_base_at(&base_path, &base_text, depth + 1)?;
    merge(&mut merged, table);
    Ok(merged)
}

/// `over`'s keys replace `under`'s; tables merge key by key.
fn merge(under: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (under.get_mut(&key), value) {
            (Some(toml::Value::Table(u)), toml::Value::Table(o)) => merge(u, o),
            (_, value) => {
                under.insert(key, value);
            }
        }
    }
}

pub(crate) fn det3(k: &[[f64; 3]; 3]) -> f64 {
    k[0][0] * (k[1][1] * k[2][2] - k[1][2] * k[2][1]) - k[0][1] * (k[1][0] * k[2][2] - k[1][2] * k[2][0])
        + k[0][2] * (k[1][0] * k[2][1] - k[1][1] * k[2][0])
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) const EXAMPLE: &str = r#"
format = "magpipe-instrument"
version = 1
id = "test"
base_sensor = "s2"
[[sensor]]
id = "s1"
position_m = [0.25, 0.0, 0.0]
range_nt = 100000.0
passport = { offset_nt = [0.0, 0.0, 0.0], k = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] }
[[sensor]]
id = "s2"
position_m = [0.0, 0.25, 0.0]
range_nt = 100000.0
passport = { offset_nt = [0.0, 0.0, 0.0], k = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] }
[[sensor]]
id = "s3"
position_m = [-0.25, 0.0, 0.0]
range_nt = 100000.0
passport = { offset_nt = [0.0, 0.0, 0.0], k = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] }
[[sensor]]
id = "s4"
position_m = [0.0, -0.25, 0.0]
range_nt = 100000.0
passport = { offset_nt = [0.0, 0.0, 0.0], k = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] }
[scalar]
position_m = [0.0, 0.0, -0.3]
[noise]
fluxgate_nt = 1.0
scalar_nt = 0.1
[bench]
rotation_centre_m = [0.0, 0.0, 0.0]
dipole_position_m = [2.5, 0.0, 0.0]
dipole_declination_deg = 5.2
dipole_inclination_deg = 0.0
moment_am2 = 100.0
"#;

    #[test]
    fn example_parses_and_round_trips() {
        let p = Path::new("example.toml");
        let inst = Instrument::parse(p, EXAMPLE).expect("valid");
        assert_eq!(inst.base_index(), 1);
        let back = Instrument::parse(p, &inst.to_toml()).expect("round trip");
        assert_eq!(back, inst);
    }

    #[test]
    fn errors_name_the_field() {
        let p = Path::new("bad.toml");
        let e = Instrument::parse(p, &EXAMPLE.replace("base_sensor = \"s2\"", "base_sensor = \"s9\"")).unwrap_err();
        assert!(e.to_string().contains("base_sensor") && e.to_string().contains("s9"), "{e}");
        let e = Instrument::parse(p, &EXAMPLE.replace("scalar_nt = 0.1", "scalar_nt = -1.0")).unwrap_err();
        assert!(e.to_string().contains("noise"), "{e}");
        let e = Instrument::parse(p, &EXAMPLE.replace("id = \"s4\"", "id = \"s1\"")).unwrap_err();
        assert!(e.to_string().contains("twice"), "{e}");
        let e = Instrument::parse(p, &EXAMPLE.replace("fluxgate_nt", "fluxgate_ut")).unwrap_err();
        assert!(e.to_string().contains("bad.toml") && e.to_string().contains("fluxgate_ut"), "{e}");
    }

    #[test]
    fn a_file_on_a_base_changes_only_what_it_names() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("lab-a.toml"), EXAMPLE).unwrap();
        let text =
            "format = \"magpipe-instrument\"\nbase = \"lab-a.toml\"\n[bench]\ncoil_radius_m = 0.1\nmoment_am2 = 50.0\n";
        let b = dir.path().join("lab-b.toml");
        std::fs::write(&b, text).unwrap();
        let a = Instrument::parse(Path::new("lab-a.toml"), EXAMPLE).unwrap();
        let inst = Instrument::load(&b).expect("a file on a base");
        assert_eq!((inst.bench.coil_radius_m, inst.bench.moment_am2), (0.1, 50.0));
        let mut want = a.clone();
        (want.bench.coil_radius_m, want.bench.moment_am2) = (0.1, 50.0);
        assert_eq!(inst, want, "everything else from the base");
        // A missing base is named; bases naming each other are refused.
        std::fs::write(&b, text.replace("lab-a", "lab-x")).unwrap();
        let e = Instrument::load(&b).unwrap_err().to_string();
        assert!(e.contains("lab-x.toml"), "{e}");
        std::fs::write(&b, text.replace("lab-a", "lab-b")).unwrap();
        let e = Instrument::load(&b).unwrap_err().to_string();
        assert!(e.contains("base") && e.contains("deep"), "{e}");
        // A coil as large as its distance is refused.
        std::fs::write(&b, text.replace("0.1", "2.0")).unwrap();
        assert!(Instrument::load(&b).unwrap_err().to_string().contains("coil_radius_m"));
    }

    #[test]
    fn direction_is_unit_and_follows_ned() {
        let d = direction_ned(90.0, 0.0);
        assert!((d[1] - 1.0).abs() < 1e-12);
        let d = direction_ned(5.2, -2.7);
        assert!(((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() - 1.0).abs() < 1e-12);
        assert!(d[2] < 0.0, "negative inclination points up");
    }
}
