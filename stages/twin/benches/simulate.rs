//! Simulation rate of the twin for 10⁶ frames, release build:
//! `cargo bench -p magpipe-twin --bench simulate`.
//!
//! Reports frames/s for frame generation alone and with both Parquet
//! streams written, for each phase (pre-calibration sweep, bench with a point
//! dipole, bench with a 64-segment coil, survey over two targets), all in one
//! run so the ratios are comparable on a noisy machine.

use std::path::Path;
use std::time::Instant;

use magpipe_schemas::{RawFrame, TruthFrame};
use magpipe_twin::scenario::{CoilSpec, TargetSpec};
use magpipe_twin::session::{WriteOptions, write_session};
use magpipe_twin::{LoadedScenario, Scenario, Twin};

const FRAMES: u64 = 1_000_000;

fn base() -> LoadedScenario {
    Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios/paper-bench.toml"))
        .expect("paper-bench loads")
}

fn only_precal() -> LoadedScenario {
    let mut l = base();
    l.scenario.bench = None;
    l.scenario.survey = None;
    let p = l.scenario.precal.as_mut().expect("precal");
    p.attitudes = Some(1000);
    p.dwell_s = FRAMES as f64 / 1000.0 / l.scenario.rate_hz;
    l
}

fn only_bench(coil: bool) -> LoadedScenario {
    let mut l = base();
    l.scenario.precal = None;
    l.scenario.survey = None;
    let b = l.scenario.bench.as_mut().expect("bench");
    b.dwell_s = FRAMES as f64 / 13.0 / l.scenario.rate_hz;
    b.coil = coil.then_some(CoilSpec { radius_m: 0.1, segments: 64 });
    l
}

fn only_survey() -> LoadedScenario {
    let mut l = base();
    l.scenario.precal = None;
    l.scenario.bench = None;
    let s = l.scenario.survey.as_mut().expect("survey");
    s.line_length_m = FRAMES as f64 / s.lines as f64 / l.scenario.rate_hz * s.speed_m_s;
    s.targets.push(TargetSpec {
        position_ned_m: [12.0, 3.0, 2.0],
        moment_am2: 20.0,
        declination_deg: 0.0,
        inclination_deg: 70.0,
    });
    l
}

fn main() {
    println!("{:<24} {:>10} {:>16} {:>22}", "phase", "frames", "generate f/s", "generate+parquet f/s");
    for (name, loaded) in [
        ("precal sweep", only_precal()),
        ("bench, point dipole", only_bench(false)),
        ("bench, 64-segment coil", only_bench(true)),
        ("survey, 2 targets", only_survey()),
    ] {
        let twin = Twin::new(loaded).expect("scenario is valid");
        let n = twin.frame_count();
        let t0 = Instant::now();
        let mut check = 0.0;
        twin.generate(8192, |raw: &[RawFrame], _: &[TruthFrame]| -> Result<(), ()> {
            check += raw[raw.len() - 1].b_nt[0][0];
            Ok(())
        })
        .expect("generation cannot fail in memory");
        let gen_rate = n as f64 / t0.elapsed().as_secs_f64();
        let dir = tempfile::tempdir().expect("temp dir");
        let t1 = Instant::now();
        write_session(&twin, dir.path(), WriteOptions::default(), |_| {}).expect("session writes");
        let io_rate = n as f64 / t1.elapsed().as_secs_f64();
        println!("{name:<24} {n:>10} {gen_rate:>16.0} {io_rate:>22.0}");
        std::hint::black_box(check);
    }
}
