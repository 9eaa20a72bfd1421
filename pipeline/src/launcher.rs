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

use crate::config::{Pipeline, RestartPolicy};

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

/// A fresh run id, `<launcher pid, hex>p<clock, hex>`: short enough for
/// shared-memory names, and it says whose files they are (see [`sweep_stale_shm`]).
pub fn new_run_id() -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    format!("{:x}p{:x}", std::process::id(), nanos % (1 << 40))
}

/// Where iceoryx2 keeps its files (its defaults on Linux).
const SHM_DIRS: [&str; 2] = ["/dev/shm", "/tmp/iceoryx2"];

/// The run id in an iceoryx2 file name of ours (`mp_<run id>_…`).
fn run_of(file_name: &str) -> Option<&str> {
    file_name.strip_prefix("mp_")?.split('_').next()
}

fn launcher_alive(run_id: &str) -> bool {
    let Some((pid, _)) = run_id.split_once('p') else { return true };
    match u32::from_str_radix(pid, 16) {
        Ok(pid) => Path::new(&format!("/proc/{pid}")).exists(),
        Err(_) => true,
    }
}

fn remove_matching(dir: &Path, pred: &dyn Fn(&str) -> bool) -> usize {
    let mut n = 0;
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = e.path();
        if path.is_dir() {
            n += remove_matching(&path, pred);
            let _ = std::fs::remove_dir(&path); // only succeeds once empty
        } else if e.file_name().to_str().is_some_and(pred) && std::fs::remove_file(&path).is_ok() {
            n += 1;
        }
    }
    n
}

/// Removes the shared-memory files of runs whose launcher is gone (a run
/// killed with kill -9 leaves them behind). Called before every run.
pub fn sweep_stale_shm() -> usize {
    let stale = |name: &str| run_of(name).is_some_and(|run| !launcher_alive(run));
    let n: usize = SHM_DIRS.iter().map(|d| remove_matching(Path::new(d), &stale)).sum();
    if n > 0 {
        tracing::info!(files = n, "removed shared-memory files left by dead runs");
    }
    n
}

