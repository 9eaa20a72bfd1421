//! The calibration part of a report: from `calibration.toml` and the
//! `raw`, `precalibrated` and `base` streams of the run.

use std::path::Path;

use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_schemas::calibration::PRECAL_PARAMS;
use magpipe_schemas::calibration::{Calibration, ClosingCheck, Param, ParamGroup, ParamStatus, PoseResult};
use magpipe_schemas::frame::Phase;
use magpipe_schemas::instrument::{Instrument, Passport};
use magpipe_schemas::solution::base_kind;
use magpipe_schemas::{BaseRow, PrecalibratedFrame, RawFrame};

use crate::html::{Cell, Page, text};
use crate::plot::{self, Axes, PALETTE, Range, Series};
use crate::{ReportError, read_stream};

/// Points per figure at most.
const MAX_POINTS: usize = 2000;

pub fn section(page: &mut Page, run: &Path) -> Result<bool, ReportError> {
    let path = run.join("calibration.toml");
    let cal = Calibration::load(&path)?;
    let passed = verdict(page, &cal);
    precal(page, run, &cal)?;
    site_gradient(page, &cal);
    bench(page, run, &cal)?;
    pose(page, &cal);
    if let Some(c) = &cal.closing_check {
        closing(page, c);
    }
    Ok(passed)
}

/// The one line at the top: does the calibration hold, by the closing check.
fn verdict(page: &mut Page, cal: &Calibration) -> bool {
    let Some(c) = &cal.closing_check else {
        page.verdict(
            true,
            &format!(
                "Calibration {} of {}: pre-calibration only (no bench, so no closing check).",
                cal.id, cal.instrument_id
            ),
        );
        return true;
    };
    let mut parts = vec![format!(
        "dipole located {:.2} mm from the whole-turn position (tolerance {:.2} mm)",
        c.position_error_m * 1e3,
        c.position_tolerance_m * 1e3
    )];
    if let Some(h) = &c.held_out {
        parts.push(format!(
            "each stop predicted without it at χ²/dof {:.2} (limit {:.2})",
            h.chi2_per_dof, h.chi2_per_dof_limit
        ));
    }
    if let (Some(e), Some(t)) = (c.sweep_excess_nt, c.sweep_tolerance_nt) {
        parts.push(format!("the sensors agree in the sweep to {e:.3} nT (tolerance {t:.2} nT)"));
    }
    let word = if c.passed { "PASSED" } else { "FAILED — repeat the calibration" };
    page.verdict(c.passed, &format!("Calibration {} of {}: {word}. {}.", cal.id, cal.instrument_id, parts.join("; ")));
    c.passed
}

