//! The twin's grid survey (examples/scenarios/survey-grid.toml) in the world
//! frame, against the scenario's truth: four dipoles under 13 lines flown
//! both ways with turns, sway and a noisy GNSS/INS, and a buried line
//! current that is not a dipole.

use std::path::Path;

use magpipe_correction::{Correction, Level};
use magpipe_georeference::targets::{MergeConfig, WorldFitConfig, WorldLocator, target_frames};
use magpipe_georeference::{Georeferencer, Join, MainField, Mounting, NavTrack};
use magpipe_locate::LocateConfig;
use magpipe_physics::geodesy::LocalFrame;
use magpipe_schemas::{GeoTargetFrame, target_quality};
use magpipe_twin::navigation::NavigationSimulator;
use magpipe_twin::{Scenario, Twin};
use nalgebra::Vector3;

/// The survey of `seed` corrected with the twin's true calibration, joined
/// with its navigation as it streams, located and merged.
fn survey(seed: u64) -> (Twin, Vec<GeoTargetFrame>) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios/survey-grid.toml");
    let mut l = Scenario::load(&path).unwrap();
    l.scenario.precal = None;
    l.scenario.bench = None;
    l.scenario.seed = seed;
    let twin = Twin::new(l).unwrap();
    let inst = &twin.loaded.instrument;
    let correction = Correction::new(&twin.truth_calibration(), inst, Level::Full).unwrap();
    let mut nav = NavigationSimulator::new(&twin).expect("the grid has navigation");
    let origin = nav.origin();
    let main_field = MainField::new(&LocalFrame::new(origin), "2026-06-01").unwrap();
    let geo = Georeferencer { mounting: Mounting::from_spec(&inst.navigation), main_field: Some(main_field) };
    let mut join = Join::new(geo, NavTrack::empty(Some(origin)));
    let mut frames = Vec::new();
    let done: Result<(), std::convert::Infallible> = twin.generate(4096, |raw, truth| {
        let rows = nav.rows(truth);
        join.push_frames(&raw.iter().map(|f| correction.apply(f)).collect::<Vec<_>>(), &mut frames);
        join.push_nav(&rows, &mut frames).unwrap();
        Ok(())
    });
    let Ok(()) = done;
    let counts = join.finish(&mut frames).unwrap();
    assert_eq!(frames.len() as u64, twin.frame_count());
    // The navigation starts with the survey and ends within its last sample.
    assert!(counts.before == 0 && counts.after < 2 && counts.joined + counts.after == twin.frame_count());
    let mut locator = WorldLocator::new(LocateConfig::default(), WorldFitConfig::for_instrument(inst));
    frames.iter().for_each(|f| locator.push(f));
    locator.finish();
    let cfg = MergeConfig::default();
    (twin, target_frames(&locator.targets(&cfg).0, &cfg))
}

/// Published in the README (tests/integration/docs.rs checks the text):
/// measured on seeds 1–3, the worst dipole's position error and the RMS
/// error over the mean reported σ.
const WORST_POSITION_ERROR_M: f64 = 0.16;
const RMS_ERROR_OVER_SIGMA: f64 = 1.27;

