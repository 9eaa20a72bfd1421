//! `magpipe inspect`: a frame file, a recorded stream's folder, or a run
//! directory with its manifest, described.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use magpipe_acquisition::log_defaulted;
use magpipe_pipeline::SeqTracker;
use magpipe_schemas::frame::Phase;
use magpipe_schemas::io::{Absent, parquet, read_frames_with};
use magpipe_schemas::{FileMeta, RawFrame};

/// Describes a frame file (CSV or Parquet, any frame type), a recorded
/// stream's folder, or a whole run directory.
pub fn inspect(path: &Path) -> Result<()> {
    if !path.exists() {
        bail!("{}: no such file or directory", path.display());
    }
    if path.is_dir() {
        let parts = magpipe_pipeline::recorder::existing_parts(path);
        if !parts.is_empty() {
            return inspect_stream(path, &parts, true);
        }
        let mut streams: Vec<(PathBuf, Vec<PathBuf>)> = std::fs::read_dir(path)
            .with_context(|| format!("{}: cannot list it", path.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .map(|p| {
                let parts = magpipe_pipeline::recorder::existing_parts(&p);
                (p, parts)
            })
            .filter(|(_, parts)| !parts.is_empty())
            .collect();
        streams.sort();
        if streams.is_empty() {
            bail!(
                "{}: neither a run directory (folders of part-*.parquet) nor a stream folder (part-*.parquet)",
                path.display()
            );
        }
        use magpipe_pipeline::manifest::{Manifest, ManifestError};
        match Manifest::read(path) {
            Ok(m) => {
                println!(
                    "{}: run {} of pipeline `{}`, {} ({} s)",
                    path.display(),
                    m.run_id,
                    m.pipeline,
                    m.status,
                    m.elapsed_s.map_or("?".into(), |s| format!("{s:.2}"))
                );
                for p in &m.problems {
                    println!("  problem: {p}");
                }
            }
            Err(ManifestError::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => println!(
                "{}: {} recorded streams, no manifest (a run still going, or whose launcher died: magpipe recover)",
                path.display(),
                streams.len()
            ),
            Err(e) => bail!(e),
        }
        for (dir, parts) in &streams {
            inspect_stream(dir, parts, false)?;
        }
        return Ok(());
    }
    let is_raw = match path.extension().and_then(|e| e.to_str()) {
        Some("parquet") | Some("pq") => {
            parquet::schema_name(path)? == <RawFrame as magpipe_schemas::Record>::SCHEMA_NAME
        }
        _ => true,
    };
    if is_raw {
        return inspect_raw(path);
    }
    inspect_stream(path, &[path.to_path_buf()], true)
}

/// One stream from its parts: type, rows, `seq` continuity as its contract
/// defines it, time span; with `fields`, every column and its unit.
fn inspect_stream(name: &Path, parts: &[PathBuf], fields: bool) -> Result<()> {
    let mut rows = 0u64;
    let mut seq = SeqTracker::new();
    let mut span: Option<(f64, f64)> = None;
    let mut first = None;
    for part in parts {
        let d = parquet::describe(part)?;
        rows += d.rows;
        for s in d.seqs.iter().flatten() {
            seq.observe(*s);
        }
        if let Some((a, b)) = d.t_span_s {
            span = Some(span.map_or((a, b), |(lo, hi)| (lo.min(a), hi.max(b))));
        }
        first.get_or_insert(d);
    }
    let Some(d) = first else { return Ok(()) };
    let contiguous = magpipe_schemas::FrameType::from_schema_name(&d.schema).map(|t| t.contiguous_seq());
    let r = seq.report();
    let seq_text = match (contiguous, r.first, r.last) {
        (Some(false), Some(a), Some(b)) => {
            format!(
                "seq {a}..={b}, sparse by its contract; {} duplicates, {} out of order",
                r.duplicates, r.out_of_order
            )
        }
        (_, Some(_), Some(_)) => r.to_string(),
        _ => "no seq".into(),
    };
    println!("{}: {} ({} parts), {rows} rows; {seq_text}", name.display(), d.schema, parts.len());
    if let Some((a, b)) = span {
        println!("  t_s {a} .. {b}");
    }
    let known = |id: &str| !id.is_empty() && id != "unknown" && id != "none";
    if known(&d.meta.instrument_id) || known(&d.meta.calibration_id) {
        println!("  instrument {}  calibration {}", d.meta.instrument_id, d.meta.calibration_id);
    }
    if fields {
        for (field, ty, unit) in &d.fields {
            println!("  {field:<28} {ty:<8} {unit}");
        }
    }
    Ok(())
}

/// A raw-frame file: phases, flags, `seq` continuity, time span.
fn inspect_raw(file: &Path) -> Result<()> {
    let (frames, defaulted) = read_frames_with::<RawFrame>(file, Absent::Default)?;
    log_defaulted(file, &defaulted);
    let meta = match file.extension().and_then(|e| e.to_str()) {
        Some("parquet") => parquet::ParquetFrames::<RawFrame>::open_with(file, Absent::Default)?.meta,
        _ => FileMeta::default(),
    };
    println!("{}: {} raw frames", file.display(), frames.len());
    if !meta.instrument_id.is_empty() {
        println!("  instrument {}  calibration {}", meta.instrument_id, meta.calibration_id);
        for (k, v) in &meta.extra {
            println!("  {k} = {v}");
        }
    }
    // Counted by phase (its discriminant), not by sensor.
    let mut per_phase = [0u64; Phase::ALL.len()];
    let mut seq = SeqTracker::new();
    let mut flagged = 0u64;
    for f in &frames {
        per_phase[f.phase().unwrap_or(Phase::Idle) as usize] += 1;
        seq.observe(f.seq);
        flagged += u64::from(f.flags != 0);
    }
    for p in Phase::ALL {
        if per_phase[p as usize] > 0 {
            println!("  {:<7} {}", p.as_str(), per_phase[p as usize]);
        }
    }
    println!("  flagged frames: {flagged}");
    println!("  seq: {}", seq.report());
    if let (Some(a), Some(b)) = (frames.first(), frames.last()) {
        println!("  t_s {} .. {}", a.t_s, b.t_s);
    }
    Ok(())
}
