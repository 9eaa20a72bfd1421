//! One stage process of a run: a built-in kind (`magpipe stage --stage
//! NAME`) or the recorder of a stream (`--record STREAM`), started by the
//! launcher. Whatever the outcome it leaves its report
//! ([`crate::status`]) for the launcher.

use std::path::Path;

use crate::config::{ConfigError, Pipeline, recorder_name};
use crate::frames::{Frame, FrameVisitor, with_frame_type};
use crate::kind::{Registry, StageContext};
use crate::recorder::PartRecorder;
use crate::stage::{RunOptions, StageError, StageStats, run_sink};
use crate::status::StageStatus;
use crate::transport::TransportError;
use crate::transport::shm::{self, ShmStreams, link_name};

#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Stage(#[from] StageError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("{0}")]
    Usage(String),
}

/// Which process of the run this is.
#[derive(Debug, Clone, Copy)]
pub enum Role<'a> {
    Stage(&'a str),
    Record(&'a str),
}

impl Role<'_> {
    pub fn name(&self) -> String {
        match self {
            Role::Stage(s) => s.to_string(),
            Role::Record(r) => recorder_name(r),
        }
    }
}

/// Runs one process of the run and leaves its report, whatever the outcome.
pub fn stage_main(
    kinds: &Registry,
    pipeline: &Path,
    host: Option<&str>,
    role: Role<'_>,
    run_id: &str,
    run_dir: &Path,
) -> Result<(), ProcessError> {
    crate::shutdown::install();
    let name = role.name();
    // The producers stay until this report is written: a process killed
    // after it has its report is done, and the launcher says so for it.
    shm::hold_end_acks();
    let result = run(kinds, pipeline, host, role, run_id, run_dir);
    let status = match &result {
        Ok(r) => StageStatus::from_stats(&name, &r.stats, r.has_input, r.input_lossy),
        Err(e) => StageStatus::failed(&name, e),
    };
    test_end_pause();
    if let Err(e) = status.write(run_dir) {
        tracing::error!(stage = %name, "cannot write the stage report: {e}");
    }
    test_end_pause();
    shm::release_end_acks();
    let s = result?.stats;
    tracing::debug!(
        stage = %name,
        frames_in = s.frames_in,
        frames_out = s.frames_out,
        batches_in = s.batches_in,
        idle_waits = s.idle_waits,
        backpressure_waits = s.backpressure_waits,
        skipped = s.skipped.len(),
        seq = %s.input_seq,
        latency_p50_us = s.latency_us.map(|l| l.0),
        latency_p99_us = s.latency_us.map(|l| l.1),
        elapsed_s = s.elapsed.as_secs_f64(),
        "stage done"
    );
    Ok(())
}

/// Fault tests widen the moments around the report, before and after it
/// is written, to kill a process there: `MAGPIPE_TEST_END_PAUSE_MS`.
fn test_end_pause() {
    if let Some(ms) = std::env::var("MAGPIPE_TEST_END_PAUSE_MS").ok().and_then(|v| v.parse().ok()) {
        std::thread::sleep(std::time::Duration::from_millis(ms));
    }
}

/// What a stage process did.
struct Ran {
    stats: StageStats,
    has_input: bool,
    input_lossy: bool,
}

fn run(
    kinds: &Registry,
    pipeline: &Path,
    host: Option<&str>,
    role: Role<'_>,
    run_id: &str,
    run_dir: &Path,
) -> Result<Ran, ProcessError> {
    let p = Pipeline::load_for_stage(pipeline, kinds)?.on_host(host, kinds, false)?;
    let shm = ShmStreams::for_stage(p.file.shm_options(run_id))?;
    let name = match role {
        Role::Record(stream) => {
            let (_, frame_type) = p
                .streams
                .get(stream)
                .ok_or_else(|| ProcessError::Usage(format!("no stage produces the stream `{stream}`")))?;
            let stats = with_frame_type(*frame_type, Recorder { p: &p, shm: &shm, stream, run_id, run_dir })?;
            let lossy = p.file.is_lossy(stream);
            return Ok(Ran { stats, has_input: true, input_lossy: lossy });
        }
        Role::Stage(name) => name,
    };
    let spec =
        p.stage(name).ok_or_else(|| ProcessError::Usage(format!("{}: no stage `{name}`", pipeline.display())))?;
    let kind = kinds.get(spec.kind.get_ref()).ok_or_else(|| {
        ProcessError::Usage(format!("stage kind `{}` is not built into this magpipe", spec.kind.get_ref()))
    })?;
    let ctx = StageContext::new(&p, spec, &shm, run_id, run_dir);
    let stats = kind.run(&ctx)?;
    Ok(Ran { stats, has_input: !spec.inputs.is_empty(), input_lossy: ctx.opts.input_lossy })
}

/// The recorder of one stream: a restart continues after its last
/// complete part and needs exactly what follows.
struct Recorder<'a> {
    p: &'a Pipeline,
    shm: &'a ShmStreams,
    stream: &'a str,
    run_id: &'a str,
    run_dir: &'a Path,
}

impl FrameVisitor for Recorder<'_> {
    type Output = Result<StageStats, StageError>;

    fn visit<R: Frame>(self) -> Self::Output {
        let Self { p, shm, stream, run_id, run_dir } = self;
        let name = recorder_name(stream);
        let meta = magpipe_schemas::FileMeta::new("unknown")
            .with("stream", stream)
            .with("pipeline", &p.file.pipeline.name)
            .with("run_id", run_id);
        let part_time = std::time::Duration::from_secs_f64(*p.file.pipeline.part_seconds.get_ref());
        let sync_every = std::time::Duration::from_secs_f64(*p.file.pipeline.sync_seconds.get_ref());
        let resuming = crate::env::restart_number() > 0;
        let mut rec = PartRecorder::<R>::new(
            &name,
            &run_dir.join(stream),
            meta,
            *p.file.pipeline.part_rows.get_ref(),
            part_time,
            sync_every,
            resuming,
        )?;
        let lossy = p.file.is_lossy(stream);
        let mut rx = shm.receiver_resuming::<R>(&link_name(stream, &name), rec.resume(), lossy)?;
        let opts = RunOptions { input_lossy: lossy, ..RunOptions::new(&name) };
        run_sink(&opts, &mut rec, &mut rx)
    }
}

/// Prints `Error: {text}` to stderr in one write: a run's processes share
/// the launcher's stderr, and a message written in pieces (as `eprintln!`
/// of a formatted error does, unbuffered) interleaves with their log lines.
pub fn print_error(text: &str) {
    use std::io::Write;
    let line = format!("Error: {text}\n");
    let _ = std::io::stderr().lock().write_all(line.as_bytes());
}
