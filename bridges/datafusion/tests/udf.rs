//! `magpipe_correct` in a DataFusion query over recorded raw Parquet
//! returns, column for column and bit for bit, what the library's
//! correction makes of the same frames; its output carries the corrected
//! frame's units.
#![cfg(feature = "datafusion")]

use datafusion::arrow::array::{Array, AsArray};
use datafusion::arrow::datatypes::{Float64Type, UInt64Type};
use datafusion::prelude::{ParquetReadOptions, SessionContext};
use magpipe_correction::{Correction, Level};
use magpipe_schemas::io::parquet::write_parquet;
use magpipe_schemas::{CorrectedFrame, FileMeta, Record};
use magpipe_twin::{Scenario, Twin};

fn repo(p: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(p)
}

#[tokio::test]
async fn a_query_over_recorded_parts_corrects_every_frame_as_the_library_does() {
    let mut l = Scenario::load(&repo("examples/scenarios/survey-grid.toml")).unwrap();
    l.scenario.precal = None;
    l.scenario.bench = None;
    let twin = Twin::new(l).unwrap();
    let (raw, _) = twin.generate_all();
    // Not `.tmp…`: DataFusion lists no file under a hidden directory.
    let dir = tempfile::Builder::new().prefix("udf").tempdir().unwrap();
    let parts = dir.path().join("day1/raw");
    std::fs::create_dir_all(&parts).unwrap();
    for (i, chunk) in raw.chunks(8192).enumerate() {
        write_parquet(&parts.join(format!("part-{i:05}.parquet")), chunk, &FileMeta::new("grid")).unwrap();
    }
    let correction = Correction::new(&twin.truth_calibration(), &twin.loaded.instrument, Level::Full).unwrap();
    let ctx = SessionContext::new();
    ctx.register_udf(magpipe_datafusion::correct_udf(correction.clone()));
    ctx.register_parquet("raw", &format!("{}/", parts.display()), ParquetReadOptions::default()).await.unwrap();
    let args = magpipe_datafusion::ARGUMENTS.join(", ");
    let sql = format!("SELECT magpipe_correct({args}) AS c FROM raw ORDER BY seq");
    let batches = ctx.sql(&sql).await.unwrap().collect().await.unwrap();
    let mut rows = 0;
    let columns = CorrectedFrame::columns();
    for batch in &batches {
        let c = batch.column(0).as_struct();
        assert_eq!(c.num_columns(), columns.len());
        let seq = c.column_by_name("seq").unwrap().as_primitive::<UInt64Type>();
        for row in 0..c.len() {
            let want = correction.apply(&raw[seq.value(row) as usize]);
            for (i, col) in columns.iter().enumerate() {
                if col.kind != magpipe_schemas::columns::ColumnKind::F64 {
                    continue;
                }
                let got = c.column(i).as_primitive::<Float64Type>().value(row);
                assert_eq!(got.to_bits(), want.get(i).f64().to_bits(), "row {row}, {}", col.name);
            }
            rows += 1;
        }
    }
    assert_eq!(rows, raw.len());
    // The struct's fields say their units.
    let field = batches[0].schema().field(0).clone();
    let datafusion::arrow::datatypes::DataType::Struct(fields) = field.data_type() else { panic!("{field:?}") };
    let g = fields.iter().find(|f| f.name() == "g_xx_nt_per_m").unwrap();
    assert_eq!(g.metadata().get("unit").map(String::as_str), Some("nT/m"));
}

#[tokio::test]
async fn a_call_with_the_wrong_columns_is_refused_naming_them() {
    let twin = Twin::new(Scenario::load(&repo("examples/scenarios/survey-grid.toml")).unwrap()).unwrap();
    let correction = Correction::new(&twin.truth_calibration(), &twin.loaded.instrument, Level::Full).unwrap();
    let ctx = SessionContext::new();
    ctx.register_udf(magpipe_datafusion::correct_udf(correction));
    let e = ctx.sql("SELECT magpipe_correct(1.0, 2.0)").await.unwrap_err().to_string();
    assert!(e.contains("takes 16 columns") && e.contains("s4_z_nt"), "{e}");
}
