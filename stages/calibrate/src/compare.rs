//! Every parameter of a calibration against the twin's truth, in units of
//! its reported σ.

use magpipe_physics::pose::equivalent_truth;
use magpipe_schemas::calibration::{BENCH_PARAMS, Calibration, POSE_PARAMS, PRECAL_PARAMS, ParamGroup, ParamStatus};

/// One compared parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// `s1.precal`, `s3.pose`, `bench`.
    pub group: String,
    pub name: String,
    pub truth: f64,
    pub estimate: f64,
    pub sigma: f64,
}

impl Row {
    pub fn error(&self) -> f64 {
        self.estimate - self.truth
    }
    /// Error in units of σ.
    pub fn z(&self) -> f64 {
        self.error() / self.sigma
    }
}

fn rows_of(group: &str, names: &[&str], est: &ParamGroup, truth: &dyn Fn(&str) -> Option<f64>) -> Vec<Row> {
    names
        .iter()
        .filter_map(|n| {
            let e = est.get(*n)?;
            let sigma = e.sigma.filter(|s| *s > 0.0)?;
            if e.status != ParamStatus::Estimated {
                return None;
            }
            Some(Row { group: group.into(), name: n.to_string(), truth: truth(n)?, estimate: e.value, sigma })
        })
        .collect()
}

/// Rows for every estimated parameter that has a true value. A pose whose
/// parameter set describes the rotation through cross-angles is compared
/// with the truth expressed in the same parameters
/// (`magpipe_physics::pose::equivalent_truth`).
pub fn compare(est: &Calibration, truth: &Calibration) -> Vec<Row> {
    let mut out = Vec::new();
    for s in &est.sensors {
        let Some(t) = truth.sensor(&s.id) else { continue };
        if let (Some(e), Some(tp)) = (&s.precal, &t.precal) {
            out.extend(rows_of(&format!("{}.precal", s.id), &PRECAL_PARAMS, &e.params, &|n| {
                tp.params.get(n).map(|p| p.value)
            }));
        }
        if let (Some(e), Some(tp)) = (&s.pose, &t.pose) {
            let values = |g: &ParamGroup| POSE_PARAMS.map(|n| g.get(n).map_or(0.0, |p| p.value));
            let retained = POSE_PARAMS.map(|n| e.params.get(n).is_some_and(|p| p.status == ParamStatus::Estimated));
            let eq = equivalent_truth(&values(&tp.params), &values(&e.params), &retained);
            out.extend(rows_of(&format!("{}.pose", s.id), &POSE_PARAMS, &e.params, &|n| {
                POSE_PARAMS.iter().position(|p| *p == n).map(|i| eq[i])
            }));
        }
    }
    if let (Some(e), Some(t)) = (&est.bench, &truth.bench) {
        out.extend(rows_of("bench", &BENCH_PARAMS, &e.joint, &|n| t.joint.get(n).map(|p| p.value)));
    }
    out
}

/// The comparison as a table.
pub fn render(rows: &[Row]) -> String {
    let mut s = format!(
        "{:<10} {:<26} {:>16} {:>16} {:>12} {:>10} {:>7}\n",
        "group", "parameter", "truth", "estimate", "error", "sigma", "err/σ"
    );
    for r in rows {
        s += &format!(
            "{:<10} {:<26} {:>16.9} {:>16.9} {:>12.3e} {:>10.3e} {:>7.2}\n",
            r.group,
            r.name,
            r.truth,
            r.estimate,
            r.error(),
            r.sigma,
            r.z()
        );
    }
    let n = rows.len().max(1) as f64;
    let rms_z = (rows.iter().map(|r| r.z() * r.z()).sum::<f64>() / n).sqrt();
    let worst = rows.iter().map(|r| r.z().abs()).fold(0.0, f64::max);
    s += &format!("{} parameters: RMS err/σ {rms_z:.2}, worst |err/σ| {worst:.2}\n", rows.len());
    s
}
