//! WGS84 positions and a local frame around a stated origin (docs/method.md
//! §9 eq. 20): geodetic → Earth-centred Earth-fixed → north-east-down at the
//! origin, and back. Exact on the ellipsoid, not a flat-Earth
//! approximation: a 10 km line keeps its millimetres.

use nalgebra::{Matrix3, Vector3};

/// WGS84 semi-major axis, m, and flattening.
const A_M: f64 = 6_378_137.0;
const F: f64 = 1.0 / 298.257_223_563;

/// A WGS84 position: latitude and longitude in radians, ellipsoidal height in m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geodetic {
    pub lat_rad: f64,
    pub lon_rad: f64,
    pub height_m: f64,
}

impl Geodetic {
    pub fn from_deg(lat_deg: f64, lon_deg: f64, height_m: f64) -> Self {
        Self { lat_rad: lat_deg.to_radians(), lon_rad: lon_deg.to_radians(), height_m }
    }

    /// Earth-centred, Earth-fixed, m.
    pub fn to_ecef(&self) -> Vector3<f64> {
        let e2 = F * (2.0 - F);
        let (sl, cl) = self.lat_rad.sin_cos();
        let (so, co) = self.lon_rad.sin_cos();
        let n = A_M / (1.0 - e2 * sl * sl).sqrt();
        Vector3::new(
            (n + self.height_m) * cl * co,
            (n + self.height_m) * cl * so,
            (n * (1.0 - e2) + self.height_m) * sl,
        )
    }

    /// From ECEF, m (Bowring's iteration, converged to well under a
    /// millimetre in three steps anywhere near the surface).
    pub fn from_ecef(x: &Vector3<f64>) -> Self {
        let e2 = F * (2.0 - F);
        let p = x.x.hypot(x.y);
        let lon_rad = x.y.atan2(x.x);
        let mut lat_rad = x.z.atan2(p * (1.0 - e2));
        let mut height_m = 0.0;
        for _ in 0..5 {
            let sl = lat_rad.sin();
            let n = A_M / (1.0 - e2 * sl * sl).sqrt();
            height_m = p / lat_rad.cos() - n;
            lat_rad = x.z.atan2(p * (1.0 - e2 * n / (n + height_m)));
        }
        Self { lat_rad, lon_rad, height_m }
    }

    /// The point `ned_m` from here for an offset of metres (a lever arm, a
    /// target from the array): through the radii of curvature here, whose
    /// error grows as `|ned_m|²/R`, a micrometre at 10 m.
    pub fn offset_by(&self, ned_m: &Vector3<f64>) -> Self {
        let [per_north, per_east] = self.rad_per_m();
        Self {
            lat_rad: self.lat_rad + ned_m.x * per_north,
            lon_rad: self.lon_rad + ned_m.y * per_east,
            height_m: self.height_m - ned_m.z,
        }
    }

    /// Radians of latitude per metre north and of longitude per metre
    /// east here (the meridian and prime-vertical radii of curvature).
    pub fn rad_per_m(&self) -> [f64; 2] {
        let e2 = F * (2.0 - F);
        let (sin, cos) = self.lat_rad.sin_cos();
        let w = 1.0 - e2 * sin * sin;
        let root = w.sqrt();
        let (meridian_m, prime_m) = (A_M * (1.0 - e2) / (w * root), A_M / root);
        [1.0 / (meridian_m + self.height_m), 1.0 / ((prime_m + self.height_m) * cos)]
    }

    /// Latitude, longitude in degrees, height in m.
    pub fn to_deg(&self) -> [f64; 3] {
        [self.lat_rad.to_degrees(), self.lon_rad.to_degrees(), self.height_m]
    }

    /// Rotation from ECEF axes to north-east-down axes here.
    pub fn ecef_to_ned(&self) -> Matrix3<f64> {
        let (sl, cl) = self.lat_rad.sin_cos();
        let (so, co) = self.lon_rad.sin_cos();
        Matrix3::new(-sl * co, -sl * so, cl, -so, co, 0.0, -cl * co, -cl * so, -sl)
    }
}

/// A local north-east-down frame with its origin on the ellipsoid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalFrame {
    pub origin: Geodetic,
    origin_ecef: Vector3<f64>,
    to_ned: Matrix3<f64>,
}

impl LocalFrame {
    pub fn new(origin: Geodetic) -> Self {
        Self { origin, origin_ecef: origin.to_ecef(), to_ned: origin.ecef_to_ned() }
    }

    /// North, east, down of `p` from the origin, m.
    pub fn ned_of(&self, p: &Geodetic) -> Vector3<f64> {
        self.to_ned * (p.to_ecef() - self.origin_ecef)
    }

    /// The position `ned_m` from the origin.
    pub fn geodetic_of(&self, ned_m: &Vector3<f64>) -> Geodetic {
        Geodetic::from_ecef(&(self.origin_ecef + self.to_ned.transpose() * ned_m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ecef_round_trips_and_matches_known_values() {
        // The equator at Greenwich: the semi-major axis; the pole: the semi-minor.
        let x = Geodetic::from_deg(0.0, 0.0, 0.0).to_ecef();
        assert!((x - Vector3::new(A_M, 0.0, 0.0)).norm() < 1e-6);
        let b_m = A_M * (1.0 - F);
        assert!((Geodetic::from_deg(90.0, 0.0, 0.0).to_ecef().z - b_m).abs() < 1e-6);
        for (lat, lon, h) in [(55.75, 37.62, 150.0), (-33.9, 151.2, -20.0), (89.9, -120.0, 3000.0)] {
            let g = Geodetic::from_deg(lat, lon, h);
            let back = Geodetic::from_ecef(&g.to_ecef());
            assert!((back.lat_rad - g.lat_rad).abs() < 1e-11 && (back.lon_rad - g.lon_rad).abs() < 1e-12);
            assert!((back.height_m - h).abs() < 1e-4, "{h} → {}", back.height_m);
        }
    }

    #[test]
    fn a_local_frame_has_north_east_down_axes_and_true_distances() {
        let o = Geodetic::from_deg(55.75, 37.62, 150.0);
        let f = LocalFrame::new(o);
        // One arc-second of latitude north: about 30.9 m at 55.75° (meridian radius).
        let north = f.ned_of(&Geodetic::from_deg(55.75 + 1.0 / 3600.0, 37.62, 150.0));
        assert!((north.x - 30.93).abs() < 0.02 && north.y.abs() < 1e-6 && north.z.abs() < 1e-3, "{north}");
        let up = f.ned_of(&Geodetic::from_deg(55.75, 37.62, 160.0));
        assert!((up - Vector3::new(0.0, 0.0, -10.0)).norm() < 1e-6, "{up}");
        let p = Vector3::new(1234.5, -987.6, 12.3);
        assert!((f.ned_of(&f.geodetic_of(&p)) - p).norm() < 1e-4);
        // A 10 m offset, in north-east-down there, through the radii lands
        // within a few micrometres of the exact point.
        let a = f.geodetic_of(&p);
        let d = Vector3::new(6.0, -7.0, 3.0);
        let got = LocalFrame::new(a).ned_of(&a.offset_by(&d));
        assert!((got - d).norm() < 2e-5, "{}", (got - d).norm());
    }
}
