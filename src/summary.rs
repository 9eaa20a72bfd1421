//! What `magpipe run` prints when a run ends: the calibration's verdict,
//! the targets and the lines found.

use std::path::{Path, PathBuf};

use magpipe_schemas::io::parquet;

/// The verdict of a calibration the run wrote, in one line.
pub fn print_calibration(path: &Path) {
    let Ok(cal) = magpipe_schemas::calibration::Calibration::load(path) else { return };
    let Some(c) = &cal.closing_check else {
        println!("calibration {} (pre-calibration only) in {}", cal.id, path.display());
        return;
    };
    let mut figures =
        vec![format!("dipole {:.2} mm off (tolerance {:.2})", c.position_error_m * 1e3, c.position_tolerance_m * 1e3)];
    if let Some(h) = &c.held_out {
        figures.push(format!("stops predicted at χ²/dof {:.2} (limit {:.2})", h.chi2_per_dof, h.chi2_per_dof_limit));
    }
    if let (Some(e), Some(t)) = (c.sweep_excess_nt, c.sweep_tolerance_nt) {
        figures.push(format!("sweep agreement {e:.3} nT (tolerance {t:.1})"));
    }
    let verdict = if c.passed { "PASSED" } else { "FAILED — repeat the calibration" };
    println!("calibration {}: closing check {verdict}: {}; in {}", cal.id, figures.join(", "), path.display());
}

/// The targets of a recorded `target_frame` or `geo_target` stream, or the
/// segments of a `geo_line` stream, one line each (what a surveyor looks
/// for first); nothing for other streams.
pub fn print_targets(parts: &[PathBuf]) {
    use magpipe_schemas::{GeoLineFrame, GeoTargetFrame, Record, TargetFrame, target_quality};
    fn read<R: Record>(parts: &[PathBuf]) -> Vec<R> {
        let mut out = Vec::new();
        for part in parts {
            match parquet::read_parquet::<R>(part) {
                Ok((t, _)) => out.extend(t),
                Err(e) => tracing::warn!("{e}"),
            }
        }
        out
    }
    let schema = parts.first().and_then(|p| parquet::schema_name(p).ok());
    if schema.as_deref() == Some(TargetFrame::SCHEMA_NAME) {
        for t in read::<TargetFrame>(parts) {
            let [x, y, z] = t.position_m;
            let [sx, sy, sz] = t.position_sigma_m;
            let m = t.moment_am2.iter().map(|v| v * v).sum::<f64>().sqrt();
            println!(
                "    target at t {:.2} s: ({x:+.2} ± {sx:.2}, {y:+.2} ± {sy:.2}, {z:+.2} ± {sz:.2}) m from the array centre, |m| {m:.2} A·m², peak NSS {:.1} nT/m",
                t.t_s, t.nss_peak_nt_per_m
            );
        }
    } else if schema.as_deref() == Some(GeoTargetFrame::SCHEMA_NAME) {
        // The point targets one by one; the sources that are no dipole
        // (pipes, cables) in one line: the stream has them all.
        let targets = read::<GeoTargetFrame>(parts);
        let (points, others): (Vec<&GeoTargetFrame>, Vec<&GeoTargetFrame>) =
            targets.iter().partition(|t| t.quality & target_quality::NOT_A_DIPOLE == 0);
        for t in points {
            let [n, e, d] = t.position_ned_m;
            let [sn, se, sd] = t.position_sigma_m;
            let m = t.moment_ned_am2.iter().map(|v| v * v).sum::<f64>().sqrt();
            println!(
                "    target {} (dipole, {} passes): {:.7}° {:.7}°, north {n:+.2} ± {sn:.2}, east {e:+.2} ± {se:.2}, down {d:+.2} ± {sd:.2} m, |m| {m:.2} A·m²",
                t.seq, t.passes, t.geodetic[0], t.geodetic[1]
            );
        }
        if !others.is_empty() {
            let seqs: Vec<String> = others.iter().map(|t| t.seq.to_string()).collect();
            println!(
                "    targets {} are not dipoles (several sources, or a line no line fit took in): in the stream with quality bit 0",
                seqs.join(", ")
            );
        }
    } else if schema.as_deref() == Some(GeoLineFrame::SCHEMA_NAME) {
        for l in read::<GeoLineFrame>(parts) {
            let strength = if l.current_a.is_finite() {
                format!("{:.3} ± {:.3} A", l.current_a, l.current_sigma_a)
            } else {
                format!("magnetised {:.2} A·m²/m", l.moment_across_am.hypot(l.moment_normal_am))
            };
            let depth = (l.a_ned_m[2] + l.b_ned_m[2]) / 2.0;
            println!(
                "    line {} (source {}, {} passes): {:.7}° {:.7}° to {:.7}° {:.7}°, azimuth {:.2} ± {:.2}°, down {depth:+.2} ± {:.2} m, across ± {:.2} m, {strength}",
                l.seq,
                l.source,
                l.passes,
                l.a_geodetic[0],
                l.a_geodetic[1],
                l.b_geodetic[0],
                l.b_geodetic[1],
                l.azimuth_deg,
                l.azimuth_sigma_deg,
                l.down_sigma_m,
                l.across_sigma_m
            );
        }
    }
}
