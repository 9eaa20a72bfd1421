//! Chaos: pipelines at full speed whose stages and recorders are killed
//! with SIGKILL at random moments — one or two at once, again and again —
//! then every recorded stream is checked frame by frame. A run must end
//! with 0 and hold every frame exactly once, or end non-zero with a
//! manifest naming what was lost; never 0 with a gap.
//!
//! `cargo test --test integration chaos` runs at least 50 kills (CI). The
//! soak runs for `MAGPIPE_CHAOS_SOAK_S` seconds (default 600) and prints
//! kills per hour and frames checked:
//! `MAGPIPE_CHAOS_SOAK_S=3600 cargo test --release --test integration chaos_soak -- --ignored --nocapture`.

use std::path::Path;
use std::time::{Duration, Instant};

use crate::support::*;

/// A small deterministic generator (xorshift64*), seeded per run.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

#[derive(Debug, Clone, Copy)]
enum Case {
    /// test-signal → 3 pass-through stages; raw, p1, p3 recorded.
    Chain,
    /// test-signal → correct → locate; raw, corrected, targets recorded.
    Survey,
    /// the simulated bench session replayed → precal → base-locator → relative-pose.
    Bench,
}

#[derive(Debug, Default)]
struct Tally {
    runs: u64,
    kills: u64,
    frames_checked: u64,
}

fn instrument() -> std::path::PathBuf {
    repo("examples/scenarios/paper-instrument.toml")
}

const SURVEY_FRAMES: u64 = 1_000_000;
const CHAIN_FRAMES: u64 = 2_000_000;

fn survey_pipeline() -> String {
    let restart = "restart = { on_failure = { max_restarts = 1000 } }";
    format!(
        "[pipeline]\nname = \"survey\"\nrecord = [\"raw\", \"corrected\", \"targets\"]\n\n[[stage]]\nname = \"source\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = {{ frames = {SURVEY_FRAMES} }}\n{restart}\n\n[[stage]]\nname = \"correct\"\nkind = \"correct\"\ninputs = [\"raw\"]\noutputs = [\"corrected\"]\nparams = {{ level = \"passport\", instrument = \"{}\" }}\n{restart}\n\n[[stage]]\nname = \"locate\"\nkind = \"locate\"\ninputs = [\"corrected\"]\noutputs = [\"targets\"]\nparams = {{ threshold_nt_per_m = 200 }}\n{restart}\n",
        instrument().display()
    )
}

/// The calibration chain on the session replayed at 150×, every stream
/// recorded, every stage restarted as often as it is killed.
fn bench_pipeline(session: &Path) -> String {
    let restart = "restart = { on_failure = { max_restarts = 1000 } }";
    calibration_chain(session, Some(150.0), &CHAIN_STREAMS, "", None)
        .replace("\nparams = { instrument", &format!("\n{restart}\nparams = {{ instrument"))
}

/// What a correct survey must record, computed here.
struct SurveyTruth {
    correction: magpipe_correction::Correction,
    targets: Vec<magpipe_schemas::TargetFrame>,
}

impl SurveyTruth {
    fn new() -> Self {
        let inst = magpipe_schemas::instrument::Instrument::load(&instrument()).unwrap();
        let correction = magpipe_correction::Correction::passport(&inst).unwrap();
        let cfg = magpipe_locate::LocateConfig { threshold_nt_per_m: 200.0, ..Default::default() };
        let mut locator = magpipe_locate::Locator::new(cfg);
        let mut targets = Vec::new();
        for start in (0..SURVEY_FRAMES).step_by(4096) {
            let raw: Vec<_> =
                (start..(start + 4096).min(SURVEY_FRAMES)).map(magpipe_pipeline::kinds::test_signal::frame).collect();
            let mut out = vec![magpipe_schemas::CorrectedFrame::default(); raw.len()];
            correction.apply_slice(&raw, &mut out);
            targets.extend(out.iter().flat_map(|f| locator.push(f)));
        }
        targets.extend(locator.finish());
        assert!(targets.len() >= 3, "the test signal must give the locator passes to find: {}", targets.len());
        Self { correction, targets }
    }

    fn corrected(&self, seq: u64) -> magpipe_schemas::CorrectedFrame {
        let mut out = [magpipe_schemas::CorrectedFrame::default()];
        self.correction.apply_slice(&[magpipe_pipeline::kinds::test_signal::frame(seq)], &mut out);
        out[0]
    }
}

struct World {
    tmp: tempfile::TempDir,
    survey: SurveyTruth,
    session: std::path::PathBuf,
    session_raw: Vec<magpipe_schemas::RawFrame>,
    reference_calibration: toml::Table,
}

impl World {
    fn new() -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let session = simulate_session(tmp.path());
        let reference_calibration = library_calibration(&session, &instrument());
        let session_raw = magpipe_schemas::io::parquet::read_parquet(&session.join("raw.parquet")).unwrap().0;
        Self { survey: SurveyTruth::new(), session, session_raw, reference_calibration, tmp }
    }
}

