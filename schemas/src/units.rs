//! The units fields are recorded in, as multiples of the nT used inside.

/// One unit of each name, in nT.
pub const FIELD_UNITS: [(&str, f64); 6] =
    [("nT", 1.0), ("µT", 1e3), ("uT", 1e3), ("mG", 1e2), ("gauss", 1e5), ("T", 1e9)];

/// nT in one `unit` (`gauss`, `G`, `mG`, `µT`, `uT`, `T`, `nT`), or `None`.
pub fn nt_per(unit: &str) -> Option<f64> {
    let unit = if unit == "G" { "gauss" } else { unit };
    FIELD_UNITS.iter().find(|(name, _)| *name == unit).map(|(_, nt)| *nt)
}
