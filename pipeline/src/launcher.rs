//! `magpipe run`: starts every stage of a checked [`Pipeline`] as its own
//! process, plus a recorder process per recorded stream, waits for them and
//! writes the run manifest.
//!
//! Each process gets `--pipeline FILE --stage NAME --run-id ID --run-dir DIR`
//! (built-in stages through `magpipe stage`, recorders with `--record STREAM`
//! instead of `--stage`). Shared-memory names carry the run id, so two runs
//! at once do not meet.
//!
//! A process killed by a signal (a crash, `kill -9`) is restarted per its
//! policy; its peers replay what it had not made durable
//! ([`crate::transport::shm`]). A process that exits with an error (an input
//! error, a refused session, a panic, frames lost) would fail again: the run
//! stops, the others drain and close their recordings, and the error is the
//! one the stage printed. Every way out writes the manifest
//! ([`crate::manifest`]).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};

use std::time::{Duration, Instant};

use crate::config::{Pipeline, RestartPolicy};
use crate::env::{EXIT_OK, RESTART_ENV};
use crate::manifest::{ProcessEnd, RunEnd, RunInfo, Verdict};
use crate::rundir::{Contents, RunDirError};
use crate::transport::shm::{HeldServices, ShmStreams, link_name};

#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    #[error(transparent)]
    RunDir(#[from] crate::rundir::RunDirError),
    #[error("stage `{stage}`: cannot start `{program}`: {source}")]
    Spawn { stage: String, program: String, source: std::io::Error },
    #[error("run directory {dir}: {message}")]
    Io { dir: PathBuf, message: String },
    #[error(transparent)]
    Transport(#[from] crate::transport::TransportError),
}

/// How to start the processes of a run.
#[derive(Debug, Clone)]
pub struct Launch {
    /// The `magpipe` executable (built-in stages and recorders).
    pub exe: PathBuf,
    pub run_id: String,
    pub run_dir: PathBuf,
    /// Overwrite a finished run in `run_dir`.
    pub replace: bool,
    /// The host whose part of the pipeline this is ([`Pipeline::on_host`]).
    pub host: Option<String>,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct RunReport {
    pub run_id: String,
    pub run_dir: PathBuf,
    pub elapsed: Duration,
    /// How each process ended, in start order.
    pub processes: Vec<ProcessEnd>,
    pub end: RunEnd,
    /// The manifest's judgement.
    pub verdict: Verdict,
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
            let inside = remove_matching(&path, pred);
            // Only a directory that held files of a dead run: a live node's
            // directory is empty for a moment while it is made, and another
            // run's sweep removing it then failed that node's creation.
            if inside > 0 {
                let _ = std::fs::remove_dir(&path); // only succeeds once empty
            }
            n += inside;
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
    /// The processes that make its inputs: once they have all ended, a
    /// restart would wait for a replay nobody can send.
    producers: Vec<String>,
    /// The links it reads.
    inputs: Vec<String>,
    child: Child,
    /// Final exit status, once it will not be restarted.
    exit: Option<String>,
}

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
    tracing::debug!(stage = %name, pid = child.id(), "started");
    Ok(child)
}

/// Opens the run directory for a new run: locked, empty (a finished run is
/// replaced only when asked; an abandoned one is finalised first).
pub fn prepare_run_dir(dir: &Path, replace: bool) -> Result<crate::rundir::RunDirLock, LaunchError> {
    crate::rundir::check_writable(dir)?;
    let lock = crate::rundir::lock(dir)?;
    let mut contents = crate::rundir::contents(dir);
    if contents == Contents::Abandoned {
        match crate::manifest::recover(dir) {
            Ok(v) => {
                tracing::warn!(dir = %dir.display(), manifest = %v.path.display(), "finalised a run whose launcher had died")
            }
            Err(e) => tracing::warn!(dir = %dir.display(), "cannot finalise the run left here: {e}"),
        }
        contents = Contents::Finished;
    }
    match contents {
        Contents::Empty => {}
        // Only a magpipe run is ever replaced: never files of the user's own.
        Contents::Other(what) => {
            return Err(RunDirError::Foreign {
                dir: dir.into(),
                what: format!("files that are not a magpipe run ({what})"),
            }
            .into());
        }
        Contents::Finished if replace => crate::rundir::clear(dir)
            .map_err(|e| LaunchError::Io { dir: dir.into(), message: format!("cannot clear it: {e}") })?,
        Contents::Finished => {
            return Err(RunDirError::Finished { dir: dir.into(), what: "manifest.json".into() }.into());
        }
        Contents::Abandoned => unreachable!("finalised above"),
    }
    Ok(lock)
}

/// Runs `pipeline` to its end, whatever that end is; an `Err` only when
/// nothing could start.
pub fn run(pipeline: &Pipeline, launch: &Launch) -> Result<RunReport, LaunchError> {
    let mut lock = prepare_run_dir(&launch.run_dir, launch.replace)?;
    let io = |e: std::io::Error| LaunchError::Io { dir: launch.run_dir.clone(), message: e.to_string() };
    let _ = lock.set_holder(&format!("run {}, pid {}", launch.run_id, std::process::id()));
    let info = RunInfo {
        run_id: launch.run_id.clone(),
        pipeline_name: pipeline.file.pipeline.name.clone(),
        pipeline_file: pipeline.path.clone(),
        started_utc: magpipe_schemas::provenance::utc_now_rfc3339(),
        launcher_pid: std::process::id(),
        inputs_sha256: crate::manifest::hash_inputs(&pipeline.path, &pipeline.file).map_err(|e| LaunchError::Io {
            dir: launch.run_dir.clone(),
            message: format!("hashing the inputs: {e}"),
        })?,
    };
    info.write(&launch.run_dir).map_err(io)?;
    crate::manifest::carry_inputs(&pipeline.path, &pipeline.file, &launch.run_dir)
        .map_err(|e| LaunchError::Io { dir: launch.run_dir.clone(), message: format!("copying the inputs: {e}") })?;
    sweep_stale_shm();
    let (shm, held) = hold_services(pipeline, &launch.run_id)?;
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
    let mut common = common;
    if let Some(h) = &launch.host {
        common.extend(["--host".into(), h.into()]);
    }
    let mut procs: Vec<Proc> = Vec::new();
    let producer_of =
        |stream: &str| pipeline.streams.get(stream).map(|(i, _)| pipeline.file.stages[*i].name.get_ref().clone());
    let mut add = |name: String,
                   program: PathBuf,
                   mut args: Vec<std::ffi::OsString>,
                   restart: RestartPolicy,
                   producers: Vec<String>,
                   inputs: Vec<String>|
     -> Result<(), LaunchError> {
        args.extend(common.iter().cloned());
        let child = start(&name, &program, &args, 0)?;
        procs.push(Proc { name, program, args, restart, restarts: 0, producers, inputs, child, exit: None });
        Ok(())
    };
    let mut started = Ok(());
    for stream in pipeline.file.pipeline.record.iter().map(|r| r.get_ref()) {
        let args = vec!["stage".into(), "--record".into(), stream.into()];
        // A recorder restarts as the stage that makes its stream does.
        let policy = pipeline.streams.get(stream).map(|(i, _)| pipeline.file.stages[*i].restart).unwrap_or_default();
        let producers = producer_of(stream).into_iter().collect();
        let name = crate::config::recorder_name(stream);
        let inputs = vec![link_name(stream, &name)];
        started = started.and_then(|()| add(name, launch.exe.clone(), args, policy, producers, inputs));
    }
    for s in &pipeline.file.stages {
        let (program, mut args): (PathBuf, Vec<std::ffi::OsString>) = match &s.command {
            Some(program) => (resolve_command(&pipeline.path, &launch.exe, program), Vec::new()),
            None => (launch.exe.clone(), vec!["stage".into()]),
        };
        args.extend(["--stage".into(), s.name.get_ref().into()]);
        let producers = s.inputs.iter().filter_map(|i| producer_of(i.get_ref())).collect();
        let inputs = s.inputs.iter().map(|i| link_name(i.get_ref(), s.name.get_ref())).collect();
        started = started.and_then(|()| add(s.name.get_ref().clone(), program, args, s.restart, producers, inputs));
    }
    let sources: Vec<String> =
        pipeline.file.stages.iter().filter(|s| s.inputs.is_empty()).map(|s| s.name.get_ref().clone()).collect();
    let end = match started {
        Ok(()) => supervise(&mut procs, &sources, &launch.run_dir, &shm),
        Err(e) => {
            tracing::error!("{e}");
            stop_all(&mut procs);
            RunEnd::Failed { stage: "launcher".into(), status: e.to_string() }
        }
    };
    drop((held, shm));
    remove_run_shm(&launch.run_id);
    let processes: Vec<ProcessEnd> = procs
        .iter()
        .map(|p| ProcessEnd {
            name: p.name.clone(),
            restarts: p.restarts,
            exit: p.exit.clone().unwrap_or_else(|| "stopped".into()),
        })
        .collect();
    let elapsed = began.elapsed();
    let verdict =
        crate::manifest::write(&launch.run_dir, &pipeline.file, &info, &processes, &end, Some(elapsed.as_secs_f64()))
            .map_err(io)?;
    drop(lock);
    Ok(RunReport { run_id: launch.run_id.clone(), run_dir: launch.run_dir.clone(), elapsed, processes, end, verdict })
}

/// Every link's services, created here before any stage starts
/// ([`crate::transport::shm::HeldServices`]).
fn hold_services(pipeline: &Pipeline, run_id: &str) -> Result<(ShmStreams, HeldServices), LaunchError> {
    use crate::frames::{Frame, FrameVisitor, with_frame_type};
    struct Hold<'a> {
        shm: &'a ShmStreams,
        link: String,
        held: &'a mut HeldServices,
    }
    impl FrameVisitor for Hold<'_> {
        type Output = Result<(), crate::transport::TransportError>;
        fn visit<T: Frame>(self) -> Self::Output {
            self.shm.hold_link::<T>(&self.link, self.held)
        }
    }
    let shm = ShmStreams::new(pipeline.file.shm_options(run_id))?;
    let mut held = HeldServices::default();
    for (stream, (_, frame_type)) in &pipeline.streams {
        for consumer in pipeline.file.consumer_names(stream) {
            let link = link_name(stream, &consumer);
            with_frame_type(*frame_type, Hold { shm: &shm, link, held: &mut held })?;
        }
    }
    Ok((shm, held))
}

