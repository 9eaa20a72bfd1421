//! Line sources (docs/method.md §9 eqs. 25–26): a pipe or cable as a
//! straight line carrying a current `I` (A) and a magnetic moment per unit
//! length `λ` (A·m²/m = A·m: a steel pipe's induced plus remanent
//! magnetisation times its cross-section).
//!
//! With `ρ` the perpendicular from the line to the point and `û` the line's
//! direction:
//!
//! * an infinite current (eq. 25): `B = (μ0/2π) I (û × ρ) / ρ²`, falling as
//!   1/ρ;
//! * an infinite magnetised line (eq. 26): `B = (μ0/2π) (2(λ·ρ̂)ρ̂ − λ⊥) / ρ²`
//!   for the part `λ⊥` of `λ` across the line (the part along it makes no
//!   field outside), falling as 1/ρ²: the field of a 2-D dipole;
//! * a segment of either ([`Segment::field_nt`]): Biot–Savart, and the
//!   dipoles of a line integrated in closed form between its ends — the
//!   twin's pipes, with bends and ends.

use nalgebra::Vector3;

use crate::dipole::MU0_OVER_4PI_NT_M3_PER_AM2;

/// The field at `x` of a current `current_a` along the infinite line through
/// `point` in the unit direction `direction` (eq. 25).
pub fn line_current_field_nt(
    x: &Vector3<f64>,
    point: &Vector3<f64>,
    direction: &Vector3<f64>,
    current_a: f64,
) -> Vector3<f64> {
    let rho = perpendicular(x, point, direction);
    // μ0/2π = 2 × μ0/4π.
    direction.cross(&rho) * (2.0 * MU0_OVER_4PI_NT_M3_PER_AM2 * current_a / rho.norm_squared())
}

/// The field at `x` of the infinite line through `point` in the unit
/// direction `direction` with moment per length `moment_am` (eq. 26).
pub fn magnetised_line_field_nt(
    x: &Vector3<f64>,
    point: &Vector3<f64>,
    direction: &Vector3<f64>,
    moment_am: &Vector3<f64>,
) -> Vector3<f64> {
    let rho = perpendicular(x, point, direction);
    let q = rho.norm_squared();
    let across = moment_am - direction * direction.dot(moment_am);
    (rho * (2.0 * across.dot(&rho) / q) - across) * (2.0 * MU0_OVER_4PI_NT_M3_PER_AM2 / q)
}

fn perpendicular(x: &Vector3<f64>, point: &Vector3<f64>, direction: &Vector3<f64>) -> Vector3<f64> {
    let r = x - point;
    r - direction * direction.dot(&r)
}

/// A straight piece of pipe or cable from `a` to `b`, carrying `current_a`
/// from `a` towards `b` and magnetised with `moment_am` per metre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    pub a: Vector3<f64>,
    pub b: Vector3<f64>,
    pub current_a: f64,
    pub moment_am: Vector3<f64>,
}

