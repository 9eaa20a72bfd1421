//! A finite source coil.
//!
//! * [`CurrentLoop`]: a plane current loop as a regular polygon of straight
//!   segments (Biot–Savart, exact for the polygon). The twin's coil: it shows
//!   where the point-dipole model of docs/method.md eq. (2) breaks down
//!   (docs/method.md §8, conclusion 2).
//! * [`circular_loop_field_nt`]: a circular loop's field as its multipole
//!   series (docs/method.md eq. 2a), the model the base locator fits when the
//!   instrument file gives the coil's radius.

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

/// Field in nT at `r_m` (from the loop's centre) of a circular current loop
/// of `radius_m` whose moment (current × area, along the axis by the
/// right-hand rule) is `m_am2`: the exterior multipole series of
/// docs/method.md eq. (2a),
///
/// `B = μ0/4π Σ_l c_l [(l+1) P_l(u) e_r − P_l′(u) (e_M − u e_r)] / r^(l+2)`,
/// `u = e_r·e_M`, odd `l = 2j+1`, `c_l = |M| a^(2j) · 2 C(−3/2, j) / (l+1)`,
///
/// the potential whose axial field is the loop's closed form
/// `μ0 I a² / (2 (a² + z²)^(3/2))`. `l = 1` is the point dipole; the first
/// correction is `−¾ (a/r)²` of it. Summed until a term is below 1e-16 of
/// the dipole's; it converges outside the loop's sphere (`r > a`), and is
/// NaN inside it, where no sensor of a bench sits.
pub fn circular_loop_field_nt(r_m: &Vector3<f64>, m_am2: &Vector3<f64>, radius_m: f64) -> Vector3<f64> {
    let r = r_m.norm();
    let m = m_am2.norm();
    if radius_m == 0.0 || m == 0.0 {
        return crate::dipole::field_nt(r_m, m_am2);
    }
    if r <= radius_m {
        return Vector3::repeat(f64::NAN);
    }
    let (e_r, e_m) = (r_m / r, m_am2 / m);
    let u = e_r.dot(&e_m);
    let x = (radius_m / r).powi(2);
    // Legendre P_l(u) and P_l′(u) by recurrence, from l = 0 and 1.
    let (mut p_prev, mut p) = (1.0, u);
    let (mut dp_prev, mut dp) = (0.0, 1.0);
    let mut binom = 1.0; // C(−3/2, j)
    let mut scale = 1.0; // (a/r)^(2j)
    let mut b = Vector3::zeros();
    for j in 0..200 {
        let l = (2 * j + 1) as f64;
        let c = 2.0 * binom / (l + 1.0) * scale;
        let term = (e_r * ((l + 1.0) * p) - (e_m - e_r * u) * dp) * c;
        b += term;
        if term.norm() < 1e-16 * b.norm() {
            break;
        }
        // Two steps of the recurrences: l → l+1 → l+2.
        for k in [l, l + 1.0] {
            let next = ((2.0 * k + 1.0) * u * p - k * p_prev) / (k + 1.0);
            let dnext = dp_prev + (2.0 * k + 1.0) * p;
            (p_prev, p, dp_prev, dp) = (p, next, dp, dnext);
        }
        binom *= (-1.5 - j as f64) / (j as f64 + 1.0);
        scale *= x;
    }
    b * (MU0_OVER_4PI_NT_M3_PER_AM2 * m / (r * r * r))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dipole;

    #[test]
    fn the_circular_loop_series_is_biot_savart_of_a_circle() {
        let axis = Vector3::new(0.3, -0.5, 0.81);
        let a = 0.1;
        let coil = CurrentLoop::new(Point3::origin(), axis, a, 4000);
        let m = axis.normalize() * 100.0;
        let mut worst: f64 = 0.0;
        for (dir, dist) in [
            (Vector3::new(1.0, 0.2, -0.3), 0.25),
            (Vector3::new(-0.2, 1.0, 0.4), 0.5),
            (axis, 0.3),
            (-axis, 1.0),
            (Vector3::new(0.5, 0.5, -0.2), 2.5),
            (Vector3::new(0.9, -0.1, 0.05), 6.0),
        ] {
            let x = dir.normalize() * dist;
            let exact = coil.field_nt(&Point3::from(x), 100.0);
            let series = circular_loop_field_nt(&x, &m, a);
            let rel = (series - exact).norm() / exact.norm();
            worst = worst.max(rel);
            // Where the finite size shows (0.02–20 % of the field here).
            let point = dipole::field_nt(&x, &m);
            assert!((point - exact).norm() / exact.norm() > 1e-4, "at {dist} m the test would not see the coil");
        }
        assert!(worst < 1e-6, "series vs Biot–Savart: {worst:e}");
        assert!(circular_loop_field_nt(&(axis * 0.05), &m, a).x.is_nan(), "inside the loop's sphere");
        let x = Vector3::new(1.0, 2.0, -0.5);
        assert_eq!(circular_loop_field_nt(&x, &m, 0.0), dipole::field_nt(&x, &m));
    }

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
