//! Where frames come from: a live instrument or GNSS/INS ([`acquire`]) or a
//! recording ([`replay`]). Both are stage kinds of the engine.

use std::path::Path;

pub mod acquire;
pub mod replay;

/// States each column a raw-frame file lacked and what its rows got: every
/// reader of raw frames (`replay`, `magpipe precal`, `convert`, …) takes
/// the same optional columns (README, "The column contract") and says so.
pub fn log_defaulted(path: &Path, defaulted: &[magpipe_schemas::io::Defaulted]) {
    if !defaulted.is_empty() {
        let list: Vec<String> = defaulted.iter().map(ToString::to_string).collect();
        tracing::info!("{}: columns not in the file, defaulted: {}", path.display(), list.join(", "));
    }
}
