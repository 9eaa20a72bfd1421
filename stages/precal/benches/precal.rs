//! Pre-calibration speed: `cargo bench -p magpipe-precal --bench precal`.
//! 10⁶ pre-calibration frames of the twin (generated beforehand, not
//! timed) pushed through the streaming pre-calibration of all four sensors,
//! with and without the spike gate, then solved. Reports seconds per sensor
//! per 10⁶ frames. Twice: the twin's fluxgates (1 nT of noise, stated
//! honestly), and MEMS-like data (300 nT of white noise added), stated
//! honestly and stated as 1 nT.

use std::path::Path;
use std::time::Instant;

use magpipe_precal::{PrecalConfig, Precalibrator, Reference};
use magpipe_schemas::RawFrame;
use magpipe_twin::{Scenario, Twin};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

const FRAMES: usize = 1_000_000;

fn main() {
    let mut l =
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios/paper-bench.toml"))
            .expect("paper-bench loads");
    l.scenario.bench = None;
    l.scenario.survey = None;
    let p = l.scenario.precal.as_mut().expect("precal");
    p.attitudes = Some(1000);
    p.dwell_s = FRAMES as f64 / 1000.0 / l.scenario.rate_hz;
    let twin = Twin::new(l).expect("twin");
    let mut frames: Vec<RawFrame> = Vec::with_capacity(FRAMES);
    twin.generate(65536, |raw, _| {
        frames.extend_from_slice(raw);
        Ok::<_, ()>(())
    })
    .expect("generate");
    let ids: Vec<String> = twin.loaded.instrument.sensors.iter().map(|s| s.id.clone()).collect();
    let clean = frames.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let noise = Normal::new(0.0, 300.0).expect("a normal distribution");
    for f in &mut frames {
        for v in f.b_nt.iter_mut().flatten() {
            *v += noise.sample(&mut rng);
        }
    }
    for (data, frames, stated_nt) in [("clean", &clean, 1.005), ("noisy", &frames, 300.0), ("noisy", &frames, 1.005)] {
        for gated in [true, false] {
            let mut cfg = PrecalConfig::new(Reference::Scalar, stated_nt);
            if !gated {
                cfg.gate = None;
            }
            let started = Instant::now();
            let mut pc = Precalibrator::new(cfg, &ids);
            for f in frames {
                pc.push(f);
            }
            let pushed = started.elapsed().as_secs_f64();
            let est = pc.finish().expect("solves");
            let total = started.elapsed().as_secs_f64();
            println!(
                "{data} ({stated_nt} nT stated), {} frames, 4 sensors, gate {}: accumulate {:.3} s, solve {:.4} s → {:.3} s per sensor per 10⁶ frames (residual {:.1} nT, gated {})",
                frames.len(),
                if gated { "on " } else { "off" },
                pushed,
                total - pushed,
                total / 4.0 * 1e6 / frames.len() as f64,
                est[0].residual_rms_nt,
                est[0].counts.gated,
            );
        }
    }
}
