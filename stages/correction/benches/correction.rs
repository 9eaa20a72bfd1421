//! Correction throughput, in process, one core:
//! `cargo bench -p magpipe-correction --bench correction`.
//! 10⁶ survey frames of the twin (generated beforehand) corrected with the
//! true calibration — pre-calibration, pose, linear-field fit, tensor
//! invariants — against a plain copy of the same bytes, best of 5 passes
//! each, in one run.

use std::hint::black_box;
use std::path::Path;
use std::time::Instant;

use magpipe_correction::{Correction, Level};
use magpipe_schemas::{CorrectedFrame, RawFrame};
use magpipe_twin::{Scenario, Twin};

const FRAMES: usize = 1_000_000;

fn best_of(mut f: impl FnMut()) -> f64 {
    (0..5)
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
    let mut raw: Vec<RawFrame> = Vec::with_capacity(FRAMES);
    twin.generate(65536, |r, _| {
        raw.extend_from_slice(r);
        Ok::<_, ()>(())
    })
    .expect("generate");
    let c = Correction::new(&twin.truth_calibration(), &twin.loaded.instrument, Level::Full).expect("correction");
    let mut out: Vec<CorrectedFrame> = Vec::with_capacity(raw.len());
    let correct = best_of(|| {
        c.apply_all(black_box(&raw), &mut out);
        black_box(&out);
    });
    let mut copy: Vec<RawFrame> = Vec::with_capacity(raw.len());
    let memcpy = best_of(|| {
        copy.clear();
        copy.extend_from_slice(black_box(&raw));
        black_box(&copy);
    });
    let n = raw.len() as f64;
    println!(
        "{} frames: correction + tensor {:.1} M frames/s ({:.0} ns/frame); memcpy of the raw bytes {:.1} M frames/s; ratio {:.1}× slower than memcpy",
        raw.len(),
        n / correct / 1e6,
        correct / n * 1e9,
        n / memcpy / 1e6,
        correct / memcpy
    );
}
