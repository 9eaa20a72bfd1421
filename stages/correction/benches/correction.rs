//! Correction throughput, in process, one core:
//! `cargo bench -p magpipe-correction --bench correction`.
//! 10⁶ survey frames of the twin (generated beforehand) corrected with the
//! true calibration — pre-calibration, pose, linear-field fit, tensor
//! invariants — against a plain copy of the same bytes, best of 7 passes
//! each, in one run. Two ways: into one output of 10⁶ frames (every output
//! byte a cache miss), and in batches of 256 into a reused buffer, as the
//! `correct` stage writes into its recycled shared-memory samples; and the
//! portable build beside the AVX2 one the library picks where it can.

use std::hint::black_box;
use std::path::Path;
use std::time::Instant;

use magpipe_correction::{Correction, Level};
use magpipe_schemas::{CorrectedFrame, RawFrame};
use magpipe_twin::{Scenario, Twin};

const FRAMES: usize = 1_000_000;

fn best_of(mut f: impl FnMut()) -> f64 {
    (0..7)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let mut l =
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios/paper-bench.toml"))
            .expect("paper-bench loads");
    l.scenario.precal = None;
    l.scenario.bench = None;
    let s = l.scenario.survey.as_mut().expect("survey");
    s.lines = 50;
    s.line_length_m = FRAMES as f64 / 50.0 / l.scenario.rate_hz * s.speed_m_s;
    let twin = Twin::new(l).expect("twin");
    let (raw, _) = twin.generate_all();
    let c = Correction::new(&twin.truth_calibration(), &twin.loaded.instrument, Level::Full).expect("correction");
    let n = raw.len() as f64;
    let rate = |secs: f64| n / secs / 1e6;

    let mut out: Vec<CorrectedFrame> = Vec::with_capacity(raw.len());
    let mut copy: Vec<RawFrame> = Vec::with_capacity(raw.len());
    let whole = best_of(|| {
        c.apply_all(black_box(&raw), &mut out);
        black_box(&out);
    });
    let whole_copy = best_of(|| {
        copy.clear();
        copy.extend_from_slice(black_box(&raw));
        black_box(&copy);
    });

    const BATCH: usize = 256;
    let mut out = vec![CorrectedFrame::default(); BATCH];
    let mut copy = vec![RawFrame::default(); BATCH];
    let mut batched = |apply: &dyn Fn(&[RawFrame], &mut [CorrectedFrame])| {
        best_of(|| {
            for chunk in raw.chunks(BATCH) {
                apply(black_box(chunk), &mut out[..chunk.len()]);
                black_box(&out);
            }
        })
    };
    let dispatched = batched(&|i, o| c.apply_slice(i, o));
    let portable = batched(&|i, o| c.apply_slice_portable(i, o));
    let batched_copy = best_of(|| {
        for chunk in raw.chunks(BATCH) {
            copy[..chunk.len()].copy_from_slice(black_box(chunk));
            black_box(&copy);
        }
    });
    let avx2 =
        if cfg!(target_arch = "x86_64") && std::arch::is_x86_feature_detected!("avx2") { "AVX2" } else { "portable" };
    println!("{} frames, correction + tensor against a memcpy of the raw bytes:", raw.len());
    for (what, t, m) in [
        (format!("one 10⁶-frame output, {avx2}"), whole, whole_copy),
        (format!("batches of 256, {avx2}"), dispatched, batched_copy),
        ("batches of 256, portable".to_string(), portable, batched_copy),
    ] {
        println!(
            "  {what:<32} {:5.1} M frames/s ({:3.0} ns/frame); memcpy {:5.1} M frames/s; {:.1}× the memcpy time",
            rate(t),
            t / n * 1e9,
            rate(m),
            t / m
        );
    }
}
