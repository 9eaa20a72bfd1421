//! The custom stage started by `magpipe run`, checked against a moving
//! average computed here from the source's frames.

use std::path::Path;
use std::process::Command;

use magpipe_pipeline::recorder::existing_parts;
use magpipe_schemas::io::parquet::read_parquet;
use magpipe_schemas::{RawFrame, TruthFrame};
use magpipe_twin::{Scenario, Twin};

#[test]
fn moving_average_stage_runs_in_a_pipeline() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let stage_exe = Path::new(env!("CARGO_BIN_EXE_moving-average"));
    let magpipe = stage_exe.with_file_name("magpipe");
    assert!(magpipe.is_file(), "{} not built: run `cargo build` (cargo test --workspace builds it)", magpipe.display());
    let tmp = tempfile::tempdir().unwrap();
    let out = Command::new(&magpipe)
        .arg("run")
        .arg(root.join("examples/pipelines/moving-average.toml"))
        .arg("--out")
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let twin = Twin::new(Scenario::load(&root.join("examples/scenarios/paper-bench.toml")).unwrap()).unwrap();
    let mut source = Vec::new();
    twin.generate(10_000, |r: &[RawFrame], _: &[TruthFrame]| -> Result<(), ()> {
        source.extend_from_slice(r);
        Ok(())
    })
    .unwrap();
    let smooth: Vec<RawFrame> = existing_parts(&tmp.path().join("smooth"))
        .iter()
        .flat_map(|p| read_parquet::<RawFrame>(p).unwrap().0)
        .collect();
    assert_eq!(smooth.len(), source.len());
    for (i, f) in smooth.iter().enumerate() {
        assert_eq!(f.seq, source[i].seq);
        let lo = i.saturating_sub(9);
        let want: f64 = source[lo..=i].iter().map(|s| s.b_nt[2][1]).sum::<f64>() / (i - lo + 1) as f64;
        assert!((f.b_nt[2][1] - want).abs() < 1e-6, "seq {}: {} vs {want}", f.seq, f.b_nt[2][1]);
        assert_eq!(f.scalar_nt.to_bits(), source[i].scalar_nt.to_bits(), "other columns pass unchanged");
    }
}

#[test]
fn a_typo_in_its_params_stops_the_stage_naming_the_key() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let magpipe = Path::new(env!("CARGO_BIN_EXE_moving-average")).with_file_name("magpipe");
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(root.join("examples/pipelines/moving-average.toml")).unwrap();
    let scenario = root.join("examples/scenarios/paper-bench.toml");
    let text = text
        .replace("../scenarios/paper-bench.toml", &scenario.display().to_string())
        .replace("window = 10", "windw = 10");
    let pipeline = tmp.path().join("typo.toml");
    std::fs::write(&pipeline, text).unwrap();
    let out =
        Command::new(&magpipe).arg("run").arg(&pipeline).arg("--out").arg(tmp.path().join("run")).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("stage `smooth`: params: unknown field `windw`") && err.contains("accepted: window"), "{err}");
}
