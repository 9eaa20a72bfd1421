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

/// What a stream held before the cut and what `magpipe recover` kept.
struct Kept {
    closed: u64,
    had: u64,
    kept: u64,
}

/// Cuts the open part's files in `dir` as a power cut would: each journal
/// at a random byte within its last `unsynced` bytes (`None`: anywhere,
/// its header too), each open Parquet file at a random byte. Returns the
/// frames in closed parts and those plus the journals' before the cut.
fn cut_files(dir: &Path, rng: &mut Rng, unsynced: Option<u64>) -> (u64, u64) {
    let closed = recorded_rows(dir);
    let mut journaled = 0;
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let path = e.path();
        let len = e.metadata().unwrap().len();
        let cut = match path.extension().and_then(|x| x.to_str()) {
            // A journal beside its closed part: the part was renamed, the
            // journal not yet removed.
            Some("journal") if path.with_extension("parquet").exists() => continue,
            Some("journal") => {
                journaled += journal::read::<RawFrame>(&path).map(|r| r.frames.len() as u64).unwrap_or(0);
                match unsynced {
                    Some(u) => len - rng.below(u.min(len) + 1),
                    None => rng.below(len + 1),
                }
            }
            Some("partial") => rng.below(len + 1),
            _ => continue,
        };
        std::fs::OpenOptions::new().write(true).open(&path).unwrap().set_len(cut).unwrap();
    }
    (closed, closed + journaled)
}

/// Starts `pipeline` into `out`, cuts the power once it has a closed part
/// and up to `wait_ms` later, cuts the files, recovers, and checks that
/// every stream is readable and holds frames `0..kept` as sent.
fn cut_and_recover(p: &Path, out: &Path, rng: &mut Rng, wait_ms: u64, unsynced: Option<u64>) -> Vec<Kept> {
    let mut run = Run::start(p, out, &[]);
    wait_for_rows(&out.join("p1"), 4096, Duration::from_secs(30));
    let wait = Duration::from_millis(rng.below(wait_ms));
    let started = Instant::now();
    while started.elapsed() < wait {
        std::thread::sleep(Duration::from_millis(5));
    }
    cut_power(&mut run);
    let before: Vec<(u64, u64)> = STREAMS.iter().map(|s| cut_files(&out.join(s), rng, unsynced)).collect();
    let r = std::process::Command::new(exe()).arg("recover").arg(out).output().unwrap();
    let said = String::from_utf8_lossy(&r.stdout);
    assert!(r.status.success(), "{}: {}{said}", out.display(), String::from_utf8_lossy(&r.stderr));
    let kept = STREAMS
        .iter()
        .zip(before)
        .map(|(s, (closed, had))| {
            let dir = out.join(s);
            let leftovers: Vec<_> = std::fs::read_dir(&dir)
                .unwrap()
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| !n.ends_with(".parquet") && !n.starts_with('.'))
                .collect();
            assert!(leftovers.is_empty(), "{}: {leftovers:?} left beside the parts", dir.display());
            let kept = recorded_rows(&dir);
            check_test_signal(&dir, kept).unwrap_or_else(|e| panic!("{e}\n{said}"));
            assert!(closed <= kept && kept <= had, "{}: {kept} kept of {had}, {closed} in closed parts", dir.display());
            Kept { closed, had, kept }
        })
        .collect();
    assert_eq!(manifest(out)["status"], "interrupted");
    kept
}

fn power_cut_pipeline(dir: &Path, rate_hz: Option<f64>, frames: u64) -> std::path::PathBuf {
    let extra = format!("part_rows = 4096\nsync_seconds = {SYNC_S}");
    let rate = rate_hz.map(|r| format!(", rate_hz = {r}")).unwrap_or_default();
    let text = chain(frames, 1, &STREAMS, &extra)
        .replace(&format!("params = {{ frames = {frames} }}"), &format!("params = {{ frames = {frames}{rate} }}"));
    pipeline(dir, "power-cut", &text)
}

#[test]
fn twenty_power_cuts_keep_every_frame_but_the_last_sync_interval_and_leave_every_file_readable() {
    let tmp = tempfile::tempdir().unwrap();
    let mut rng = Rng(0x5eed);
    let p = power_cut_pipeline(tmp.path(), Some(RATE_HZ), 1_000_000);
    let unsynced = (RATE_HZ * SYNC_S) as u64 * journal::frame_bytes::<RawFrame>() as u64;
    let (mut kept_total, mut lost_max) = (0u64, 0u64);
    for k in 0..20 {
        for s in cut_and_recover(&p, &tmp.path().join(format!("run-{k}")), &mut rng, 1200, Some(unsynced)) {
            let lost = s.had - s.kept;
            // The last `SYNC_S` of frames, and the batch the cut tore (a
            // few frames at this rate: 10 % of the bound).
            assert!(lost as f64 <= 1.1 * RATE_HZ * SYNC_S, "cut {k}: {lost} of {} frames lost", s.had);
            kept_total += s.kept;
            lost_max = lost_max.max(lost);
        }
    }
    eprintln!(
        "power cuts: 20, {kept_total} frames kept, at most {lost_max} lost per stream (bound {})",
        RATE_HZ * SYNC_S
    );
    // The cut must often fall in what had not been synced: some frames lost.
    assert!(lost_max > 0, "no cut took anything: the test does not cut what it means to");
}

/// At full speed, under back-pressure, each journal cut anywhere (a worse
/// cut than a power cut makes): still every file readable, every frame
/// kept once and as sent, and every closed part kept whole.
#[test]
fn power_cuts_at_full_speed_lose_no_closed_part_and_leave_every_file_readable() {
    let tmp = tempfile::tempdir().unwrap();
    let mut rng = Rng(0xf00d);
    let p = power_cut_pipeline(tmp.path(), None, 200_000_000);
    let mut salvaged = 0;
    for k in 0..6 {
        for s in cut_and_recover(&p, &tmp.path().join(format!("run-{k}")), &mut rng, 300, None) {
            salvaged += s.kept - s.closed;
        }
    }
    eprintln!("power cuts at full speed: 6, {salvaged} frames kept from journals");
}
