//! Clean shutdown on SIGINT and SIGTERM.
//!
//! A stage process turns both signals into a flag instead of dying: a source
//! stops producing and ends its streams, and the end of stream travels down
//! the chain, so every stage finishes and every recorder closes its part.
//! The launcher starts its children in their own process group, so a
//! terminal's Ctrl-C reaches only the launcher, which then signals the
//! sources.

use std::sync::Arc;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();

/// Installs the handlers (once per process); later calls are no-ops.
pub fn install() {
    FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            if let Err(e) = signal_hook::flag::register(sig, flag.clone()) {
                tracing::warn!(signal = sig, error = %e, "cannot handle the signal; it will end the process");
            }
        }
        flag
    });
}

/// Whether SIGINT or SIGTERM has arrived since [`install`].
pub fn requested() -> bool {
    FLAG.get().is_some_and(|f| f.load(Ordering::Relaxed))
}

/// Asks process `pid` to shut down cleanly.
pub fn terminate(pid: u32) {
    // SAFETY: kill(2) with a pid we spawned and a valid signal number has no memory effects.
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGTERM);
    }
}
