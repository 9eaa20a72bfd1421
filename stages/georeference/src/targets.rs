//! Targets in the world frame, merged across passes (docs/method.md §9
//! eq. 22): each pass's solution turned into NED at its frame's pose; the
//! solutions of one source, seen from several lines, combined into one
//! target by their inverse covariances.

use magpipe_schemas::TargetFrame;
use nalgebra::{Matrix3, Vector3};

use crate::geodesy::LocalFrame;
use crate::{Mounting, NavSample};

/// One pass's solution in NED.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldSolution {
    /// `seq` of the pass's strongest frame.
    pub seq: u64,
    pub t_s: f64,
    /// From the local origin, NED, m, and its covariance, m².
    pub position_ned_m: Vector3<f64>,
    pub position_cov_m2: Matrix3<f64>,
    pub moment_ned_am2: Vector3<f64>,
}

/// The solution of `t` at the pose `nav` of its frame: the array centre
/// plus the target's offset, both turned into NED (the locator's σ are
/// per axis of the array, taken as independent).
pub fn to_world(t: &TargetFrame, nav: &NavSample, mounting: &Mounting) -> WorldSolution {
    let r_platform = nav.attitude.to_rotation_matrix();
    let m = (r_platform * mounting.boresight).into_inner();
    let centre = nav.position_ned_m + r_platform * mounting.lever_m;
    let cov = Matrix3::from_diagonal(&Vector3::from(t.position_sigma_m).map(|s| s * s));
    WorldSolution {
        seq: t.seq,
        t_s: t.t_s,
        position_ned_m: centre + m * Vector3::from(t.position_m),
        position_cov_m2: m * cov * m.transpose(),
        moment_ned_am2: m * Vector3::from(t.moment_am2),
    }
}

/// Several passes' solutions of one source.
#[derive(Debug, Clone, PartialEq)]
pub struct MergedTarget {
    pub position_ned_m: Vector3<f64>,
    /// Of the combination, m², widened by `chi2_per_dof` when above 1.
    pub position_cov_m2: Matrix3<f64>,
    pub moment_ned_am2: Vector3<f64>,
    /// `seq` of each pass's solution, in time order.
    pub passes: Vec<u64>,
    /// `χ²` of the passes' positions about the combined one over its
    /// degrees of freedom (3 per pass beyond the first): near 1 when they
    /// agree as their σ say; large for a source a dipole does not describe.
    pub chi2_per_dof: f64,
}

/// How far apart (in m) two solutions may lie and still be one source,
/// beyond their σ: a pass's own solution is biased by the field it did not
/// see, more than its σ, within a fraction of the distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MergeConfig {
    /// Mahalanobis distance, in σ of the difference.
    pub gate_sigma: f64,
    /// Added to the difference's σ per axis: the passes' model error, m.
    pub floor_m: f64,
}

impl Default for MergeConfig {
    fn default() -> Self {
        Self { gate_sigma: 4.0, floor_m: 0.5 }
    }
}

