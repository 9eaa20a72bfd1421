//! The survey part of a report: from the `corrected` and `targets` streams
//! and the calibrations the correction applied.

use std::path::Path;

use magpipe_schemas::frame::flags;
use magpipe_schemas::{CorrectedFrame, TargetFrame};

use crate::html::{Page, text};
use crate::plot::{self, Axes, PALETTE, Range, Series};
use crate::{ReportError, read_stream};

const MAX_POINTS: usize = 2000;

pub fn section(page: &mut Page, run: &Path) -> Result<(), ReportError> {
    page.heading(2, "Survey");
    let corrected: Vec<CorrectedFrame> =
        if run.join("corrected").is_dir() { read_stream(&run.join("corrected"))? } else { Vec::new() };
    let targets: Vec<TargetFrame> =
        if run.join("targets").is_dir() { read_stream(&run.join("targets"))? } else { Vec::new() };
    let applied = calibrations(run)?;
    let invalid = corrected.iter().filter(|f| f.flags & flags::TENSOR_INVALID != 0).count();
    let problems = problems(run)?;
    let counts = format!(
        "{} frames corrected{}; {} of them without a valid tensor; {} targets located",
        corrected.len(),
        if applied.is_empty() { String::new() } else { format!(" with {}", applied.join(", then ")) },
        invalid,
        targets.len()
    );
    if problems.is_empty() {
        page.verdict(true, &format!("Survey complete: every frame arrived once. {counts}."));
    } else {
        page.verdict(false, &format!("Survey INCOMPLETE: {}. {counts}.", problems.join("; ")));
    }
    if !corrected.is_empty() {
        let frames = plot::thin(&corrected, MAX_POINTS);
        let series = |f: &dyn Fn(&CorrectedFrame) -> f64| frames.iter().map(|c| (c.t_s, f(c))).collect::<Vec<_>>();
        let mean = |i: usize| {
            let v: Vec<f64> = corrected.iter().map(|c| c.centre_nt[i]).filter(|v| v.is_finite()).collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        let (mx, my, mz) = (mean(0), mean(1), mean(2));
        let names = ["xx", "xy", "xz", "yy", "yz"];
        page.note(
            "No navigation in this run: the track is shown along time, in the platform frame (x forward, y right, z down).",
        );
        page.figures(vec![
            plot::xy(
                &Axes { title: "Normalised source strength along the track", x: "t, s", y: "NSS, nT/m" },
                &[Series::line("NSS", PALETTE[3], series(&|c| c.nss_nt_per_m))],
                Range::Data,
                Range::Data,
            )?,
            plot::xy(
                &Axes { title: "Field at the array centre, minus its mean", x: "t, s", y: "nT" },
                &[
                    Series::line(format!("x − {mx:.0}"), PALETTE[0], series(&|c| c.centre_nt[0] - mx)),
                    Series::line(format!("y − {my:.0}"), PALETTE[1], series(&|c| c.centre_nt[1] - my)),
                    Series::line(format!("z − {mz:.0}"), PALETTE[2], series(&|c| c.centre_nt[2] - mz)),
                ],
                Range::Data,
                Range::Data,
            )?,
            plot::xy(
                &Axes { title: "Gradient tensor", x: "t, s", y: "nT/m" },
                &names
                    .iter()
                    .enumerate()
                    .map(|(i, n)| Series::line(format!("G{n}"), PALETTE[i], series(&|c| c.gradient_nt_per_m[i])))
                    .collect::<Vec<_>>(),
                Range::Data,
                Range::Data,
            )?,
        ]);
    }
    if targets.is_empty() {
        page.paragraph("No target was located.");
        return Ok(());
    }
    page.heading(3, "Targets");
    let marks: Vec<_> = targets
        .iter()
        .enumerate()
        .map(|(i, t)| {
            (t.position_m[0], t.position_m[1], t.position_sigma_m[0], t.position_sigma_m[1], format!(" {}", i + 1))
        })
        .collect();
    page.figures(vec![plot::ellipses(
        &Axes { title: "Targets from the array centre at their pass (1σ and 2σ)", x: "x, m", y: "y, m" },
        &marks,
    )?]);
    let pm = |v: f64, s: f64| format!("{v:+.2} ± {s:.2}");
    let rows: Vec<_> = targets
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let m = t.moment_am2;
            vec![
                text((i + 1).to_string()),
                text(format!("{:.2}", t.t_s)),
                text(t.seq.to_string()),
                text(pm(t.position_m[0], t.position_sigma_m[0])),
                text(pm(t.position_m[1], t.position_sigma_m[1])),
                text(pm(t.position_m[2], t.position_sigma_m[2])),
                text(format!("{:.2}", (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt())),
                text(format!("{:.1}", t.nss_peak_nt_per_m)),
                text(format!("{} of {}", t.frames_used, t.frames)),
            ]
        })
        .collect();
    page.table(&["target", "t, s", "seq", "x, m", "y, m", "z, m", "|m|, A·m²", "peak NSS, nT/m", "frames used"], &rows);
    Ok(())
}

/// What the run's manifest says was lost or duplicated (empty: nothing).
fn problems(run: &Path) -> Result<Vec<String>, ReportError> {
    let path = run.join("manifest.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(vec!["the run has no manifest.json (interrupted? `magpipe recover` finalises it)".into()]);
    };
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| ReportError::Json { path: path.clone(), source: e })?;
    Ok(v.get("problems")
        .and_then(|p| p.as_array())
        .map(|a| a.iter().map(|p| p.as_str().map_or_else(|| p.to_string(), str::to_string)).collect())
        .unwrap_or_default())
}

/// The calibrations `correct` applied, in order (`correct.calibrations.json`).
fn calibrations(run: &Path) -> Result<Vec<String>, ReportError> {
    let path = run.join("correct.calibrations.json");
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(Vec::new()) };
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| ReportError::Json { path: path.clone(), source: e })?;
    Ok(v.as_array()
        .map(|a| {
            a.iter()
                .filter_map(|c| {
                    let id = c.get("calibration_id")?.as_str()?;
                    let from = c.get("from_seq")?.as_u64()?;
                    Some(format!("{id} from seq {from}"))
                })
                .collect()
        })
        .unwrap_or_default())
}
