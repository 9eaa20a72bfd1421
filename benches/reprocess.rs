//! Archive reprocessing against its bounds, in one run so the ratios
//! compare: `cargo bench --bench reprocess`.
//!
//! Eight recorded survey runs (the twin's grid survey, lines 384 m long:
//! 8 × 0.25·10⁶ raw frames in parts of 16 384, as the recorder writes
//! them) are corrected with the twin's calibration by
//! * `reprocess` on one core and on two (`--jobs`),
//! * the replay pipeline (`replay` → `correct` → recorder, one run after
//!   the other, each stage its own process),
//!
//! beside the Parquet read bound (the same parts only read and decoded, on
//! two cores) and the write bound (their corrected frames, made
//! beforehand, only encoded and written, on two cores). Frames per second,
//! median of 3 (the pipeline once).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::io::parquet::{read_parquet, write_parquet};
use magpipe_schemas::{CorrectedFrame, FileMeta, RawFrame};
use magpipe_twin::{Scenario, Twin};

const RUNS: u64 = 8;
const PART_ROWS: usize = 16_384;

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let tmp = tempfile::tempdir().expect("temp dir");
    let archive = tmp.path().join("season");
    let instrument = root.join("examples/scenarios/survey-grid-instrument.toml");
    let cal = tmp.path().join("truth.toml");
    let mut parts: Vec<PathBuf> = Vec::new();
    let mut frames = 0u64;
    for seed in 1..=RUNS {
        let mut l = Scenario::load(&root.join("examples/scenarios/survey-grid.toml")).expect("scenario");
        l.scenario.seed = seed;
        l.scenario.precal = None;
        l.scenario.bench = None;
        if let Some(s) = l.scenario.survey.as_mut() {
            s.line_length_m = 384.0;
            s.navigation = None;
        }
        let twin = Twin::new(l).expect("twin");
        if seed == 1 {
            twin.truth_calibration().save(&cal).expect("calibration");
        }
        let (raw, _) = twin.generate_all();
        let dir = archive.join(format!("run-{seed}")).join("raw");
        std::fs::create_dir_all(&dir).expect("run dir");
        let meta = FileMeta::new(twin.loaded.instrument.id.clone()).with("stream", "raw");
        for (i, chunk) in raw.chunks(PART_ROWS).enumerate() {
            let path = dir.join(format!("part-{i:05}.parquet"));
            write_parquet(&path, chunk, &meta).expect("part");
            parts.push(path);
        }
        frames += raw.len() as u64;
    }
    println!("{RUNS} runs, {frames} raw frames in {} parts of {PART_ROWS}", parts.len());
    let rate = |secs: f64| frames as f64 / secs;
    let median = |f: &dyn Fn(usize) -> f64| {
        let mut v: Vec<f64> = (0..3).map(f).collect();
        v.sort_by(f64::total_cmp);
        v[1]
    };
    let read = median(&|_| {
        let next = AtomicUsize::new(0);
        let t = Instant::now();
        std::thread::scope(|s| {
            for _ in 0..2 {
                s.spawn(|| {
                    while let Some(p) = parts.get(next.fetch_add(1, Ordering::Relaxed)) {
                        std::hint::black_box(read_parquet::<RawFrame>(p).expect("read"));
                    }
                });
            }
        });
        rate(t.elapsed().as_secs_f64())
    });
    let correction = magpipe_correction::Correction::new(
        &magpipe_schemas::calibration::Calibration::load(&cal).expect("calibration"),
        &Instrument::load(&instrument).expect("instrument"),
        magpipe_correction::Level::Full,
    )
    .expect("correction");
    let corrected: Vec<Vec<CorrectedFrame>> = parts
        .iter()
        .map(|p| {
            let mut out = Vec::new();
            correction.apply_all(&read_parquet::<RawFrame>(p).expect("read").0, &mut out);
            out
        })
        .collect();
    let written = tmp.path().join("written");
    std::fs::create_dir_all(&written).expect("dir");
    let write = median(&|r| {
        let next = AtomicUsize::new(0);
        let meta = FileMeta::new("bench".to_string()).with("stream", "corrected");
        let t = Instant::now();
        std::thread::scope(|s| {
            for _ in 0..2 {
                s.spawn(|| {
                    while let Some(i) = Some(next.fetch_add(1, Ordering::Relaxed)).filter(|&i| i < corrected.len()) {
                        let path = written.join(format!("{r}-{i}.parquet"));
                        write_parquet(&path, &corrected[i], &meta).expect("write");
                    }
                });
            }
        });
        rate(t.elapsed().as_secs_f64())
    });
    drop(corrected);
    let busy = std::cell::Cell::new(magpipe_reprocess::BusyS::default());
    let reprocess = |jobs: usize| {
        median(&|r| {
            let out = tmp.path().join(format!("out-{jobs}-{r}"));
            let s =
                magpipe_reprocess::reprocess(&archive, &cal, &instrument, &out, jobs, &|_, _| {}).expect("reprocess");
            assert_eq!(s.frames, frames);
            if jobs == 2 {
                busy.set(s.busy_s);
            }
            rate(s.seconds)
        })
    };
    let (one, two) = (reprocess(1), reprocess(2));
    let exe = env!("CARGO_BIN_EXE_magpipe");
    let t = Instant::now();
    for seed in 1..=RUNS {
        let run = archive.join(format!("run-{seed}"));
        let text = format!(
            "[pipeline]\nname = \"replay\"\nrecord = [\"corrected\"]\n\n[[stage]]\nname = \"replay\"\nkind = \"replay\"\noutputs = [\"raw\"]\nparams = {{ file = \"{}\" }}\n\n[[stage]]\nname = \"correct\"\nkind = \"correct\"\ninputs = [\"raw\"]\noutputs = [\"corrected\"]\nparams = {{ calibration = \"{}\", instrument = \"{}\" }}\n",
            run.join("raw").display(),
            cal.display(),
            instrument.display()
        );
        let p = tmp.path().join(format!("replay-{seed}.toml"));
        std::fs::write(&p, text).expect("pipeline");
        let out = Command::new(exe)
            .arg("run")
            .arg(&p)
            .arg("--out")
            .arg(tmp.path().join(format!("replayed-{seed}")))
            .output()
            .expect("magpipe run");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let pipeline = rate(t.elapsed().as_secs_f64());
    let m = |x: f64| x / 1e6;
    // Reading then writing each part, nothing else: what reprocessing
    // could reach at best.
    let io = 1.0 / (1.0 / read + 1.0 / write);
    println!("Parquet read bound, 2 cores:   {:>6.2} M frames/s", m(read));
    println!("Parquet write bound, 2 cores:  {:>6.2} M frames/s", m(write));
    println!("read + write bound, 2 cores:   {:>6.2} M frames/s", m(io));
    println!("reprocess, 1 core:             {:>6.2} M frames/s", m(one));
    println!("reprocess, 2 cores:            {:>6.2} M frames/s", m(two));
    println!("replay pipeline, run by run:   {:>6.2} M frames/s", m(pipeline));
    println!(
        "2 cores / 1 core {:.2}×; read bound / reprocess on 2 cores {:.2}×; read + write bound / reprocess {:.2}×; reprocess on 2 cores / pipeline {:.2}×",
        two / one,
        read / two,
        io / two,
        two / pipeline
    );
    let busy = busy.get();
    let per_part = |s: f64| s * 1e3 / parts.len() as f64;
    println!(
        "reprocess on 2 cores, per part (ms of one worker): hash {:.2}, read {:.2}, correct {:.2}, write {:.2}",
        per_part(busy.hash),
        per_part(busy.read),
        per_part(busy.correct),
        per_part(busy.write)
    );
}
