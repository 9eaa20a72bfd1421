//! Navigation joined to the magnetic frames, and the tensor in the world
//! frame, against truth from outside: an analytic trajectory, and the
//! digital twin's harsh lab gradient flown in two opposite headings.

use std::path::Path;

use magpipe_correction::{Correction, Level};
use magpipe_georeference::geodesy::{Geodetic, LocalFrame};
use magpipe_georeference::{Mounting, NavError, NavTrack, georeference, tensor};
use magpipe_physics::rotation;
use magpipe_schemas::{NavFrame, Phase};
use magpipe_twin::{Scenario, Twin};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// An INS at 10 Hz: the twin's true position and attitude of the platform.
fn ins_from_truth(truth: &[magpipe_schemas::TruthFrame]) -> Vec<NavFrame> {
    truth
        .iter()
        .step_by(10)
        .enumerate()
        .map(|(i, t)| NavFrame {
            seq: i as u64,
            t_s: t.t_s,
            enu_m: [t.position_ned_m[1], t.position_ned_m[0], -t.position_ned_m[2]],
            attitude_deg: [t.attitude_deg[2], t.attitude_deg[1], t.attitude_deg[0]],
            ..Default::default()
        })
        .collect()
}

/// A turning, rolling, accelerating platform: position NED and attitude at `t_s`.
fn truth_at(t_s: f64) -> (Vector3<f64>, Rotation3<f64>) {
    let position = Vector3::new(2.0 * t_s, 0.5 * t_s * t_s, -0.1 * t_s);
    let r = rotation::from_heading_pitch_roll(0.3 * t_s, 0.1 * t_s.sin(), 0.05 * (2.0 * t_s).cos());
    (position, r)
}

#[test]
fn navigation_at_its_own_rate_is_joined_by_time_and_other_clocks_are_refused() {
    let origin = Geodetic::from_deg(55.75, 37.62, 150.0);
    let frame = LocalFrame::new(origin);
    // 10 Hz navigation with WGS84 positions and Euler angles.
    let nav: Vec<NavFrame> = (0..=200)
        .map(|i| {
            let t_s = 0.1 * i as f64;
            let (p, r) = truth_at(t_s);
            let g = frame.geodetic_of(&p);
            let (h, pitch, roll) = rotation::heading_pitch_roll(&r);
            NavFrame {
                seq: i,
                t_s,
                geodetic: [g.lat_rad.to_degrees(), g.lon_rad.to_degrees(), g.height_m],
                attitude_deg: [roll.to_degrees(), pitch.to_degrees(), h.to_degrees()],
                ..Default::default()
            }
        })
        .collect();
    let track = NavTrack::new(&nav, Some(origin)).unwrap();
    // 100 Hz magnetic frames on a clock offset from the navigation's grid.
    let (mut worst_m, mut worst_rad) = (0.0f64, 0.0f64);
    for i in 0..2000 {
        let t_s = 0.003 + 0.01 * i as f64;
        let s = track.at(t_s).unwrap();
        let (p, r) = truth_at(t_s);
        worst_m = worst_m.max((s.position_ned_m - p).norm());
        worst_rad = worst_rad.max(s.attitude.angle_to(&UnitQuaternion::from_rotation_matrix(&r)));
    }
    // Linear between samples 0.1 s apart: east = t²/2 leaves h²/8 = 1.25 mm
    // at most (measured 1.246 mm); slerp keeps the rate between samples
    // constant, so the turn's changing pitch and roll rates leave about
    // ω̇h²/8: measured 0.29 mrad.
    eprintln!("join: worst position error {:.3} mm, attitude {:.3} mrad", worst_m * 1e3, worst_rad * 1e3);
    assert!(worst_m < 1.3e-3 && worst_m > 1.0e-3, "position {worst_m} m");
    assert!(worst_rad < 0.35e-3 && worst_rad > 0.1e-3, "attitude {worst_rad} rad");
    // A sample exactly on the grid is the sample.
    let (p, _) = truth_at(1.0);
    assert!((track.at(1.0).unwrap().position_ned_m - p).norm() < 1e-6);
    // Magnetic frames timed on another clock: refused, both ranges named.
    let e = track.check_overlap(100.0, 119.99).unwrap_err();
    assert_eq!(e, NavError::NoOverlap { mag_start_s: 100.0, mag_end_s: 119.99, nav_start_s: 0.0, nav_end_s: 20.0 });
    let text = e.to_string();
    assert!(text.contains("100.000–119.990 s") && text.contains("0.000–20.000 s"), "{text}");
    assert!(track.check_overlap(15.0, 40.0).is_ok(), "a partial overlap joins what overlaps");
    assert!(matches!(track.at(20.5), Err(NavError::Outside { .. })));
    // Rows out of order, or without an attitude, are named.
    let mut bad = nav.clone();
    bad.swap(10, 11);
    let e = NavTrack::new(&bad, None).unwrap_err().to_string();
    assert!(e.contains("row 11 (seq 10)") && e.contains("time order"), "{e}");
    let mut bad = nav.clone();
    bad[7].geodetic = [f64::NAN; 3];
    bad[7].enu_m = [1.0, 2.0, 3.0];
    let e = NavTrack::new(&bad, None).unwrap_err().to_string();
    assert!(e.contains("row 7") && e.contains("one form throughout"), "{e}");
    let mut bad = nav.clone();
    bad[5].attitude_deg[2] = f64::NAN;
    let e = NavTrack::new(&bad, None).unwrap_err().to_string();
    assert!(e.contains("row 5") && e.contains("no attitude"), "{e}");
}