/// Removes the shared-memory files of one finished run.
pub fn remove_run_shm(run_id: &str) {
    let mine = |name: &str| run_of(name) == Some(run_id);
    for d in SHM_DIRS {
        remove_matching(Path::new(d), &mine);
    }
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

/// One supervised process: how to start it, and how often it was restarted.
struct Proc {
    name: String,
    program: PathBuf,
    args: Vec<std::ffi::OsString>,
    restart: RestartPolicy,
    restarts: u32,
    child: Child,
    /// Final exit status, once it will not be restarted.
    exit: Option<String>,
}

/// Exit status of a stage that panicked on a frame (policy `stop`): it is
/// not restarted, since it would panic on the same frame again.
pub const EXIT_PANICKED: i32 = 70;

/// Set for a restarted stage process: it cleans up after its dead predecessor.
pub const RESTART_ENV: &str = "MAGPIPE_RESTARTED";

fn start(name: &str, program: &Path, args: &[std::ffi::OsString], restart: u32) -> Result<Child, LaunchError> {
    let mut cmd = Command::new(program);
    cmd.args(args);
    if restart > 0 {
        cmd.env(RESTART_ENV, restart.to_string());
    }
    // Own process group: a terminal's Ctrl-C reaches the launcher only (see `shutdown`).
    #[cfg(unix)]
    std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
    // If the launcher itself dies (kill -9), its stages get SIGTERM and drain
    // rather than run on as orphans.
    #[cfg(target_os = "linux")]
    // SAFETY: prctl(PR_SET_PDEATHSIG) is async-signal-safe and touches no memory of ours.
    unsafe {
        std::os::unix::process::CommandExt::pre_exec(&mut cmd, || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let child = cmd.spawn().map_err(|source| LaunchError::Spawn {
        stage: name.into(),
        program: program.display().to_string(),
        source,
    })?;
    tracing::info!(stage = %name, pid = child.id(), "started");
    Ok(child)
}

/// Runs `pipeline` to completion.
pub fn run(pipeline: &Pipeline, launch: &Launch) -> Result<RunReport, LaunchError> {
    check_run_dir(&launch.run_dir)?;
    sweep_stale_shm();
    let began = Instant::now();
    crate::shutdown::install();
    let common: Vec<std::ffi::OsString> = vec![
        "--pipeline".into(),
        pipeline.path.clone().into(),
        "--run-id".into(),
        launch.run_id.clone().into(),
        "--run-dir".into(),
        launch.run_dir.clone().into(),
    ];
    let mut procs: Vec<Proc> = Vec::new();
    let mut add = |name: String,
                   program: PathBuf,
                   mut args: Vec<std::ffi::OsString>,
                   restart: RestartPolicy|
     -> Result<(), LaunchError> {
        args.extend(common.iter().cloned());
        let child = start(&name, &program, &args, 0)?;
        procs.push(Proc { name, program, args, restart, restarts: 0, child, exit: None });
        Ok(())
    };
    for stream in pipeline.file.pipeline.record.iter().map(|r| r.get_ref()) {
        let args = vec!["stage".into(), "--record".into(), stream.into()];
        add(crate::config::recorder_name(stream), launch.exe.clone(), args, RestartPolicy::default())?;
    }
    for s in &pipeline.file.stages {
        let (program, mut args): (PathBuf, Vec<std::ffi::OsString>) = match &s.command {
            Some(program) => (resolve_command(&pipeline.path, &launch.exe, program), Vec::new()),
            None => (launch.exe.clone(), vec!["stage".into()]),
        };
        args.extend(["--stage".into(), s.name.get_ref().into()]);
        add(s.name.get_ref().clone(), program, args, s.restart)?;
    }
    let sources: Vec<String> =
        pipeline.file.stages.iter().filter(|s| s.inputs.is_empty()).map(|s| s.name.get_ref().clone()).collect();
    let result = supervise(&mut procs, &sources, &launch.run_dir);
    remove_run_shm(&launch.run_id);
    let exits = procs.iter().map(|p| (p.name.clone(), p.exit.clone().unwrap_or_else(|| "stopped".into()))).collect();
    result.map(|()| RunReport {
        run_id: launch.run_id.clone(),
        run_dir: launch.run_dir.clone(),
        elapsed: began.elapsed(),
        exits,
    })
}

/// Time the stages get to drain after a shutdown request before they are killed.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

fn kill_all(procs: &mut [Proc]) {
    for p in procs.iter_mut().filter(|p| p.exit.is_none()) {
        let _ = p.child.kill();
        let _ = p.child.wait();
        p.exit = Some("killed by the launcher".into());
    }
}

/// Waits for every process; restarts a failed one per its policy (its peers
/// replay what it had not passed on, see `transport::shm`), stops the run
/// when one fails for good, and drains it on SIGINT/SIGTERM.
fn supervise(procs: &mut [Proc], sources: &[String], run_dir: &Path) -> Result<(), LaunchError> {
    let mut stopping: Option<Instant> = None;
    while procs.iter().any(|p| p.exit.is_none()) {
        if stopping.is_none() && crate::shutdown::requested() {
            tracing::info!("shutdown requested: stopping the sources, the rest drains");
            for p in procs.iter().filter(|p| sources.contains(&p.name) && p.exit.is_none()) {
                crate::shutdown::terminate(p.child.id());
            }
            stopping = Some(Instant::now());
        }
        if stopping.is_some_and(|t| t.elapsed() > SHUTDOWN_GRACE) {
            let stuck: Vec<String> = procs.iter().filter(|p| p.exit.is_none()).map(|p| p.name.clone()).collect();
            tracing::error!(
                ?stuck,
                "stages did not finish within {SHUTDOWN_GRACE:?} of the shutdown request; killing them"
            );
            kill_all(procs);
            return Err(LaunchError::StageFailed {
                stage: stuck.join(", "),
                status: "killed after the shutdown grace period".into(),
                run_dir: run_dir.to_path_buf(),
            });
        }
        for i in 0..procs.len() {
            let p = &mut procs[i];
            if p.exit.is_some() {
                continue;
            }
            let Ok(Some(status)) = p.child.try_wait() else { continue };
            let text = status_text(status);
            if status.success() {
                tracing::info!(stage = %p.name, "finished");
                p.exit = Some(text);
                continue;
            }
            // A stage that panicked on a frame would panic on it again.
            let may_restart = matches!(p.restart, RestartPolicy::OnFailure { max_restarts } if p.restarts < max_restarts)
                && status.code() != Some(EXIT_PANICKED);
            if may_restart && stopping.is_none() {
                p.restarts += 1;
                tracing::warn!(stage = %p.name, status = %text, restart = p.restarts, "stage failed; restarting it");
                p.child = start(&p.name, &p.program, &p.args, p.restarts)?;
                continue;
            }
            tracing::error!(stage = %p.name, status = %text, restarts = p.restarts, "stage failed");
            p.exit = Some(text.clone());
            let stage = p.name.clone();
            kill_all(procs);
            return Err(LaunchError::StageFailed { stage, status: text, run_dir: run_dir.to_path_buf() });
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}
