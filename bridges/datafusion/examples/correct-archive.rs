//! An archive corrected by a query: `cargo run -p magpipe-datafusion
//! --features datafusion --example correct-archive -- ARCHIVE CALIBRATION
//! INSTRUMENT OUT`. Registers the raw parts of every run in ARCHIVE
//! (`ARCHIVE/RUN/raw/`) as the table `raw` and `magpipe_correct` with the calibration, writes the
//! corrected frames to OUT as Parquet (DataFusion's own files, one per
//! partition) and prints a summary of the survey's tensor, in SQL.

use datafusion::dataframe::DataFrameWriteOptions;
use datafusion::prelude::{ParquetReadOptions, SessionContext};
use magpipe_correction::{Correction, Level};
use magpipe_schemas::calibration::Calibration;
use magpipe_schemas::instrument::Instrument;

#[tokio::main]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [archive, calibration, instrument, out] = &args[..] else {
        return Err("usage: correct-archive ARCHIVE CALIBRATION INSTRUMENT OUT".into());
    };
    let cal = Calibration::load(std::path::Path::new(calibration))?;
    let inst = Instrument::load(std::path::Path::new(instrument))?;
    let ctx = SessionContext::new();
    ctx.register_udf(magpipe_datafusion::correct_udf(Correction::new(&cal, &inst, Level::Full)?));
    let mut runs: Vec<String> = std::fs::read_dir(archive)?
        .flatten()
        .map(|e| e.path().join("raw"))
        .filter(|p| p.is_dir())
        .map(|p| format!("{}/", p.display()))
        .collect();
    runs.sort();
    if runs.is_empty() {
        return Err(format!("{archive}: no run with a raw/ directory").into());
    }
    let raw = ctx.read_parquet(runs, ParquetReadOptions::default()).await?;
    ctx.register_table("raw", raw.into_view())?;
    let columns = magpipe_datafusion::ARGUMENTS.join(", ");
    let corrected = ctx.sql(&format!("SELECT magpipe_correct({columns}) AS c FROM raw")).await?;
    ctx.register_table("corrected", corrected.clone().into_view())?;
    // The example query: the survey's tensor in numbers.
    let summary = ctx
        .sql(
            "SELECT count(*) AS frames, \
                    sqrt(avg(power(c['g_xx_nt_per_m'], 2))) AS g_xx_rms_nt_per_m, \
                    sqrt(avg(power(c['g_xy_nt_per_m'], 2))) AS g_xy_rms_nt_per_m, \
                    max(c['nss_nt_per_m']) AS nss_max_nt_per_m, \
                    avg(c['centre_z_nt']) AS centre_z_mean_nt \
             FROM corrected WHERE c['flags'] = 0",
        )
        .await?;
    summary.show().await?;
    corrected.write_parquet(out, DataFrameWriteOptions::new(), None).await?;
    println!("corrected frames in {out}");
    Ok(())
}