/// One run of `case` with kills; checks it and adds to `tally`.
fn chaos_run(world: &World, case: Case, rng: &mut Rng, tally: &mut Tally) {
    let k = tally.runs;
    let (text, victims): (String, &[(&str, &str)]) = match case {
        Case::Chain => (
            chain(CHAIN_FRAMES, 3, &["raw", "p1", "p3"], ""),
            &[
                ("--stage", "p1"),
                ("--stage", "p2"),
                ("--stage", "p3"),
                ("--record", "raw"),
                ("--record", "p1"),
                ("--record", "p3"),
            ],
        ),
        Case::Survey => (
            survey_pipeline(),
            &[
                ("--stage", "correct"),
                ("--stage", "locate"),
                ("--record", "corrected"),
                ("--record", "targets"),
                ("--record", "raw"),
            ],
        ),
        Case::Bench => (
            bench_pipeline(&world.session),
            &[
                ("--stage", "precal"),
                ("--stage", "base-locator"),
                ("--stage", "relative-pose"),
                ("--record", "precalibrated"),
                ("--record", "stops"),
                ("--record", "pose"),
            ],
        ),
    };
    let p = pipeline(world.tmp.path(), &format!("chaos-{k}"), &text);
    let mut run = Run::start(&p, &world.tmp.path().join(format!("run-{k}")), &[]);
    let max_kills = 2 + rng.below(6);
    let mut kills = 0;
    let started = Instant::now();
    while kills < max_kills && run.child.try_wait().unwrap().is_none() {
        std::thread::sleep(Duration::from_millis(80 + rng.below(420)));
        let n = if victims.len() > 1 && rng.below(3) == 0 { 2 } else { 1 };
        for _ in 0..n {
            let (flag, name) = victims[rng.below(victims.len() as u64) as usize];
            if let Some(pid) = run.pid(flag, name) {
                kill9(pid);
                kills += 1;
            }
        }
        assert!(started.elapsed() < Duration::from_secs(300), "run {k} of {case:?} ran too long:\n{}", run.log());
    }
    let rc = run.wait(Duration::from_secs(300));
    tally.runs += 1;
    tally.kills += kills;
    let m = run.manifest();
    if rc != Some(0) {
        // Every case here fits its replay buffers: a restart can always be served.
        panic!("{case:?} run {k} ended {rc:?} after {kills} kills: {}\n{}", m["problems"], run.log());
    }
    assert_eq!(m["status"], "complete", "{m}");
    let checked = match case {
        Case::Chain => {
            ["raw", "p1", "p3"].iter().map(|s| check_test_signal(&run.out.join(s), CHAIN_FRAMES).unwrap()).sum()
        }
        Case::Survey => {
            let mut n = check_test_signal(&run.out.join("raw"), SURVEY_FRAMES).unwrap();
            n += check_stream(&run.out.join("corrected"), SURVEY_FRAMES, |s| world.survey.corrected(s)).unwrap();
            let got: Vec<magpipe_schemas::TargetFrame> =
                magpipe_pipeline::recorder::existing_parts(&run.out.join("targets"))
                    .iter()
                    .flat_map(|p| magpipe_schemas::io::parquet::read_parquet(p).unwrap().0)
                    .collect();
            assert_eq!(got.len(), world.survey.targets.len(), "targets after {kills} kills: {}", run.log());
            if let Some((a, b)) = got.iter().zip(&world.survey.targets).find(|(a, b)| !same_bits(*a, *b)) {
                panic!("a target differs after {kills} kills:\n{a:?}\n{b:?}\n{}", run.log());
            }
            n + got.len() as u64
        }
        Case::Bench => {
            assert_eq!(
                calibration_values(&run.out.join("calibration.toml")),
                world.reference_calibration,
                "after {kills} kills"
            );
            let n = world.session_raw.len() as u64;
            check_stream(&run.out.join("raw"), n, |s| world.session_raw[s as usize]).unwrap()
        }
    };
    tally.frames_checked += checked;
}

fn chaos(min_kills: u64, min_time: Duration, seed: u64) -> Tally {
    let world = World::new();
    let mut rng = Rng(seed);
    let mut tally = Tally::default();
    let start = Instant::now();
    let cases = [Case::Chain, Case::Survey, Case::Bench];
    while tally.kills < min_kills || start.elapsed() < min_time {
        let case = cases[(tally.runs % 3) as usize];
        chaos_run(&world, case, &mut rng, &mut tally);
    }
    tally
}

#[test]
fn chaos_kills_at_full_speed_lose_and_duplicate_nothing() {
    let t = chaos(50, Duration::ZERO, 0x9e37_79b9_7f4a_7c15);
    eprintln!("chaos: {} runs, {} kills, {} frames and targets checked", t.runs, t.kills, t.frames_checked);
    assert!(t.kills >= 50);
}

#[test]
#[ignore = "soak: by hand, MAGPIPE_CHAOS_SOAK_S seconds"]
fn chaos_soak() {
    let secs: u64 = std::env::var("MAGPIPE_CHAOS_SOAK_S").ok().and_then(|s| s.parse().ok()).unwrap_or(600);
    let seed = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64 | 1;
    let start = Instant::now();
    let t = chaos(0, Duration::from_secs(secs), seed);
    let hours = start.elapsed().as_secs_f64() / 3600.0;
    eprintln!(
        "soak (seed {seed:#x}): {:.2} h, {} runs, {} kills ({:.0} kills/hour), {} frames checked",
        hours,
        t.runs,
        t.kills,
        t.kills as f64 / hours,
        t.frames_checked
    );
}
