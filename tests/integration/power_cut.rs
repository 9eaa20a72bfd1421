//! A power cut: the launcher and every stage and recorder stopped at once
//! mid-run, and of each stream's open part only what the kernel had
//! written — its journal cut at a random byte within what was appended
//! after the last sync (`sync_seconds`), its Parquet file at a random byte.
//! `magpipe recover` must leave every file readable and keep every frame
//! but those of the last `sync_seconds` (and the batch being written),
//! each once and as it was sent.

use std::path::Path;
use std::time::{Duration, Instant};

use magpipe_pipeline::journal;
use magpipe_schemas::RawFrame;

use crate::support::*;

const RATE_HZ: f64 = 5_000.0;
const SYNC_S: f64 = 0.5;
const STREAMS: [&str; 2] = ["raw", "p1"];

/// Every process of the run started from `pipeline`, the launcher first.
fn processes(run: &Run) -> Vec<i32> {
    let want = format!("\0--pipeline\0{}", run.pipeline.display());
    let mut pids = vec![run.child.id() as i32];
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|p| p.parse::<i32>().ok()) else { continue };
        if let Ok(cmd) = std::fs::read(e.path().join("cmdline"))
            && String::from_utf8_lossy(&cmd).contains(&want)
        {
            pids.push(pid);
        }
    }
    pids
}

/// Frozen first, so no process sees another die, then killed.
fn cut_power(run: &mut Run) {
    let pids = processes(run);
    assert!(pids.len() >= 5, "launcher, two stages, two recorders: {pids:?}");
    for &p in &pids {
        signal(p as u32, libc::SIGSTOP);
    }
    for &p in &pids {
        kill9(p);
    }
    let _ = run.child.wait();
}

/// A small deterministic generator (splitmix64).
struct Rng(u64);

impl Rng {
    fn below(&mut self, n: u64) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        (z ^ (z >> 31)) % n.max(1)
    }
}

/// Cuts the open part's files of `stream` as a power cut would; returns
/// the frames the stream held before the cut (closed parts and journal).
fn cut_files(dir: &Path, rng: &mut Rng) -> u64 {
    let closed = recorded_rows(dir);
    let mut journaled = 0;
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let path = e.path();
        let len = e.metadata().unwrap().len();
        match path.extension().and_then(|x| x.to_str()) {
            // A journal beside its closed part: the part was renamed, the
            // journal not yet removed.
            Some("journal") if path.with_extension("parquet").exists() => {}
            Some("journal") => {
                journaled += journal::read::<RawFrame>(&path).map(|r| r.frames.len() as u64).unwrap_or(0);
                // What the last `SYNC_S` appended may be lost, and a batch torn.
                let unsynced = (RATE_HZ * SYNC_S) as u64 * journal::frame_bytes::<RawFrame>() as u64;
                let cut = len - rng.below(unsynced.min(len) + 1);
                std::fs::OpenOptions::new().write(true).open(&path).unwrap().set_len(cut).unwrap();
            }
            Some("partial") => {
                let cut = rng.below(len + 1);
                std::fs::OpenOptions::new().write(true).open(&path).unwrap().set_len(cut).unwrap();
            }
            _ => {}
        }
    }
    closed + journaled
}

#[test]
fn twenty_power_cuts_keep_every_frame_but_the_last_sync_interval_and_leave_every_file_readable() {
    let tmp = tempfile::tempdir().unwrap();
    let mut rng = Rng(0x5eed);
    let extra = format!("part_rows = 4096\nsync_seconds = {SYNC_S}");
    let text = chain(1_000_000, 1, &STREAMS, &extra)
        .replace("params = { frames = 1000000 }", &format!("params = {{ frames = 1000000, rate_hz = {RATE_HZ} }}"));
    let p = pipeline(tmp.path(), "power-cut", &text);
    let (mut kept_total, mut lost_max) = (0u64, 0u64);
    for k in 0..20 {
        let out = tmp.path().join(format!("run-{k}"));
        let mut run = Run::start(&p, &out, &[]);
        // Between one and two closed parts, and an open one.
        wait_for_rows(&out.join("p1"), 4096, Duration::from_secs(30));
        let wait = Duration::from_millis(rng.below(1200));
        let started = Instant::now();
        while started.elapsed() < wait {
            std::thread::sleep(Duration::from_millis(10));
        }
        cut_power(&mut run);
        let before: Vec<u64> = STREAMS.iter().map(|s| cut_files(&out.join(s), &mut rng)).collect();
        let r = std::process::Command::new(exe()).arg("recover").arg(&out).output().unwrap();
        let said = String::from_utf8_lossy(&r.stdout);
        assert!(r.status.success(), "cut {k}: {}{said}", String::from_utf8_lossy(&r.stderr));
        for (s, had) in STREAMS.iter().zip(&before) {
            let dir = out.join(s);
            let leftovers: Vec<_> = std::fs::read_dir(&dir)
                .unwrap()
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| !n.ends_with(".parquet") && !n.starts_with('.'))
                .collect();
            assert!(leftovers.is_empty(), "cut {k}, {s}: {leftovers:?} left beside the parts");
            let kept = recorded_rows(&dir);
            check_test_signal(&dir, kept).unwrap_or_else(|e| panic!("cut {k}, {s}: {e}"));
            let lost = had.checked_sub(kept).unwrap_or_else(|| panic!("cut {k}, {s}: {kept} kept of {had}"));
            // The last `SYNC_S` of frames, and the batch the cut tore (a
            // few frames at this rate: 10 % of the bound).
            assert!(lost as f64 <= 1.1 * RATE_HZ * SYNC_S, "cut {k}, {s}: {lost} of {had} frames lost\n{said}");
            kept_total += kept;
            lost_max = lost_max.max(lost);
        }
        let m = manifest(&out);
        assert_eq!(m["status"], "interrupted", "cut {k}: {m}");
    }
    eprintln!(
        "power cuts: 20, {kept_total} frames kept, at most {lost_max} lost per stream (bound {})",
        RATE_HZ * SYNC_S
    );
    // The cut must often fall in what had not been synced: some frames lost.
    assert!(lost_max > 0, "no cut took anything: the test does not cut what it means to");
}
