//! Recording every stream of a 5-stage process chain to Parquet at a paced
//! 100 k frames/s, checking that no frame is lost in any stream:
//! `cargo bench --bench record`.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use magpipe_pipeline::recorder::existing_parts;
use magpipe_schemas::io::parquet::row_count;

const RATE_HZ: f64 = 100_000.0;

fn main() {
    let exe = env!("CARGO_BIN_EXE_magpipe");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let tmp = tempfile::tempdir().expect("temp dir");
    // A long session: the default scenario's sweep with 6000 attitudes, 600 000 frames at 100 Hz.
    let scenario = std::fs::read_to_string(root.join("examples/scenarios/paper-bench.toml"))
        .expect("scenario")
        .replace("attitudes = 300", "attitudes = 6000")
        .replace(
            "instrument = \"paper-instrument.toml\"",
            &format!("instrument = \"{}\"", root.join("examples/scenarios/paper-instrument.toml").display()),
        );
    let scenario_path = tmp.path().join("long.toml");
    std::fs::write(&scenario_path, scenario).expect("write scenario");
    let session = tmp.path().join("session");
    let sim =
        Command::new(exe).arg("simulate").arg(&scenario_path).arg("--out").arg(&session).output().expect("simulate");
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));

    let mut pipeline = format!(
        "[pipeline]\nname = \"record-all\"\nrecord = [\"raw\", \"s1\", \"s2\", \"s3\", \"s4\", \"s5\"]\n\n[[stage]]\nname = \"source\"\nkind = \"replay\"\noutputs = [\"raw\"]\nparams = {{ file = \"{}\", rate = \"recorded\", speed = {} }}\n",
        session.join("raw.parquet").display(),
        RATE_HZ / 100.0
    );
    let mut input = "raw".to_string();
    for k in 1..=5 {
        pipeline += &format!(
            "\n[[stage]]\nname = \"p{k}\"\nkind = \"passthrough\"\ninputs = [\"{input}\"]\noutputs = [\"s{k}\"]\n"
        );
        input = format!("s{k}");
    }
    let pipeline_path = tmp.path().join("record-all.toml");
    std::fs::write(&pipeline_path, pipeline).expect("write pipeline");
    let out = tmp.path().join("run");
    let t0 = Instant::now();
    let run = Command::new(exe).arg("run").arg(&pipeline_path).arg("--out").arg(&out).output().expect("run");
    let secs = t0.elapsed().as_secs_f64();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let want = row_count(&session.join("raw.parquet")).expect("session rows");
    println!("{want} frames paced at {RATE_HZ} frames/s through 5 pass-through processes, 6 streams recorded:");
    for stream in ["raw", "s1", "s2", "s3", "s4", "s5"] {
        let parts = existing_parts(&out.join(stream));
        let rows: u64 = parts.iter().map(|p| row_count(p).expect("readable part")).sum();
        println!(
            "  {stream:<4} {rows} rows in {} parts{}",
            parts.len(),
            if rows == want { "" } else { "  <-- FRAMES LOST" }
        );
        assert_eq!(rows, want, "stream {stream} lost frames");
    }
    println!(
        "wall time {secs:.2} s (the recording lasts {:.2} s at the paced rate); no frame lost",
        want as f64 / RATE_HZ
    );
}
