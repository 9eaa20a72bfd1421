//! The run's environment: where a run keeps its processes' state, what a
//! launcher tells a process it starts, and the exit codes that come back.
//! A leaf: every module may read it, it reads none.

use std::path::{Path, PathBuf};

/// Where the stage reports and progress files of a run are.
pub fn status_dir(run_dir: &Path) -> PathBuf {
    run_dir.join(".magpipe")
}

/// How a process that ended well is reported (the manifest's `exit`).
pub const EXIT_OK: &str = "exit status 0";

/// Exit status of a stage that panicked on a frame (policy `stop`): it is
/// not restarted, since it would panic on the same frame again.
pub const EXIT_PANICKED: i32 = 70;

/// Set for a restarted stage process: it cleans up after its dead predecessor.
pub const RESTART_ENV: &str = "MAGPIPE_RESTARTED";

/// Which restart of its stage this process is (0: the first process).
pub fn restart_number() -> u32 {
    std::env::var(RESTART_ENV).ok().and_then(|v| v.parse().ok()).unwrap_or(0)
}