/// Time the stages get to drain after a shutdown request before they are killed.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(15);

fn kill_all(procs: &mut [Proc]) {
    for p in procs.iter_mut().filter(|p| p.exit.is_none()) {
        let _ = p.child.kill();
        let _ = p.child.wait();
        p.exit = Some("killed by the launcher".into());
    }
}

/// Asks every running process to stop and waits for it (a start that failed).
fn stop_all(procs: &mut [Proc]) {
    for p in procs.iter().filter(|p| p.exit.is_none()) {
        crate::shutdown::terminate(p.child.id());
    }
    let deadline = Instant::now() + SHUTDOWN_GRACE;
    while Instant::now() < deadline
        && procs.iter_mut().any(|p| p.exit.is_none() && !matches!(p.child.try_wait(), Ok(Some(_))))
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    kill_all(procs);
}

/// Waits for every process; restarts one killed by a signal per its
/// policy (its peers replay what it had not passed on, see
/// `transport::shm`); when one fails for good, or on SIGINT/SIGTERM, asks
/// the others to stop: the sources end their streams, the rest drain (a
/// stage whose producer is gone stops when its input falls silent), and
/// what is still running after [`SHUTDOWN_GRACE`] is killed.
fn supervise(procs: &mut [Proc], sources: &[String], run_dir: &Path, shm: &ShmStreams) -> RunEnd {
    let mut stopping: Option<Instant> = None;
    let mut end = RunEnd::Finished;
    while procs.iter().any(|p| p.exit.is_none()) {
        if stopping.is_none() && crate::shutdown::requested() {
            tracing::warn!("shutdown requested: the sources end their streams, the rest drains");
            // Sources first, so their ends of stream lead the way.
            for p in procs.iter().filter(|p| sources.contains(&p.name) && p.exit.is_none()) {
                crate::shutdown::terminate(p.child.id());
            }
            for p in procs.iter().filter(|p| !sources.contains(&p.name) && p.exit.is_none()) {
                crate::shutdown::terminate(p.child.id());
            }
            stopping = Some(Instant::now());
            end = RunEnd::Interrupted;
        }
        if stopping.is_some_and(|t| t.elapsed() > SHUTDOWN_GRACE) {
            let stuck: Vec<String> = procs.iter().filter(|p| p.exit.is_none()).map(|p| p.name.clone()).collect();
            tracing::error!(?stuck, "stages did not finish within {SHUTDOWN_GRACE:?} of the stop; killing them");
            kill_all(procs);
            break;
        }
        for i in 0..procs.len() {
            let finished: Vec<String> =
                procs.iter().filter(|q| q.exit.as_deref() == Some(EXIT_OK)).map(|q| q.name.clone()).collect();
            let p = &mut procs[i];
            if p.exit.is_some() {
                continue;
            }
            let Ok(Some(status)) = p.child.try_wait() else { continue };
            let text = status_text(status);
            if status.success() {
                tracing::debug!(stage = %p.name, "finished");
                p.exit = Some(text);
                continue;
            }
            // Only a process killed by a signal can do better the next time:
            // an error exit (bad input, lost frames, a panic) would repeat.
            let killed = status.code().is_none();
            let fed = p.producers.is_empty() || p.producers.iter().any(|n| !finished.contains(n));
            // Killed after its report: its work is done, but its producers
            // may not have heard that it read their ends (it says so only
            // once the report is written): tell them for it.
            let done = killed
                && crate::status::StageStatus::latest(run_dir, &p.name)
                    .is_some_and(|s| s.restart == p.restarts && s.completed());
            if done {
                // Its ports are gone with it; a notifier of ours takes the place of its own.
                shm.cleanup_dead_nodes();
                for link in &p.inputs {
                    if let Err(e) = shm.acknowledge_end_of(link) {
                        tracing::debug!(stage = %p.name, "acknowledging the end of {link}: {e}");
                    }
                }
                tracing::debug!(stage = %p.name, "killed after it had finished");
                p.exit = Some(EXIT_OK.into());
                continue;
            }
            if killed && !fed {
                tracing::error!(stage = %p.name, "killed after its producers had ended: nobody can replay its input");
            }
            let may_restart = killed
                && fed
                && matches!(p.restart, RestartPolicy::OnFailure { max_restarts } if p.restarts < max_restarts);
            if may_restart && stopping.is_none() {
                p.restarts += 1;
                tracing::warn!(stage = %p.name, status = %text, restart = p.restarts, "stage died; restarting it");
                match start(&p.name, &p.program, &p.args, p.restarts) {
                    Ok(child) => {
                        p.child = child;
                        continue;
                    }
                    Err(e) => tracing::error!("{e}"),
                }
            }
            p.exit = Some(text.clone());
            if stopping.is_some() {
                continue;
            }
            tracing::error!(stage = %p.name, status = %text, restarts = p.restarts, "stage failed; stopping the run");
            end = RunEnd::Failed { stage: p.name.clone(), status: text };
            // Everyone drains: sources end their streams, stages whose
            // producer is gone stop when their input falls silent.
            for q in procs.iter().filter(|q| q.exit.is_none()) {
                crate::shutdown::terminate(q.child.id());
            }
            stopping = Some(Instant::now());
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    end
}

#[cfg(test)]
mod tests {
    use super::remove_matching;

    #[test]
    fn a_sweep_removes_a_dead_runs_files_and_leaves_a_live_nodes_empty_directory() {
        let root = tempfile::tempdir().unwrap();
        let dead = root.path().join("nodes/111");
        let live = root.path().join("nodes/222");
        std::fs::create_dir_all(&dead).unwrap();
        std::fs::create_dir_all(&live).unwrap();
        std::fs::write(dead.join("mp_dead_node.details"), "").unwrap();
        std::fs::write(root.path().join("nodes/mp_live_x.node_monitor"), "").unwrap();
        let removed = remove_matching(root.path(), &|name: &str| name.starts_with("mp_dead_"));
        assert_eq!(removed, 1);
        assert!(!dead.exists(), "the dead run's directory goes with its files");
        assert!(live.exists(), "a live node's directory, empty while it is made, stays");
        assert!(root.path().join("nodes/mp_live_x.node_monitor").exists());
    }
}