fn precal(page: &mut Page, run: &Path, cal: &Calibration) -> Result<(), ReportError> {
    page.heading(2, "Pre-calibration (docs/method.md §4)");
    let raw: Vec<RawFrame> = read_optional(run, "raw")?.unwrap_or_default();
    let pre: Vec<PrecalibratedFrame> = read_optional(run, "precalibrated")?.unwrap_or_default();
    let raw: Vec<&RawFrame> = raw.iter().filter(|f| f.phase() == Some(Phase::Precal)).collect();
    let pre: Vec<&PrecalibratedFrame> =
        pre.iter().filter(|f| Phase::from_code(f.phase) == Some(Phase::Precal)).collect();
    if raw.is_empty() || pre.is_empty() {
        page.note("The run recorded no sweep frames in `raw` and `precalibrated`: figures of |C| − T left out.");
    }
    // A simulated session's copy, or those a pipeline run carries in
    // RUN/inputs/STAGE.instrument.toml (magpipe_pipeline::manifest::carry_inputs).
    let carried = std::fs::read_dir(run.join("inputs")).into_iter().flatten().flatten().map(|e| e.path());
    let copies = std::iter::once(run.join("instrument.toml"))
        .chain(carried.filter(|p| p.to_string_lossy().ends_with(".instrument.toml")));
    let inst = copies.filter_map(|p| Instrument::load(&p).ok()).find(|i| i.id == cal.instrument_id);
    let mut before_series = Vec::new();
    for (i, s) in cal.sensors.iter().enumerate() {
        let Some(p) = &s.precal else { continue };
        // The sensor's slot in the frames: by the instrument file, or by
        // order when the calibration covers every slot (a pre-calibration of
        // some sensors only lists those).
        let slot = match &inst {
            Some(inst) => inst.sensors.iter().position(|x| x.id == s.id),
            None => (cal.sensors.len() == magpipe_schemas::N_SENSORS).then_some(i),
        };
        let (k, raw, pre) = match slot {
            Some(k) => (k, raw.as_slice(), pre.as_slice()),
            None => (i, &[][..], &[][..]),
        };
        let color = PALETTE[k % PALETTE.len()];
        let before: Vec<(f64, f64)> = raw
            .iter()
            .filter_map(|f| {
                let b = f.b_nt.get(k)?;
                Some((f.t_s, (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]).sqrt() - f.scalar_nt))
            })
            .collect();
        let after: Vec<(f64, f64)> = pre.iter().filter_map(|f| Some((f.t_s, *f.misfit_nt.get(k)?))).collect();
        page.heading(3, &format!("Sensor {}", s.id));
        page.paragraph(&format!(
            "|C| − T RMS after pre-calibration {} over {} frames.",
            p.residual_rms_nt.map_or("—".into(), |r| format!("{r:.3} nT")),
            p.frames_used.map_or("—".into(), |n| n.to_string())
        ));
        if !before.is_empty() && !after.is_empty() {
            let values = |v: &[(f64, f64)]| v.iter().map(|p| p.1).collect::<Vec<_>>();
            let directions: Vec<(f64, f64)> = pre
                .iter()
                .filter_map(|f| {
                    let c = f.c_nt.get(k)?;
                    let n = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
                    Some((c[1].atan2(c[0]).to_degrees(), (c[2] / n).asin().to_degrees()))
                })
                .collect();
            page.figures(vec![
                plot::histogram(
                    &Axes { title: &format!("{}: |C| − T before", s.id), x: "nT", y: "frames" },
                    &values(&before),
                    PALETTE[4],
                )?,
                plot::histogram(
                    &Axes { title: &format!("{}: |C| − T after", s.id), x: "nT", y: "frames" },
                    &values(&after),
                    color,
                )?,
                plot::xy(
                    &Axes { title: &format!("{}: |C| − T after, over the sweep", s.id), x: "t, s", y: "nT" },
                    &[Series::dots("after", color, plot::thin(&after, MAX_POINTS))],
                    Range::Data,
                    Range::Data,
                )?,
                plot::xy(
                    &Axes {
                        title: &format!("{}: the field's direction in its axes (sweep coverage)", s.id),
                        x: "azimuth, deg",
                        y: "elevation, deg",
                    },
                    &[Series::dots("direction", color, plot::thin(&directions, MAX_POINTS))],
                    Range::Fixed(-180.0, 180.0),
                    Range::Fixed(-90.0, 90.0),
                )?,
            ]);
            before_series.push(Series::dots(s.id.clone(), color, plot::thin(&before, MAX_POINTS / 2)));
        }
        param_table(page, &p.params);
        if let Some(spec) = inst.as_ref().and_then(|i| i.sensors.iter().find(|x| x.id == s.id)) {
            passport_table(page, &spec.passport, &p.params);
        }
    }
    if inst.is_none() {
        page.note(
            "No instrument.toml in the run directory or its inputs/: the passport comparison (Table 2) is left out.",
        );
    }
    if !before_series.is_empty() {
        page.heading(3, "All sensors before pre-calibration");
        page.figures(vec![plot::xy(
            &Axes { title: "|C| − T of the raw readings over the sweep", x: "t, s", y: "nT" },
            &before_series,
            Range::Data,
            Range::Data,
        )?]);
    }
    Ok(())
}

fn read_optional<R: magpipe_schemas::Record>(run: &Path, stream: &str) -> Result<Option<Vec<R>>, ReportError> {
    let dir = run.join(stream);
    if !dir.is_dir() {
        return Ok(None);
    }
    read_stream(&dir).map(Some)
}

fn status_word(p: &Param) -> &'static str {
    match p.status {
        ParamStatus::Estimated => "estimated",
        ParamStatus::Fixed => "fixed",
        ParamStatus::Dropped => "dropped",
        ParamStatus::Truth => "truth",
    }
}

