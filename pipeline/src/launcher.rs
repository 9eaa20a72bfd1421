//! `magpipe run`: starts every stage of a checked [`Pipeline`] as its own
//! process, plus a recorder process per recorded stream, waits for them and
//! writes the run manifest.
//!
//! Each process gets `--pipeline FILE --stage NAME --run-id ID --run-dir DIR`
//! (built-in stages through `magpipe stage`, recorders with `--record STREAM`
//! instead of `--stage`). Shared-memory names carry the run id, so two runs
//! at once do not meet. When a process fails, the others are stopped and the
//! failure is reported with the stage name and exit status.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

use crate::config::Pipeline;

#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    #[error("run directory {dir}: {message}; choose another with --out")]
    RunDir { dir: PathBuf, message: String },
    #[error("stage `{stage}`: cannot start `{program}`: {source}")]
    Spawn { stage: String, program: String, source: std::io::Error },
    #[error(
        "stage `{stage}` failed ({status}); the other stages were stopped. Its log is above; recorded parts in {run_dir} are readable"
    )]
    StageFailed { stage: String, status: String, run_dir: PathBuf },
}

/// How to start the processes of a run.
#[derive(Debug, Clone)]
pub struct Launch {
    /// The `magpipe` executable (built-in stages and recorders).
    pub exe: PathBuf,
    pub run_id: String,
    pub run_dir: PathBuf,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct RunReport {
    pub run_id: String,
    pub run_dir: PathBuf,
    pub elapsed: Duration,
    /// (process name, exit status) in start order.
    pub exits: Vec<(String, String)>,
}

/// A fresh run id: process id and clock, short enough for shared-memory names.
pub fn new_run_id() -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    format!("{:x}{:x}", std::process::id(), nanos % (1 << 40))
}

/// Fails early, before any process starts, if `dir` cannot hold recordings.
pub fn check_run_dir(dir: &Path) -> Result<(), LaunchError> {
    let bad = |message: String| LaunchError::RunDir { dir: dir.to_path_buf(), message };
    std::fs::create_dir_all(dir).map_err(|e| bad(format!("cannot create it: {e}")))?;
    let probe = dir.join(".magpipe-write-probe");
    std::fs::write(&probe, [0u8; 4096]).map_err(|e| bad(format!("not writable: {e}")))?;
    std::fs::remove_file(&probe).map_err(|e| bad(format!("not writable: {e}")))?;
    Ok(())
}

fn status_text(s: ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = s.signal() {
            return format!("killed by signal {sig}");
        }
    }
    match s.code() {
        Some(c) => format!("exit status {c}"),
        None => "unknown exit".into(),
    }
}

/// A custom stage's program: a path with a `/` is relative to the pipeline
/// file; a bare name is looked for beside the `magpipe` executable (a cargo
/// target directory), then on `PATH`.
pub fn resolve_command(pipeline: &Path, exe: &Path, program: &Path) -> PathBuf {
    if program.components().count() > 1 {
        return pipeline.parent().unwrap_or(Path::new(".")).join(program);
    }
    let beside = exe.with_file_name(program);
    if beside.is_file() { beside } else { program.to_path_buf() }
}

/// Runs `pipeline` to completion.
pub fn run(pipeline: &Pipeline, launch: &Launch) -> Result<RunReport, LaunchError> {
    check_run_dir(&launch.run_dir)?;
    let start = Instant::now();
    let common = |cmd: &mut Command| {
        cmd.arg("--pipeline")
            .arg(&pipeline.path)
            .arg("--run-id")
            .arg(&launch.run_id)
            .arg("--run-dir")
            .arg(&launch.run_dir);
    };
    crate::shutdown::install();
    let mut children: Vec<(String, Child)> = Vec::new();
    let mut spawn = |name: String, mut cmd: Command| -> Result<(), LaunchError> {
        // Own process group: a terminal's Ctrl-C reaches the launcher only (see `shutdown`).
        #[cfg(unix)]
        std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
        let program = format!("{:?}", cmd.get_program());
        let child = cmd.spawn().map_err(|source| LaunchError::Spawn { stage: name.clone(), program, source })?;
        tracing::info!(stage = %name, pid = child.id(), "started");
        children.push((name, child));
        Ok(())
    };
    for stream in pipeline.file.pipeline.record.iter().map(|r| r.get_ref()) {
        let mut cmd = Command::new(&launch.exe);
        cmd.arg("stage").arg("--record").arg(stream);
        common(&mut cmd);
        spawn(crate::config::recorder_name(stream), cmd)?;
    }
    for s in &pipeline.file.stages {
        let mut cmd = match &s.command {
            Some(program) => Command::new(resolve_command(&pipeline.path, &launch.exe, program)),
            None => {
                let mut c = Command::new(&launch.exe);
                c.arg("stage");
                c
            }
        };
        cmd.arg("--stage").arg(s.name.get_ref());
        common(&mut cmd);
        spawn(s.name.get_ref().clone(), cmd)?;
    }
    let sources: Vec<String> =
        pipeline.file.stages.iter().filter(|s| s.inputs.is_empty()).map(|s| s.name.get_ref().clone()).collect();
    let result = wait_all(&mut children, &sources, &launch.run_dir);
    let exits = children
        .iter_mut()
        .map(|(n, c)| (n.clone(), c.try_wait().ok().flatten().map(status_text).unwrap_or_else(|| "stopped".into())))
        .collect();
    result.map(|()| RunReport {
        run_id: launch.run_id.clone(),
        run_dir: launch.run_dir.clone(),
        elapsed: start.elapsed(),
        exits,
    })
}

/// Time the stages get to drain after a shutdown request before they are killed.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

fn wait_all(children: &mut [(String, Child)], sources: &[String], run_dir: &Path) -> Result<(), LaunchError> {
    let mut done = vec![false; children.len()];
    let mut stopping: Option<Instant> = None;
    while done.iter().any(|d| !d) {
        if stopping.is_none() && crate::shutdown::requested() {
            tracing::info!("shutdown requested: stopping the sources, the rest drains");
            for (name, child) in children.iter().filter(|(n, _)| sources.contains(n)) {
                tracing::info!(stage = %name, "stopping");
                crate::shutdown::terminate(child.id());
            }
            stopping = Some(Instant::now());
        }
        if stopping.is_some_and(|t| t.elapsed() > SHUTDOWN_GRACE) {
            let stuck: Vec<String> =
                children.iter().zip(&done).filter(|(_, d)| !**d).map(|((n, _), _)| n.clone()).collect();
            tracing::error!(
                ?stuck,
                "stages did not finish within {SHUTDOWN_GRACE:?} of the shutdown request; killing them"
            );
            for (_, c) in children.iter_mut() {
                let _ = c.kill();
                let _ = c.wait();
            }
            return Err(LaunchError::StageFailed {
                stage: stuck.join(", "),
                status: "killed after the shutdown grace period".into(),
                run_dir: run_dir.to_path_buf(),
            });
        }
        for (i, (name, child)) in children.iter_mut().enumerate() {
            if done[i] {
                continue;
            }
            if let Ok(Some(status)) = child.try_wait() {
                done[i] = true;
                if !status.success() {
                    let failed = LaunchError::StageFailed {
                        stage: name.clone(),
                        status: status_text(status),
                        run_dir: run_dir.to_path_buf(),
                    };
                    for (_, other) in children.iter_mut() {
                        let _ = other.kill();
                        let _ = other.wait();
                    }
                    return Err(failed);
                }
                tracing::info!(stage = %name, "finished");
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}