#[test]
fn every_dipole_is_one_target_where_it_is_and_the_line_current_is_said_not_to_be_a_dipole() {
    let (mut err2, mut sigma, mut n, mut worst) = (0.0, 0.0, 0.0, 0.0f64);
    // Other seeds: SEEDS=4,5,6 cargo test … (measured over seeds 1–11: every
    // dipole once, every pipe target not a dipole, RMS error / mean σ
    // 0.88–1.29 per group of seeds).
    let seeds: Vec<u64> =
        std::env::var("SEEDS").map_or(vec![1, 2, 3], |v| v.split(',').map(|x| x.parse().expect("a seed")).collect());
    for seed in seeds {
        let (twin, targets) = survey(seed);
        let dipoles: Vec<Vector3<f64>> = twin.targets.iter().map(|t| t.0).collect();
        let pipe = &twin.line_currents[0];
        let to_pipe = |p: &Vector3<f64>| {
            let r = p - pipe.point_ned_m;
            (r - pipe.direction * pipe.direction.dot(&r)).norm()
        };
        for t in &targets {
            let p = Vector3::from(t.position_ned_m);
            let nearest = dipoles.iter().map(|x| (x - p).norm()).fold(f64::INFINITY, f64::min);
            eprintln!(
                "seed {seed} target {}: ({:+6.2}, {:+6.2}, {:+5.2}) σ ({:.2}, {:.2}, {:.2}) passes {} χ²/dof {:6.1} misfit {:.3} λ₂/λ {:.2} quality {} — {:.2} m from the nearest dipole, {:.2} m from the pipe",
                t.seq,
                p.x,
                p.y,
                p.z,
                t.position_sigma_m[0],
                t.position_sigma_m[1],
                t.position_sigma_m[2],
                t.passes,
                t.chi2_per_dof,
                t.misfit_rel,
                t.middle_eigenvalue_ratio,
                t.quality,
                nearest,
                to_pipe(&p)
            );
        }
        let point = |t: &&GeoTargetFrame| t.quality & target_quality::NOT_A_DIPOLE == 0;
        // Every dipole once, as a point target, and no other point target:
        // each point is within 0.5 m of a dipole, and of a different one.
        let points: Vec<&GeoTargetFrame> = targets.iter().filter(point).collect();
        assert_eq!(points.len(), dipoles.len(), "seed {seed}: point targets");
        for d in &dipoles {
            let found: Vec<_> = points.iter().filter(|t| (Vector3::from(t.position_ned_m) - d).norm() < 0.5).collect();
            assert_eq!(found.len(), 1, "seed {seed}: dipole at {d} found {} times", found.len());
            let t = found[0];
            assert!(t.passes >= 2, "seed {seed}: {d} is seen from two lines at least, merged");
            let e = Vector3::from(t.position_ned_m) - d;
            worst = worst.max(e.norm());
            err2 += e.norm_squared();
            sigma += t.position_sigma_m.iter().sum::<f64>();
            n += 3.0;
        }
        // Every other target is either on the pipe or no more certain than
        // its distance from every true source says.
        for t in targets.iter().filter(|t| !dipoles.iter().any(|d| (Vector3::from(t.position_ned_m) - d).norm() < 0.5))
        {
            let p = Vector3::from(t.position_ned_m);
            let nearest = dipoles.iter().map(|d| (d - p).norm()).fold(to_pipe(&p), f64::min);
            let sigma = t.position_sigma_m.iter().fold(0.0f64, |a, b| a.max(*b));
            assert!(
                sigma >= nearest,
                "seed {seed}: target {} is {nearest:.2} m from any source with σ {sigma:.2}",
                t.seq
            );
        }
        // The pipe: seen by every line, never a point target.
        let on_pipe: Vec<_> = targets.iter().filter(|t| to_pipe(&Vector3::from(t.position_ned_m)) < 3.0).collect();
        assert!(on_pipe.len() >= 2, "seed {seed}: the line current is reported");
        assert!(on_pipe.iter().all(|t| t.quality & target_quality::NOT_A_DIPOLE != 0), "seed {seed}");
        assert!(
            on_pipe.iter().all(|t| t.middle_eigenvalue_ratio < 0.1),
            "seed {seed}: a line's tensor is flat along it"
        );
    }
    let ratio = (err2 / n).sqrt() / (sigma / n);
    eprintln!("worst dipole position error {worst:.3} m; RMS position error over mean σ: {ratio:.2}");
    if std::env::var("SEEDS").is_err() {
        assert!(worst < 1.2 * WORST_POSITION_ERROR_M, "worst position error {worst} m");
        let (lo, hi) = (RMS_ERROR_OVER_SIGMA / 1.2, RMS_ERROR_OVER_SIGMA * 1.2);
        assert!((lo..hi).contains(&ratio), "RMS error / mean σ {ratio}");
    }
}