/// Value, σ and unit as a person reads them: mrad for angles, mm for
/// lengths; dimensionless σ in scientific notation.
fn shown(name: &str, v: f64, sigma: Option<f64>) -> (String, String, &'static str) {
    let (scale, unit, digits) = if name.ends_with("_rad") {
        (1e3, "mrad", 4)
    } else if name.ends_with("_m") {
        (1e3, "mm", 3)
    } else if name.ends_with("_nt_per_s") {
        (1.0, "nT/s", 6)
    } else if name.ends_with("_nt") {
        (1.0, "nT", 3)
    } else if name.ends_with("_am2") {
        (1.0, "A·m²", 6)
    } else {
        (1.0, "", 6)
    };
    let s = match sigma {
        None => "—".to_string(),
        Some(s) if unit.is_empty() => format!("{s:.2e}"),
        Some(s) => format!("{:.*}", digits, s * scale),
    };
    (format!("{:+.*}", digits, v * scale), s, unit)
}

fn param_table(page: &mut Page, params: &ParamGroup) {
    let rows: Vec<Vec<Cell>> = params
        .iter()
        .map(|(name, p)| {
            let (v, sigma, unit) = shown(name, p.value, p.sigma);
            let applied = matches!(p.status, ParamStatus::Estimated | ParamStatus::Truth);
            let value = if applied { text(v) } else { Cell::Muted(v) };
            vec![
                text(name.clone()),
                value,
                text(sigma),
                text(unit),
                p.estimability.map_or(text("—"), Cell::Bar),
                text(status_word(p)),
            ]
        })
        .collect();
    page.table(&["parameter", "value", "σ", "unit", "estimability η", "status"], &rows);
}

/// Table 2 of docs/method.md: the passport conversion `B = K (u − Δ)` beside
/// the one the pre-calibration makes of it, `C = (I − U) Z − X_o` with
/// `Z = K_p (u − Δ_p)`: `K = (I − U) K_p`, `Δ = Δ_p + K⁻¹ X_o`.
fn passport_table(page: &mut Page, passport: &Passport, params: &ParamGroup) {
    let x: Option<Vec<f64>> = PRECAL_PARAMS.iter().map(|n| params.get(*n).map(|p| p.value)).collect();
    let Some(x) = x else { return };
    let t = TriangularCorrection { x: std::array::from_fn(|i| x[i]) };
    let k_p = nalgebra::Matrix3::from_fn(|r, c| passport.k[r][c]);
    let k = t.matrix() * k_p;
    let Some(k_inv) = k.try_inverse() else { return };
    let delta = nalgebra::Vector3::from(passport.offset_nt) + k_inv * t.offset_nt();
    let axes = ["x", "y", "z"];
    let mut rows: Vec<Vec<Cell>> = (0..3)
        .map(|i| {
            vec![
                text(format!("Δ{}", axes[i].to_uppercase())),
                text(format!("{:.1} nT", passport.offset_nt[i])),
                text(format!("{:.1} nT", delta[i])),
            ]
        })
        .collect();
    for r in 0..3 {
        for c in 0..3 {
            let name = if r == c { format!("K{}", axes[r]) } else { format!("K{}{}", axes[r], axes[c]) };
            rows.push(vec![text(name), text(format!("{:.4}", passport.k[r][c])), text(format!("{:.4}", k[(r, c)]))]);
        }
    }
    page.table(&["Table 2", "passport", "after pre-calibration"], &rows);
}