/// Merges `solutions` (eq. 22): best-determined first, each joins the
/// nearest target within the gate or starts one; a target's position is the
/// inverse-covariance mean of its passes, its covariance their combination.
pub fn merge(solutions: &[WorldSolution], cfg: &MergeConfig) -> Vec<MergedTarget> {
    let mut order: Vec<&WorldSolution> = solutions.iter().collect();
    order.sort_by(|a, b| a.position_cov_m2.trace().total_cmp(&b.position_cov_m2.trace()));
    let mut groups: Vec<Vec<&WorldSolution>> = Vec::new();
    for s in order {
        let floor = Matrix3::identity() * cfg.floor_m.powi(2);
        let nearest = groups
            .iter()
            .enumerate()
            .filter_map(|(i, g)| {
                let m = combine(g);
                let d = s.position_ned_m - m.position_ned_m;
                let c = s.position_cov_m2 + m.position_cov_m2 + floor;
                let d2 = (d.transpose() * c.try_inverse()? * d)[(0, 0)];
                (d2 <= cfg.gate_sigma.powi(2)).then_some((i, d2))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match nearest {
            Some((i, _)) => groups[i].push(s),
            None => groups.push(vec![s]),
        }
    }
    groups.iter().map(|g| combine(g)).collect()
}

fn combine(passes: &[&WorldSolution]) -> MergedTarget {
    let (mut info, mut info_x, mut moment) = (Matrix3::zeros(), Vector3::zeros(), Vector3::zeros());
    for p in passes {
        let i = p.position_cov_m2.try_inverse().unwrap_or_else(Matrix3::zeros);
        info += i;
        info_x += i * p.position_ned_m;
        moment += p.moment_ned_am2 / passes.len() as f64;
    }
    let cov = info.try_inverse().unwrap_or_else(|| Matrix3::identity() * f64::INFINITY);
    let x = cov * info_x;
    let chi2: f64 = passes
        .iter()
        .filter_map(|p| {
            let d = p.position_ned_m - x;
            Some((d.transpose() * p.position_cov_m2.try_inverse()? * d)[(0, 0)])
        })
        .sum();
    let dof = 3.0 * (passes.len() as f64 - 1.0);
    let chi2_per_dof = if dof > 0.0 { chi2 / dof } else { f64::NAN };
    // Passes that scatter more than their σ say (each locator solution is
    // biased by the field its line did not see) widen the combination by
    // the excess, as the whole-turn fit does.
    let cov = if chi2_per_dof > 1.0 { cov * chi2_per_dof } else { cov };
    let mut seqs: Vec<(f64, u64)> = passes.iter().map(|p| (p.t_s, p.seq)).collect();
    seqs.sort_by(|a, b| a.0.total_cmp(&b.0));
    MergedTarget {
        position_ned_m: x,
        position_cov_m2: cov,
        moment_ned_am2: moment,
        passes: seqs.into_iter().map(|s| s.1).collect(),
        chi2_per_dof,
    }
}

/// The targets as a GeoJSON `FeatureCollection` (RFC 7946: WGS84
/// longitude, latitude, height), for a GIS: each a `Point` with its NED
/// position and σ from the local origin, moment, passes and `χ²/dof` as
/// properties.
pub fn geojson(targets: &[MergedTarget], frame: &LocalFrame) -> serde_json::Value {
    let features: Vec<serde_json::Value> = targets
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let g = frame.geodetic_of(&t.position_ned_m);
            let sigma = t.position_cov_m2.diagonal().map(f64::sqrt);
            serde_json::json!({
                "type": "Feature",
                "geometry": {
                    "type": "Point",
                    "coordinates": [g.lon_rad.to_degrees(), g.lat_rad.to_degrees(), g.height_m],
                },
                "properties": {
                    "target": i + 1,
                    "north_m": t.position_ned_m.x,
                    "east_m": t.position_ned_m.y,
                    "down_m": t.position_ned_m.z,
                    "sigma_north_m": sigma.x,
                    "sigma_east_m": sigma.y,
                    "sigma_down_m": sigma.z,
                    "moment_am2": t.moment_ned_am2.norm(),
                    "moment_ned_am2": [t.moment_ned_am2.x, t.moment_ned_am2.y, t.moment_ned_am2.z],
                    "passes_seq": t.passes,
                    "chi2_per_dof": if t.chi2_per_dof.is_finite() { serde_json::json!(t.chi2_per_dof) } else { serde_json::Value::Null },
                },
            })
        })
        .collect();
    serde_json::json!({ "type": "FeatureCollection", "features": features })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn solution(seq: u64, at: [f64; 3], sigma_m: f64) -> WorldSolution {
        WorldSolution {
            seq,
            t_s: seq as f64,
            position_ned_m: Vector3::from(at),
            position_cov_m2: Matrix3::identity() * sigma_m * sigma_m,
            moment_ned_am2: Vector3::new(1.0, 0.0, 0.0),
        }
    }

    #[test]
    fn two_sources_three_metres_apart_stay_two_targets_and_each_combines_its_passes() {
        let s = [
            solution(1, [0.0, 0.0, 2.0], 0.1),
            solution(2, [0.1, -0.05, 2.1], 0.2),
            solution(3, [3.0, 0.0, 2.0], 0.1),
            solution(4, [-0.1, 0.05, 1.9], 0.2),
            solution(5, [3.05, 0.1, 2.05], 0.1),
        ];
        let mut m = merge(&s, &MergeConfig::default());
        m.sort_by(|a, b| a.position_ned_m.x.total_cmp(&b.position_ned_m.x));
        assert_eq!(m.len(), 2);
        assert_eq!(m[0].passes, vec![1, 2, 4]);
        assert_eq!(m[1].passes, vec![3, 5]);
        // Inverse-variance weights 100, 25, 25: x = (0 + 2.5 − 2.5)/150 = 0.
        assert!(m[0].position_ned_m.x.abs() < 1e-12 && (m[0].position_ned_m.z - 2.0).abs() < 1e-12);
        // Two passes of σ 0.1 m that differ by (0.05, 0.1, 0.05) m: χ² 0.75
        // over 3 dof, under 1, so σ is the plain combination 0.1/√2.
        assert!((m[1].position_cov_m2[(0, 0)].sqrt() - 0.1 / 2f64.sqrt()).abs() < 1e-12);
        // On a map: 3 m east of a point at 55.75° N, 150 m up, is 3/((N + h) cos φ) of longitude.
        use crate::geodesy::{Geodetic, LocalFrame};
        let frame = LocalFrame::new(Geodetic::from_deg(55.75, 37.62, 150.0));
        let mut east = m[0].clone();
        east.position_ned_m = Vector3::new(0.0, 3.0, 0.0);
        let g = geojson(&[m[0].clone(), east], &frame);
        let c = &g["features"][1]["geometry"]["coordinates"];
        let e2 = 0.006_694_379_990_14_f64;
        let n_m = 6_378_137.0 / (1.0 - e2 * 55.75f64.to_radians().sin().powi(2)).sqrt();
        let dlon_deg = (3.0 / ((n_m + 150.0) * 55.75f64.to_radians().cos())).to_degrees();
        assert!((c[0].as_f64().unwrap() - 37.62 - dlon_deg).abs() < 1e-9, "{c}");
        assert!((c[1].as_f64().unwrap() - 55.75).abs() < 1e-6 && (c[2].as_f64().unwrap() - 150.0).abs() < 1e-3);
        assert_eq!(g["features"][0]["properties"]["passes_seq"], serde_json::json!([1, 2, 4]));
    }
}