/// The harsh lab's survey without targets: a uniform field with a 2 nT/m
/// gradient, five lines in alternating headings, 0.05° of attitude noise.
#[test]
fn the_tensor_in_north_east_down_is_the_same_in_either_heading_and_is_the_lab_gradient() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios/paper-bench-harsh.toml");
    let mut l = Scenario::load(&path).unwrap();
    l.scenario.precal = None;
    l.scenario.bench = None;
    l.scenario.faults = Default::default();
    l.scenario.survey.as_mut().unwrap().targets.clear();
    let g_true = Matrix3::from_row_slice(&l.scenario.earth.gradient_nt_per_m.unwrap().concat());
    let twin = Twin::new(l).unwrap();
    let inst = &twin.loaded.instrument;
    let (raw, truth) = twin.generate_all();
    assert!(raw.iter().all(|f| f.phase() == Some(Phase::Survey)));
    let correction = Correction::new(&twin.truth_calibration(), inst, Level::Full).unwrap();
    let nav = ins_from_truth(&truth);
    let track = NavTrack::new(&nav, None).unwrap();
    track.check_overlap(raw[0].t_s, raw[raw.len() - 1].t_s).unwrap();
    // `correct` writes the base sensor's calibrated axes: their rotation
    // into the platform's is the boresight (here from the twin's truth).
    let base = inst.base_index();
    let mounting = Mounting::new(twin.sensors[base].r_platform_cal, Vector3::zeros());
    // Mean tensor per line, in NED and as `correct` gives it (platform).
    let mut lines: Vec<(f64, Matrix3<f64>, Matrix3<f64>, usize)> = Vec::new();
    for (f, t) in raw.iter().zip(&truth) {
        let Ok(s) = track.at(f.t_s) else { continue };
        let c = correction.apply(f);
        let g = georeference(&c, &s, &mounting);
        let heading = t.attitude_deg[0];
        match lines.last_mut() {
            Some(l) if ((l.0 - heading + 540.0) % 360.0 - 180.0).abs() < 5.0 => {
                l.1 += tensor(&g.gradient_ned_nt_per_m);
                l.2 += tensor(&c.gradient_nt_per_m);
                l.3 += 1;
            }
            _ => lines.push((heading, tensor(&g.gradient_ned_nt_per_m), tensor(&c.gradient_nt_per_m), 1)),
        }
    }
    assert_eq!(lines.len(), 5, "five lines");
    let mean = |m: &Matrix3<f64>, n: usize| m / n as f64;
    // Per-frame tensor noise from 1 nT on 0.5 m baselines, over ~2000 frames
    // a line: ~0.05 nT/m per component.
    let rms = |m: Matrix3<f64>| (m.norm_squared() / 9.0).sqrt();
    for l in &lines {
        let e = rms(mean(&l.1, l.3) - g_true);
        eprintln!("heading {:6.1}°: NED tensor − lab gradient, RMS {e:.3} nT/m over {} frames", l.0, l.3);
        // Measured 0.033–0.104: noise, its signs change from line to line.
        assert!(e < 0.13, "heading {}: {}", l.0, mean(&l.1, l.3));
    }
    // The lines flown north against those flown south: they agree in NED;
    // in platform axes they differ by the gradient's horizontal-vertical
    // terms turned over (∂B_y/∂z = 0.3 nT/m changes sign).
    let pooled = |north: bool, k: usize| {
        let of: Vec<_> = lines.iter().filter(|l| (l.0.abs() < 90.0) == north).collect();
        let sum = of.iter().fold(Matrix3::zeros(), |a, l| a + if k == 1 { l.1 } else { l.2 });
        sum / of.iter().map(|l| l.3).sum::<usize>() as f64
    };
    let ned = rms(pooled(true, 1) - pooled(false, 1));
    let platform = rms(pooled(true, 2) - pooled(false, 2));
    eprintln!("north − south lines: NED {ned:.3} nT/m, platform {platform:.3} nT/m");
    // Measured: NED 0.026 (the noise of 6000 against 4000 frames), platform 0.285.
    assert!(ned < 0.06 && platform > 0.23, "NED {ned}, platform {platform}");
}

