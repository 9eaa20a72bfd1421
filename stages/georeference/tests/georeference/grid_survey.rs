//! The twin's grid survey (examples/scenarios/survey-grid.toml) in the world
//! frame, against the scenario's truth: four dipoles under 13 lines flown
//! both ways with turns, sway and a noisy GNSS/INS, and a buried pipe
//! carrying a current, which is a line.

use std::path::Path;

use magpipe_schemas::{GeoLineFrame, GeoTargetFrame, target_quality};
use magpipe_twin::{Scenario, Twin};
use nalgebra::Vector3;

use crate::support::{line_errors, locate};

/// The grid survey of `seed`, located.
fn survey(seed: u64) -> (Twin, Vec<GeoTargetFrame>, Vec<GeoLineFrame>) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios/survey-grid.toml");
    let mut l = Scenario::load(&path).unwrap();
    l.scenario.seed = seed;
    locate(l)
}

/// Published in the README (tests/integration/docs.rs checks the text):
/// measured on seeds 1–3, the worst dipole's position error and the RMS
/// error over the mean reported σ.
const WORST_POSITION_ERROR_M: f64 = 0.078;
const RMS_ERROR_OVER_SIGMA: f64 = 1.01;

#[test]
fn every_dipole_is_one_target_where_it_is_and_the_pipe_one_line_within_its_sigma() {
    let (mut err2, mut sigma, mut n, mut worst) = (0.0, 0.0, 0.0, 0.0f64);
    let mut line_worst = 0.0f64;
    // Other seeds: SEEDS=4,5,6 cargo test … (measured over seeds 1–11: every
    // dipole once, every pipe target not a dipole, RMS error / mean σ
    // 0.88–1.29 per group of seeds).
    let seeds: Vec<u64> =
        std::env::var("SEEDS").map_or(vec![1, 2, 3], |v| v.split(',').map(|x| x.parse().expect("a seed")).collect());
    for seed in seeds {
        let (twin, targets, lines) = survey(seed);
        let dipoles: Vec<Vector3<f64>> = twin.targets.iter().map(|t| t.0).collect();
        let pipe = &twin.pipes[0].segments[0];
        let dir = (pipe.b - pipe.a).normalize();
        let to_pipe = |p: &Vector3<f64>| {
            let r = p - pipe.a;
            (r - dir * dir.dot(&r)).norm()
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
        // Every other target is no more certain than its distance from
        // every true source says.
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
        // The pipe: one segment, seen by every survey line, within 0.1 m
        // across and in depth, 2° in azimuth, 10 % in current, each within
        // 3σ; and no point target on it.
        assert_eq!(lines.len(), 1, "seed {seed}: {lines:?}");
        let (l, e) = (&lines[0], line_errors(&lines[0], pipe));
        eprintln!(
            "seed {seed} pipe: {} passes, across {:+.3} m, down {:+.3} m, azimuth {:+.3}°, current {:.4} A ({:+.2} %), errors/σ {:.2?}, χ²/dof {:.2}",
            l.passes,
            e.across_m,
            e.down_m,
            e.azimuth_deg,
            l.current_a,
            100.0 * e.strength_rel,
            e.over_sigma,
            l.chi2_per_dof
        );
        assert_eq!(l.passes, 13, "seed {seed}");
        assert!(l.moment_across_am.is_nan(), "seed {seed}: a current, no magnetisation: {l:?}");
        assert!(e.across_m.abs() < 0.1 && e.down_m.abs() < 0.1, "seed {seed}: {e:?}");
        assert!(e.azimuth_deg.abs() < 2.0 && e.strength_rel.abs() < 0.1, "seed {seed}: {e:?}");
        line_worst = e.over_sigma.iter().fold(line_worst, |w, v| w.max(v.abs()));
        assert!(e.over_sigma.iter().all(|v| v.abs() < 3.0), "seed {seed}: {e:?}");
        // Measured on seeds 1–3 (docs/method.md §9 quotes them): at most
        // 3 mm across, 14 mm in depth, 0.008°, 0.89 % in current.
        if std::env::var("SEEDS").is_err() {
            assert!(e.across_m.abs() < 0.004 && e.down_m.abs() < 0.017, "seed {seed}: {e:?}");
            assert!(e.azimuth_deg.abs() < 0.01 && e.strength_rel.abs() < 0.011, "seed {seed}: {e:?}");
        }
        assert!(
            targets.iter().all(|t| to_pipe(&Vector3::from(t.position_ned_m)) > 3.0),
            "seed {seed}: the pipe's passes are the line's, not targets"
        );
    }
    // The σ are not so wide that any error is within them: the largest of
    // the twelve is a σ and more (measured 1.9–2.9).
    eprintln!("pipe: largest |error|/σ {line_worst:.2}");
    assert!(line_worst > 1.0, "the line's σ are too wide: largest |error|/σ {line_worst}");
    let ratio = (err2 / n).sqrt() / (sigma / n);
    eprintln!("worst dipole position error {worst:.3} m; RMS position error over mean σ: {ratio:.2}");
    if std::env::var("SEEDS").is_err() {
        assert!(worst < 1.2 * WORST_POSITION_ERROR_M, "worst position error {worst} m");
        let (lo, hi) = (RMS_ERROR_OVER_SIGMA / 1.2, RMS_ERROR_OVER_SIGMA * 1.2);
        assert!((lo..hi).contains(&ratio), "RMS error / mean σ {ratio}");
    }
}
