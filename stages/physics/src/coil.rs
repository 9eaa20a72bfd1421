//! A finite source coil: a plane current loop, as a regular polygon of
//! straight segments (Biot–Savart, exact for the polygon). Used by the twin to
//! show where the point-dipole model of docs/method.md eq. (2) breaks down
//! (docs/method.md §8, conclusion 2).

use nalgebra::{Point3, Vector3};

use crate::dipole::MU0_OVER_4PI_NT_M3_PER_AM2;

/// A polygonal current loop whose magnetic moment equals `moment_am2`
/// (current × enclosed area, directed by the right-hand rule).
#[derive(Debug, Clone)]
pub struct CurrentLoop {
    vertices: Vec<Point3<f64>>,
    /// Current per unit moment magnitude, A per A·m² (1 / enclosed area).
    amps_per_am2: f64,
}

impl CurrentLoop {
    /// A loop of `radius_m` centred at `centre` with its axis along `axis`
    /// (need not be unit), drawn with `segments` sides (at least 3).
    pub fn new(centre: Point3<f64>, axis: Vector3<f64>, radius_m: f64, segments: usize) -> Self {
        let segments = segments.max(3);
        let n = axis.normalize();
        // Any unit vector not parallel to n seeds the in-plane basis.
        let seed = if n.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        let u = n.cross(&seed).normalize();
        let v = n.cross(&u);
        let vertices = (0..segments)
            .map(|k| {
                let th = 2.0 * std::f64::consts::PI * k as f64 / segments as f64;
                centre + (u * th.cos() + v * th.sin()) * radius_m
            })
            .collect();
        let area = 0.5 * segments as f64 * radius_m * radius_m * (2.0 * std::f64::consts::PI / segments as f64).sin();
        Self { vertices, amps_per_am2: 1.0 / area }
    }

    /// Field in nT at `x` for a moment magnitude `moment_am2` (signed: a
    /// negative value reverses the current).
    pub fn field_nt(&self, x: &Point3<f64>, moment_am2: f64) -> Vector3<f64> {
        let current = moment_am2 * self.amps_per_am2;
        let mut b = Vector3::zeros();
        let n = self.vertices.len();
        for k in 0..n {
            let r1 = self.vertices[k] - x;
            let r2 = self.vertices[(k + 1) % n] - x;
            let (l1, l2) = (r1.norm(), r2.norm());
            let denom = l1 * l2 * (l1 * l2 + r1.dot(&r2));
            if denom > 0.0 {
                b += r1.cross(&r2) * ((l1 + l2) / denom);
            }
        }
        b * (MU0_OVER_4PI_NT_M3_PER_AM2 * current)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dipole;

    #[test]
    fn on_axis_field_matches_circular_loop_closed_form() {
        // B_axis = μ0 I a² / (2 (a² + z²)^{3/2}); the 2000-gon is a circle to 1e-6.
        let (a, z, m) = (0.2, 0.35, 10.0);
        let coil = CurrentLoop::new(Point3::origin(), Vector3::z(), a, 2000);
        let b = coil.field_nt(&Point3::new(0.0, 0.0, z), m);
        let current = m / (std::f64::consts::PI * a * a);
        let want = 4e-7 * std::f64::consts::PI * current * a * a / (2.0 * (a * a + z * z).powf(1.5)) * 1e9;
        assert!((b.z - want).abs() < 1e-5 * want, "{} vs {want}", b.z);
        assert!(b.x.abs() < 1e-9 * want && b.y.abs() < 1e-9 * want);
    }

    #[test]
    fn far_field_tends_to_the_point_dipole() {
        let axis = Vector3::new(0.995, 0.09, -0.04);
        let coil = CurrentLoop::new(Point3::origin(), axis, 0.1, 64);
        let m = axis.normalize() * 100.0;
        let mut last = f64::INFINITY;
        for dist in [0.5, 1.0, 2.0, 4.0] {
            let x = Point3::new(0.3, 0.8, -0.2) * dist;
            let exact = coil.field_nt(&x, 100.0);
            let point = dipole::field_nt(&x.coords, &m);
            let rel = (exact - point).norm() / point.norm();
            // The first correction is of order (a/r)².
            assert!(rel < 2.0 * (0.1 / x.coords.norm()).powi(2), "rel {rel} at {dist}");
            assert!(rel < last);
            last = rel;
        }
    }
}