impl Segment {
    /// The field at `x`, nT. With `r(τ) = ρ − τû` from the line's point
    /// at `τ` (from the foot of `x`) to `x`:
    /// `B_I = (μ0 I/4π) (û × ρ) [τ/(ρ²√(ρ²+τ²))]` and
    /// `B_λ = (μ0/4π) ∫ (3(λ·r)r/r⁵ − λ/r³) dτ` between the ends, whose
    /// four integrals have closed forms.
    pub fn field_nt(&self, x: &Vector3<f64>) -> Vector3<f64> {
        let d = self.b - self.a;
        let length = d.norm();
        if length == 0.0 {
            return Vector3::zeros();
        }
        let u = d / length;
        let along = u.dot(&(x - self.a));
        let rho = (x - self.a) - u * along;
        let q = rho.norm_squared();
        if q == 0.0 {
            return Vector3::repeat(f64::NAN);
        }
        let (ta, tb) = (-along, length - along);
        let s = |t: f64| (q + t * t).sqrt();
        let k0 = |t: f64| t / (q * s(t));
        let j0 = |t: f64| t * (2.0 * t * t + 3.0 * q) / (3.0 * q * q * s(t).powi(3));
        let j1 = |t: f64| -1.0 / (3.0 * s(t).powi(3));
        let j2 = |t: f64| t.powi(3) / (3.0 * q * s(t).powi(3));
        let between = |f: &dyn Fn(f64) -> f64| f(tb) - f(ta);
        let (k0, j0, j1, j2) = (between(&k0), between(&j0), between(&j1), between(&j2));
        let current = u.cross(&rho) * (self.current_a * k0);
        let (m, m_rho, m_u) = (self.moment_am, self.moment_am.dot(&rho), self.moment_am.dot(&u));
        let moment = (rho * (m_rho * j0) - (u * m_rho + rho * m_u) * j1 + u * (m_u * j2)) * 3.0 - m * k0;
        (current + moment) * MU0_OVER_4PI_NT_M3_PER_AM2
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dipole;

    #[test]
    fn a_line_current_gives_the_textbook_field_and_ampere_s_circulation() {
        // 1 A at 1 m: μ0 I / 2π r = 200 nT, circling the line by the right-hand rule.
        let b = line_current_field_nt(&Vector3::new(0.0, 1.0, 5.0), &Vector3::zeros(), &Vector3::z(), 1.0);
        assert!((b - Vector3::new(-200.0, 0.0, 0.0)).norm() < 1e-9, "{b}");
        // Ampère: around any loop enclosing the line, ∮ B·dl = μ0 I
        // (400π nT·m per A), here a circle off-centre on a tilted line.
        let (point, dir, current) = (Vector3::new(0.2, -0.1, 0.0), Vector3::new(0.3, 0.1, 1.0).normalize(), 2.5);
        let (n, radius, centre) = (4000, 1.0, Vector3::new(0.5, 0.3, 0.0));
        let circulation: f64 = (0..n)
            .map(|k| {
                let th = 2.0 * std::f64::consts::PI * (k as f64 + 0.5) / n as f64;
                let x = centre + Vector3::new(th.cos(), th.sin(), 0.0) * radius;
                let dl = Vector3::new(-th.sin(), th.cos(), 0.0) * (2.0 * std::f64::consts::PI * radius / n as f64);
                line_current_field_nt(&x, &point, &dir, current).dot(&dl)
            })
            .sum();
        let want = 400.0 * std::f64::consts::PI * current;
        assert!((circulation - want).abs() < 1e-6 * want, "{circulation} vs {want}");
    }

    /// Independent truth: the segment's field summed from point sources —
    /// current elements by Biot–Savart, dipoles of `λ ds` — at 20 000
    /// midpoints.
    fn summed(seg: &Segment, x: &Vector3<f64>) -> Vector3<f64> {
        let n = 20_000;
        let d = seg.b - seg.a;
        let ds = d.norm() / n as f64;
        let u = d.normalize();
        (0..n)
            .map(|k| {
                let p = seg.a + d * ((k as f64 + 0.5) / n as f64);
                let r = x - p;
                let biot = u.cross(&r) * (MU0_OVER_4PI_NT_M3_PER_AM2 * seg.current_a * ds / r.norm().powi(3));
                biot + dipole::field_nt(&r, &(seg.moment_am * ds))
            })
            .sum()
    }

    #[test]
    fn a_segment_is_the_sum_of_its_current_elements_and_dipoles_and_a_long_one_is_the_infinite_line() {
        let seg = Segment {
            a: Vector3::new(-1.0, 0.5, 1.0),
            b: Vector3::new(3.0, -1.0, 1.4),
            current_a: 0.7,
            moment_am: Vector3::new(0.3, -0.8, 0.5),
        };
        for x in [Vector3::new(0.0, 0.0, -0.5), Vector3::new(4.0, 1.0, -1.0), Vector3::new(-3.0, -2.0, 0.2)] {
            let (closed, sum) = (seg.field_nt(&x), summed(&seg, &x));
            assert!((closed - sum).norm() < 1e-5 * sum.norm(), "at {x}: {closed} vs {sum}");
        }
        // ±2 km: the infinite line to 1e-6 at 1.2 m.
        let (u, p) = (Vector3::new(0.2, 0.9, 0.0).normalize(), Vector3::new(1.0, 2.0, 1.0));
        let long =
            Segment { a: p - u * 2000.0, b: p + u * 2000.0, current_a: 0.5, moment_am: Vector3::new(1.0, 0.4, -2.0) };
        let x = Vector3::new(0.3, 1.9, -0.2);
        let infinite = line_current_field_nt(&x, &p, &u, 0.5) + magnetised_line_field_nt(&x, &p, &u, &long.moment_am);
        assert!((long.field_nt(&x) - infinite).norm() < 1e-6 * infinite.norm(), "{} vs {infinite}", long.field_nt(&x));
        // Along the line, the moment makes no field outside.
        let axial = magnetised_line_field_nt(&x, &p, &u, &(u * 3.0));
        assert!(axial.norm() < 1e-12 * long.field_nt(&x).norm(), "{axial}");
        // 1 A·m per m across, 1 m away along it: (μ0/2π)(2λ − λ)/ρ² = 200 nT.
        let on_axis =
            magnetised_line_field_nt(&Vector3::new(0.0, 0.0, 1.0), &Vector3::zeros(), &Vector3::x(), &Vector3::z());
        assert!((on_axis - Vector3::new(0.0, 0.0, 200.0)).norm() < 1e-9, "{on_axis}");
    }
}
