//! Streams between hosts over Zenoh (docs/engine.md, "Across hosts").
//!
//! Two stage kinds carry any stream, lossless, from one host's run to
//! another's: [`publish`] (`zenoh-publish`) reads a local stream and
//! publishes its batches; [`subscribe`] (`zenoh-subscribe`) makes the same
//! stream, frame for frame, on the other host. `magpipe run --host NAME`
//! inserts them for every stream that crosses hosts
//! ([`magpipe_pipeline::config::Pipeline::on_host`]); they can also be
//! written in a pipeline by hand.
//!
//! Zenoh's reliable mode delivers in order while a link lasts; a link that
//! drops loses what was in flight. Each message carries its place in the
//! stream, so the subscriber sees a gap (or, with heartbeats, a silent
//! tail), asks the publisher's replay queryable for what it missed, skips
//! what it has twice, and acknowledges what it holds; the publisher keeps
//! its last `replay_frames` frames for that and ends only when every
//! subscriber host has confirmed the end. A subscriber further behind than
//! that fails, naming the frames.

pub mod publish;
pub mod subscribe;
pub mod wire;

use std::time::Duration;

use serde::Deserialize;

pub use publish::PUBLISH;
pub use subscribe::SUBSCRIBE;

/// How a bridge joins the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Straight to the other host: the publisher listens on `endpoint`,
    /// the subscriber connects to it.
    #[default]
    Peer,
    /// Through a router at `endpoint`, which both connect to.
    Client,
}

/// The keys of one stream: `KEY/data`, `KEY/replay`, `KEY/ack/HOST`.
pub(crate) fn data_key(key: &str) -> String {
    format!("{key}/data")
}
pub(crate) fn replay_key(key: &str) -> String {
    format!("{key}/replay")
}
pub(crate) fn ack_key(key: &str, host: &str) -> String {
    format!("{key}/ack/{host}")
}

/// How a publisher's refusal of a replay begins, telling it from Zenoh's
/// own errors (a query that timed out), after which the subscriber asks again.
pub(crate) const REFUSED: &str = "refused: ";

/// How often a publisher says how far it is, so that a subscriber sees a
/// silent gap at the end, and how often a subscriber acknowledges.
pub(crate) const HEARTBEAT: Duration = Duration::from_millis(200);

#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error("zenoh endpoint `{endpoint}`: {message}")]
    Config { endpoint: String, message: String },
    #[error("opening the zenoh session ({what} {endpoint}): {message}")]
    Open { what: &'static str, endpoint: String, message: String },
}

/// A session that listens on `endpoint` (a peer publisher), or connects
/// to it (a subscriber, or anything through a router), retrying for as
/// long as it takes: the other host may start later or come back.
pub fn open_session(mode: Mode, endpoint: &str, listen: bool) -> Result<zenoh::Session, BridgeError> {
    use zenoh::Wait;
    let mut c = zenoh::Config::default();
    let json = |v: &str| format!("{v:?}");
    let set = |c: &mut zenoh::Config, key: &str, value: &str| set_key(c, endpoint, key, value);
    set(&mut c, "mode", &json(if mode == Mode::Client { "client" } else { "peer" }))?;
    // Only the endpoints named: no multicast discovery of other runs.
    set(&mut c, "scouting/multicast/enabled", "false")?;
    let endpoints = format!("[{}]", json(endpoint));
    if listen && mode == Mode::Peer {
        set(&mut c, "listen/endpoints", &endpoints)?;
    } else {
        // A subscriber listens nowhere: it connects.
        set(&mut c, "listen/endpoints", "[]")?;
        set(&mut c, "connect/endpoints", &endpoints)?;
        set(&mut c, "connect/timeout_ms", "-1")?;
        set(&mut c, "connect/exit_on_failure", "false")?;
        set(&mut c, "connect/retry", "{ period_init_ms: 100, period_max_ms: 500, period_increase_factor: 2 }")?;
    }
    // A link that stops answering is declared dead within a second.
    set(&mut c, "transport/link/tx/lease", "1000")?;
    let what = if listen && mode == Mode::Peer { "listening on" } else { "connecting to" };
    zenoh::open(c).wait().map_err(|e| BridgeError::Open { what, endpoint: endpoint.into(), message: e.to_string() })
}

/// One key of a session's configuration for `endpoint`.
fn set_key(c: &mut zenoh::Config, endpoint: &str, key: &str, value: &str) -> Result<(), BridgeError> {
    c.insert_json5(key, value)
        .map_err(|e| BridgeError::Config { endpoint: endpoint.into(), message: format!("{key} = {value}: {e}") })
}

/// A Zenoh router on `endpoint` until the process is stopped
/// (`magpipe zenoh-router`): for hosts that do not reach each other
/// directly, and for tests that cut the link by stopping it.
pub fn run_router(endpoint: &str) -> Result<(), BridgeError> {
    use zenoh::Wait;
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, key: &str, value: &str| set_key(c, endpoint, key, value);
    set(&mut c, "mode", "\"router\"")?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "listen/endpoints", &format!("[{endpoint:?}]"))?;
    set(&mut c, "transport/link/tx/lease", "1000")?;
    let _session = zenoh::open(c).wait().map_err(|e| BridgeError::Open {
        what: "listening on",
        endpoint: endpoint.into(),
        message: e.to_string(),
    })?;
    magpipe_pipeline::shutdown::install();
    while !magpipe_pipeline::shutdown::requested() {
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(())
}