/// A navigation file as a receiver exports it: only the columns it has.
#[test]
fn a_navigation_file_with_only_its_own_columns_reads_and_joins() {
    use magpipe_schemas::io::{Absent, read_frames_with};
    let dir = std::env::temp_dir().join(format!("magpipe-nav-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("nav.csv");
    std::fs::write(
        &path,
        "t_s,lat_deg,lon_deg,height_m,roll_deg,pitch_deg,heading_deg\n\
         0.0,55.75,37.62,150.0,0.0,0.0,0.0\n\
         1.0,55.750009,37.62,150.0,0.0,0.0,90.0\n",
    )
    .unwrap();
    let (rows, defaulted) = read_frames_with::<NavFrame>(&path, Absent::Default).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(rows.len(), 2);
    assert!(!defaulted.is_empty(), "the absent columns are listed");
    let track = NavTrack::new(&rows, None).unwrap();
    let s = track.at(0.5).unwrap();
    // 0.000009° of latitude is 1.00 m north; halfway 0.50 m, heading 45°.
    assert!((s.position_ned_m - Vector3::new(0.5, 0.0, 0.0)).norm() < 0.01, "{}", s.position_ned_m);
    let (h, _, _) = rotation::heading_pitch_roll(&s.attitude.to_rotation_matrix());
    assert!((h.to_degrees() - 45.0).abs() < 1e-9);
}

/// The default survey: one 5 A·m² dipole under five lines flown in
/// alternating headings; the locator finds it once per line, in the array's
/// axes at each pass. In the world frame the five are one target.
#[test]
fn the_passes_over_one_dipole_merge_into_one_target_at_its_true_position() {
    use magpipe_georeference::targets::{MergeConfig, merge, to_world};
    use magpipe_locate::{LocateConfig, Locator};
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios/paper-bench.toml");
    let mut l = Scenario::load(&path).unwrap();
    l.scenario.precal = None;
    l.scenario.bench = None;
    let truth_target = Vector3::from(l.scenario.survey.as_ref().unwrap().targets[0].position_ned_m);
    let twin = Twin::new(l).unwrap();
    let inst = &twin.loaded.instrument;
    let (raw, truth) = twin.generate_all();
    let correction = Correction::new(&twin.truth_calibration(), inst, Level::Full).unwrap();
    let nav = ins_from_truth(&truth);
    let track = NavTrack::new(&nav, None).unwrap();
    let mounting = Mounting::new(twin.sensors[inst.base_index()].r_platform_cal, Vector3::zeros());
    let mut locator = Locator::new(LocateConfig::default());
    let mut found = Vec::new();
    for f in &raw {
        found.extend(locator.push(&correction.apply(f)));
    }
    found.extend(locator.finish());
    let solutions: Vec<_> = found.iter().filter_map(|t| Some(to_world(t, &track.at(t.t_s).ok()?, &mounting))).collect();
    for s in &solutions {
        let e = s.position_ned_m - truth_target;
        let sd = s.position_cov_m2.diagonal().map(f64::sqrt);
        eprintln!(
            "pass at {:.1} s: error ({:+.2}, {:+.2}, {:+.2}) m, σ ({:.2}, {:.2}, {:.2})",
            s.t_s, e.x, e.y, e.z, sd.x, sd.y, sd.z
        );
    }
    let merged = merge(&solutions, &MergeConfig::default());
    for m in &merged {
        let e = m.position_ned_m - truth_target;
        let sd = m.position_cov_m2.diagonal().map(f64::sqrt);
        eprintln!(
            "merged {:?}: error ({:+.3}, {:+.3}, {:+.3}) m, σ ({:.3}, {:.3}, {:.3}), χ²/dof {:.1}",
            m.passes, e.x, e.y, e.z, sd.x, sd.y, sd.z, m.chi2_per_dof
        );
    }
    assert_eq!(merged.len(), 1, "one source, one target");
    let m = &merged[0];
    assert_eq!(m.passes.len(), found.len(), "every pass belongs to it");
    assert_eq!(found.len(), 5);
    // Measured: error (−0.11, −0.06, −0.11) m against σ (0.09, 0.10, 0.06)
    // (the combination's, widened by χ²/dof 4.9: the locator's σ of a single
    // pass are optimistic), RMS error 1.2× the mean σ.
    let e = m.position_ned_m - truth_target;
    let sd = m.position_cov_m2.diagonal().map(f64::sqrt);
    let ratio = (e.norm_squared() / 3.0).sqrt() / (sd.sum() / 3.0);
    assert!((0.6..1.5).contains(&ratio), "RMS error over mean σ {ratio}");
    assert!((0..3).all(|i| e[i].abs() < 2.5 * sd[i]), "error {e} against σ {sd}");
    assert!((3.0..7.0).contains(&m.chi2_per_dof), "χ²/dof {}", m.chi2_per_dof);
    // 0.167 m from the truth; the best single pass was 0.149, the worst 1.9.
    assert!(e.norm() < 0.2, "{e}");
}