/// The lab's gradient the sweep showed (docs/method.md eq. 17b), and
/// whether it was taken out.
fn site_gradient(page: &mut Page, cal: &Calibration) {
    let Some(g) = &cal.site_gradient else { return };
    page.heading(2, "Site gradient in the sweep (docs/method.md eqs. 17b–17c)");
    let row = |name: &str, p: &Param| {
        let sigma = p.sigma.map_or("—".to_string(), |s| format!("{s:.3}"));
        vec![text(name), text(format!("{:+.3}", p.value)), text(sigma), text("nT/m")]
    };
    page.table(
        &["the field's magnitude changes", "value", "σ", "unit"],
        &[row("along the field", &g.along_field_nt_per_m), row("across the field", &g.across_field_nt_per_m)],
    );
    page.paragraph(&if g.applied {
        format!(
            "Fitted to {} windows of still attitude at χ²/dof {:.2}; it lowers χ² by {:.0}, more than the {:.0} a free angle per window gets from noise alone, so it was taken out of the pre-calibrations (each reference moved from the scalar sensor to the sensor) and of the sweep's rotations.",
            g.windows, g.chi2_per_dof, g.chi2_improvement, g.chi2_improvement_needed
        )
    } else {
        format!(
            "Fitted to {} windows at χ²/dof {:.2}; it lowers χ² by {:.0}, not more than the {:.0} a free angle per window gets from noise alone: not told from a uniform field, nothing taken out (the value across the field is then mostly that noise).",
            g.windows, g.chi2_per_dof, g.chi2_improvement, g.chi2_improvement_needed
        )
    });
}

fn bench(page: &mut Page, run: &Path, cal: &Calibration) -> Result<(), ReportError> {
    let Some(b) = &cal.bench else { return Ok(()) };
    page.heading(2, "Bench: base sensor and dipole (docs/method.md §5, Table 3)");
    let az = &b.azimuths;
    let comp = |i: usize| -> Vec<(f64, f64, f64)> {
        az.iter().map(|a| (a.azimuth_deg, a.position_m[i] * 1e3, a.sigma_m.map_or(f64::NAN, |s| s[i] * 1e3))).collect()
    };
    let mean = |i: usize| az.iter().map(|a| a.position_m[i]).sum::<f64>() / az.len().max(1) as f64 * 1e3;
    let centred = |i: usize| comp(i).into_iter().map(|(x, y, s)| (x, y - mean(i), s)).collect::<Vec<_>>();
    let mut figs = vec![plot::xy(
        &Axes { title: "Per-azimuth base position from the dipole, minus its mean (±σ)", x: "azimuth, deg", y: "mm" },
        &[
            Series::with_sigma("north", PALETTE[0], centred(0)),
            Series::with_sigma("east", PALETTE[1], centred(1)),
            Series::with_sigma("down", PALETTE[2], centred(2)),
        ],
        Range::Data,
        Range::Data,
    )?];
    let residual: Vec<(f64, f64)> = az.iter().filter_map(|a| Some((a.azimuth_deg, a.residual_nt?))).collect();
    if !residual.is_empty() {
        figs.push(plot::xy(
            &Axes { title: "Per-azimuth filter residual Δ (eq. 13)", x: "azimuth, deg", y: "nT" },
            &[Series::dots("Δ", PALETTE[3], residual)],
            Range::Data,
            Range::Data,
        )?);
    }
    if let Some(rows) = read_optional::<BaseRow>(run, "base")? {
        // Six whitened residuals a stop: source field x/y/z, Earth field x/y/z.
        let res: Vec<(f64, f64)> = rows
            .iter()
            .filter(|r| r.kind.as_str() == base_kind::RESIDUAL)
            .map(|r| ((r.index / 6) as f64 + 0.1 * (r.index % 6) as f64, r.value))
            .collect();
        let (src, earth): (Vec<_>, Vec<_>) = res.iter().partition(|(x, _)| x.fract() < 0.25);
        figs.push(plot::xy(
            &Axes { title: "Whole-turn fit: residual per stop", x: "stop", y: "residual / σ" },
            &[Series::dots("source field", PALETTE[0], src), Series::dots("Earth field", PALETTE[1], earth)],
            Range::Data,
            Range::Data,
        )?);
    }
    page.figures(figs);
    if !b.per_azimuth_swing.is_empty() {
        page.note(&b.per_azimuth_swing);
    }
    if let Some([d, i]) = b.per_azimuth_direction_deg {
        page.paragraph(&format!(
            "The paper's per-azimuth method gives the dipole direction declination {d:.3}°, inclination {i:.3}°; the whole-turn fit below."
        ));
    }
    page.heading(3, "Whole-turn fit");
    param_table(page, &b.joint);
    Ok(())
}

