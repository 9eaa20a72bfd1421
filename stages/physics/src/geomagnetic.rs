//! The main geomagnetic field from the World Magnetic Model (the bundled
//! models cover 2020–2030): for a simulated site, and as the reference
//! magnitude of a pre-calibration without a scalar sensor.

use nalgebra::Vector3;
use world_magnetic_model::GeomagneticField;
use world_magnetic_model::time::{Date, Month};
use world_magnetic_model::uom::si::angle::degree;
use world_magnetic_model::uom::si::f32::{Angle, Length};
use world_magnetic_model::uom::si::length::meter;
use world_magnetic_model::uom::si::magnetic_flux_density::nanotesla;

/// A site and a date.
#[derive(Debug, Clone, PartialEq)]
pub struct Site {
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    pub altitude_m: f64,
    /// `YYYY-MM-DD`.
    pub date: String,
}

/// The WMM field at `site`, north/east/down, nT. The error says what is
/// wrong in words (a bad date, a date outside the model's span).
pub fn wmm_ned_nt(site: &Site) -> Result<Vector3<f64>, String> {
    let date = parse_date(&site.date).ok_or_else(|| format!("date `{}` is not a valid YYYY-MM-DD date", site.date))?;
    let field = GeomagneticField::new(
        Length::new::<meter>(site.altitude_m as f32),
        Angle::new::<degree>(site.latitude_deg as f32),
        Angle::new::<degree>(site.longitude_deg as f32),
        date,
    )
    .map_err(|e| format!("World Magnetic Model: {e:?} (the bundled models cover 2020–2030)"))?;
    Ok(Vector3::new(
        f64::from(field.x().get::<nanotesla>()),
        f64::from(field.y().get::<nanotesla>()),
        f64::from(field.z().get::<nanotesla>()),
    ))
}

fn parse_date(s: &str) -> Option<Date> {
    let mut it = s.trim().split('-');
    let y: i32 = it.next()?.parse().ok()?;
    let m: u8 = it.next()?.parse().ok()?;
    let d: u8 = it.next()?.parse().ok()?;
    if it.next().is_some() {
        return None;
    }
    Date::from_calendar_date(y, Month::try_from(m).ok()?, d).ok()
}
