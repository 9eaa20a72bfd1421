//! WGS84 latitude and longitude onto the Universal Transverse Mercator grid
//! (docs/method.md §10, eq. 30): Krüger's series in the third flattening,
//! to its fourth power (well under a millimetre across a zone).

/// A UTM zone: its number and hemisphere.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Zone {
    pub number: u8,
    pub north: bool,
}

impl Zone {
    /// The zone of a longitude (the standard 6° zones; the Norway and
    /// Svalbard exceptions are not made).
    pub fn of(lat_deg: f64, lon_deg: f64) -> Self {
        let number = (((lon_deg + 180.0) / 6.0).floor() as i64).rem_euclid(60) as u8 + 1;
        Self { number, north: lat_deg >= 0.0 }
    }

    /// Its EPSG code: WGS 84 / UTM zone N (326NN north, 327NN south).
    pub fn epsg(&self) -> u16 {
        (if self.north { 32600 } else { 32700 }) + u16::from(self.number)
    }

    fn central_meridian_rad(&self) -> f64 {
        (f64::from(self.number) * 6.0 - 183.0).to_radians()
    }

    /// Easting and northing, m, of a point in this zone (eq. 30).
    pub fn project(&self, lat_deg: f64, lon_deg: f64) -> [f64; 2] {
        const A: f64 = 6_378_137.0;
        const F: f64 = 1.0 / 298.257_223_563;
        const K0: f64 = 0.9996;
        let n = F / (2.0 - F);
        let (n2, n3, n4) = (n * n, n * n * n, n * n * n * n);
        let rectifying = A / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0);
        let alpha = [
            n / 2.0 - 2.0 * n2 / 3.0 + 5.0 * n3 / 16.0 + 41.0 * n4 / 180.0,
            13.0 * n2 / 48.0 - 3.0 * n3 / 5.0 + 557.0 * n4 / 1440.0,
            61.0 * n3 / 240.0 - 103.0 * n4 / 140.0,
            49_561.0 * n4 / 161_280.0,
        ];
        let e = 2.0 * n.sqrt() / (1.0 + n);
        let phi = lat_deg.to_radians();
        let dlon = lon_deg.to_radians() - self.central_meridian_rad();
        // The conformal latitude's tangent.
        let t = (phi.sin().atanh() - e * (e * phi.sin()).atanh()).sinh();
        let xi = t.atan2(dlon.cos());
        let eta = (dlon.sin() / (1.0 + t * t).sqrt()).atanh();
        let (mut x, mut y) = (eta, xi);
        for (j, a) in alpha.iter().enumerate() {
            let k = 2.0 * (j + 1) as f64;
            x += a * (k * xi).cos() * (k * eta).sinh();
            y += a * (k * xi).sin() * (k * eta).cosh();
        }
        let false_northing = if self.north { 0.0 } else { 10_000_000.0 };
        [500_000.0 + K0 * rectifying * x, false_northing + K0 * rectifying * y]
    }
}

#[cfg(test)]
mod tests {
    use super::Zone;

    #[test]
    fn the_zone_origin_and_the_scale_on_the_central_meridian() {
        let z = Zone::of(0.0, 3.0);
        assert_eq!((z.number, z.north, z.epsg()), (31, true, 32631));
        let [e, n] = z.project(0.0, 3.0);
        assert!((e - 500_000.0).abs() < 1e-6 && n.abs() < 1e-6, "{e} {n}");
        // On the central meridian the northing is 0.9996 × the meridian arc
        // (10 001 965.729 m from the equator to the pole on WGS84).
        let [e, n] = z.project(89.999_999_999, 3.0);
        assert!((e - 500_000.0).abs() < 1e-3);
        assert!((n - 0.9996 * 10_001_965.729).abs() < 0.01, "{n}");
        assert_eq!(Zone::of(-33.9, 18.4).epsg(), 32734);
        assert_eq!(Zone::of(55.75, 37.62).epsg(), 32637);
        assert_eq!(Zone::of(10.0, 180.0).number, 1);
    }

    /// Against the grid's own definition: the scale factor there is
    /// `k0 (1 + (Δλ cos φ)² (1 + η²)/2 + …)`, from finite differences of the map.
    #[test]
    fn the_scale_off_the_central_meridian_is_the_conformal_one() {
        let z = Zone::of(55.75, 37.62);
        let (lat, lon) = (55.75_f64, 37.62_f64);
        let h = 1e-5;
        let [e0, n0] = z.project(lat, lon);
        let [e1, n1] = z.project(lat, lon + h);
        let along_m = ((e1 - e0).powi(2) + (n1 - n0).powi(2)).sqrt();
        // A degree of longitude on the ellipsoid: N cos φ per radian.
        let e2 = 6.694_379_990_14e-3;
        let nu = 6_378_137.0 / (1.0 - e2 * lat.to_radians().sin().powi(2)).sqrt();
        let ground_m = nu * lat.to_radians().cos() * h.to_radians();
        let dl = (lon - 39.0_f64).to_radians() * lat.to_radians().cos();
        let eta2 = e2 / (1.0 - e2) * lat.to_radians().cos().powi(2);
        let k = 0.9996 * (1.0 + dl * dl * (1.0 + eta2) / 2.0);
        assert!((along_m / ground_m - k).abs() < 2e-8, "{} against {k}", along_m / ground_m);
    }
}