fn pose(page: &mut Page, cal: &Calibration) {
    if cal.sensors.iter().all(|s| s.pose.is_none()) {
        return;
    }
    page.heading(2, "Relative pose (docs/method.md §6, Table 4)");
    page.note(&format!(
        "Relative to the base sensor {}; angles in mrad, displacements from the nominal position in mm. Greyed values were not applied.",
        cal.base_sensor
    ));
    for s in &cal.sensors {
        let Some(p) = &s.pose else { continue };
        page.heading(
            3,
            &format!(
                "Sensor {} — variant {} applied{}",
                s.id,
                p.variant,
                p.chi2_per_measurement.map_or(String::new(), |c| format!(", χ² per measurement {c:.2}"))
            ),
        );
        param_table(page, &p.params);
        if p.restriction.is_empty() {
            page.paragraph("Nothing dropped: every parameter of the variant is determined within its tolerance.");
        } else {
            page.paragraph(&format!("Dropped: {}. {}", p.dropped.join(", "), p.restriction));
        }
        variants(page, p, &s.pose_variants);
    }
}

fn variants(page: &mut Page, applied: &PoseResult, others: &[PoseResult]) {
    let rows: Vec<Vec<Cell>> = std::iter::once(applied)
        .chain(others)
        .map(|v| {
            vec![
                text(if std::ptr::eq(v, applied) { format!("{} (applied)", v.variant) } else { v.variant.clone() }),
                text(v.chi2_per_measurement.map_or("—".into(), |c| format!("{c:.3}"))),
                text(v.dropped.len().to_string()),
                text(format!(
                    "({:+.2}, {:+.2}, {:+.2})",
                    v.position_m[0] * 1e3,
                    v.position_m[1] * 1e3,
                    v.position_m[2] * 1e3
                )),
            ]
        })
        .collect();
    page.table(&["variant", "χ²/measurement", "dropped", "position, mm"], &rows);
}

fn closing(page: &mut Page, c: &ClosingCheck) {
    page.heading(2, "Closing check (docs/method.md §6, eq. 17a)");
    let mark = |ok: bool| if ok { "pass" } else { "FAIL" };
    let mut rows = vec![
        vec![
            text("dipole position from the calibrated array"),
            text(format!("{:.3} mm", c.position_error_m * 1e3)),
            text(format!("{:.3} mm", c.position_tolerance_m * 1e3)),
            text(mark(c.position_error_m <= c.position_tolerance_m)),
        ],
        vec![
            text("moment against the coil current"),
            text(format!("{:+.4} A·m²", c.moment_error_am2)),
            text(format!("{:.4} A·m²", c.moment_tolerance_am2)),
            text(mark(c.moment_error_am2.abs() <= c.moment_tolerance_am2)),
        ],
    ];
    if let (Some(e), Some(t)) = (c.sweep_excess_nt, c.sweep_tolerance_nt) {
        rows.push(vec![
            text(format!("sweep: disagreement with the base ({})", c.sweep_sensor.as_deref().unwrap_or("—"))),
            text(format!("{e:.3} nT")),
            text(format!("{t:.3} nT")),
            text(mark(e <= t)),
        ]);
    }
    if let Some(h) = &c.held_out {
        rows.push(vec![
            text(format!("each of {} stops predicted without it: χ²/dof", h.stops)),
            text(format!("{:.3} (worst {:.2} at {:.0}°)", h.chi2_per_dof, h.worst_chi2_per_dof, h.worst_azimuth_deg)),
            text(format!("{:.3}", h.chi2_per_dof_limit)),
            text(mark(h.passed)),
        ]);
        rows.push(vec![
            text("  field error of the prediction, per component"),
            text(format!("{:.3} nT", h.field_rms_nt)),
            text(format!("expected {:.3} nT", h.field_expected_nt)),
            text(""),
        ]);
        rows.push(vec![
            text("  gradient error of the prediction, per component"),
            text(format!("{:.3} nT/m", h.gradient_rms_nt_per_m)),
            text(format!("expected {:.3} nT/m", h.gradient_expected_nt_per_m)),
            text(""),
        ]);
    }
    page.table(&["check", "measured", "allowed", ""], &rows);
}
