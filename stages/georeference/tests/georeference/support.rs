//! A twin survey corrected, georeferenced and located as the stages do it,
//! and how far a reported line lies from a true pipe.

use magpipe_correction::{Correction, Level};
use magpipe_georeference::line_sources::line_frames;
use magpipe_georeference::targets::{MergeConfig, WorldFitConfig, WorldLocator, target_frames};
use magpipe_georeference::{Georeferencer, Join, MainField, Mounting, NavTrack};
use magpipe_locate::LocateConfig;
use magpipe_physics::geodesy::LocalFrame;
use magpipe_physics::line_source::Segment;
use magpipe_schemas::{GeoLineFrame, GeoTargetFrame};
use magpipe_twin::navigation::NavigationSimulator;
use magpipe_twin::{LoadedScenario, Twin};
use nalgebra::Vector3;

/// The survey of `l` (its bench and sweep left out) corrected with the
/// twin's true calibration, joined with its navigation as it streams,
/// located and merged: the point targets and the line segments.
pub fn locate(mut l: LoadedScenario) -> (Twin, Vec<GeoTargetFrame>, Vec<GeoLineFrame>) {
    l.scenario.precal = None;
    l.scenario.bench = None;
    let twin = Twin::new(l).unwrap();
    let inst = &twin.loaded.instrument;
    let correction = Correction::new(&twin.truth_calibration(), inst, Level::Full).unwrap();
    let mut nav = NavigationSimulator::new(&twin).expect("the survey has navigation");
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
    let fit = WorldFitConfig::for_calibration(inst, &twin.truth_calibration());
    let mut locator = WorldLocator::new(LocateConfig::default(), fit);
    frames.iter().for_each(|f| locator.push(f));
    locator.finish();
    let cfg = MergeConfig::default();
    let found = locator.targets(&cfg);
    (twin, target_frames(&found.targets, &cfg), line_frames(&found.lines))
}

/// A reported segment against the true straight piece `truth`, at the
/// segment's middle: across (horizontal) and depth, m; azimuth, deg; the
/// strength — the current, or the size of the moment per length across
/// the line — relative; and each over its reported σ.
#[derive(Debug, Clone, Copy)]
pub struct LineErrors {
    pub across_m: f64,
    pub down_m: f64,
    pub azimuth_deg: f64,
    pub strength_rel: f64,
    pub over_sigma: [f64; 4],
}

pub fn line_errors(row: &GeoLineFrame, truth: &Segment) -> LineErrors {
    let mid = (Vector3::from(row.a_ned_m) + Vector3::from(row.b_ned_m)) / 2.0;
    let d = truth.b - truth.a;
    let mut u = d.normalize();
    let mut current = truth.current_a;
    let mut azimuth = u.y.atan2(u.x).to_degrees();
    if azimuth < 0.0 {
        // The same line the other way: the reported azimuths are 0–180°.
        azimuth += 180.0;
        u = -u;
        current = -current;
    }
    let across = Vector3::new(-u.y, u.x, 0.0).normalize();
    let foot = truth.a + u * u.dot(&(mid - truth.a));
    let across_m = (mid - foot).dot(&across);
    // Depth of the true line below the middle, along the vertical.
    let along_h = Vector3::new(u.x, u.y, 0.0);
    let t = (mid - truth.a).dot(&along_h) / along_h.norm_squared();
    let down_m = mid.z - (truth.a + u * t).z;
    let azimuth_deg = (row.azimuth_deg - azimuth + 90.0).rem_euclid(180.0) - 90.0;
    let (strength_rel, strength_sigma) = if current != 0.0 {
        ((row.current_a - current) / current, row.current_sigma_a / current.abs())
    } else {
        let perp = truth.moment_am - u * u.dot(&truth.moment_am);
        let (a, n) = (row.moment_across_am, row.moment_normal_am);
        let size = a.hypot(n);
        let sigma = ((a * row.moment_sigma_across_am).powi(2) + (n * row.moment_sigma_normal_am).powi(2)).sqrt() / size;
        ((size - perp.norm()) / perp.norm(), sigma / perp.norm())
    };
    LineErrors {
        across_m,
        down_m,
        azimuth_deg,
        strength_rel,
        over_sigma: [
            across_m / row.across_sigma_m,
            down_m / row.down_sigma_m,
            azimuth_deg / row.azimuth_sigma_deg,
            strength_rel / strength_sigma,
        ],
    }
}
