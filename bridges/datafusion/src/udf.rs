use std::hash::{Hash, Hasher};
use std::sync::Arc;

use datafusion::arrow::array::{Array, ArrayRef, AsArray, StructArray};
use datafusion::arrow::compute::cast;
use datafusion::arrow::datatypes::{DataType, Float64Type, SchemaRef, UInt32Type, UInt64Type};
use datafusion::common::{DataFusionError, Result, exec_err, plan_err};
use datafusion::logical_expr::{ColumnarValue, ScalarFunctionArgs, ScalarUDFImpl, Signature, Volatility};
use magpipe_correction::Correction;
use magpipe_schemas::frame::{N_SENSORS, Phase};
use magpipe_schemas::io::parquet::to_record_batch;
use magpipe_schemas::{CorrectedFrame, FileMeta, RawFrame};

/// The columns `magpipe_correct` takes, in order: a raw frame's, without
/// `scalar_nt`, `azimuth_deg` and `moment_am2`, which the correction does
/// not read.
pub const ARGUMENTS: [&str; 16] = [
    "seq", "t_s", "s1_x_nt", "s1_y_nt", "s1_z_nt", "s2_x_nt", "s2_y_nt", "s2_z_nt", "s3_x_nt", "s3_y_nt", "s3_z_nt",
    "s4_x_nt", "s4_y_nt", "s4_z_nt", "flags", "phase",
];

/// `magpipe_correct` with `correction` bound (its calibration's id names it).
#[derive(Debug)]
pub struct CorrectUdf {
    correction: Arc<Correction>,
    signature: Signature,
    schema: SchemaRef,
}

/// The function to register: `ctx.register_udf(correct_udf(correction))`.
pub fn correct_udf(correction: Correction) -> datafusion::logical_expr::ScalarUDF {
    let meta = FileMeta { calibration_id: correction.calibration_id.clone(), ..FileMeta::new("unknown") };
    datafusion::logical_expr::ScalarUDF::from(CorrectUdf {
        correction: Arc::new(correction),
        // Any types: integer and text columns are cast below, so files
        // written by other tools (Int64 `seq`, Utf8View `phase`) serve too.
        signature: Signature::variadic_any(Volatility::Immutable),
        schema: magpipe_schemas::io::arrow_schema::<CorrectedFrame>(&meta),
    })
}

impl PartialEq for CorrectUdf {
    fn eq(&self, other: &Self) -> bool {
        self.correction.calibration_id == other.correction.calibration_id
    }
}
impl Eq for CorrectUdf {}
impl Hash for CorrectUdf {
    fn hash<H: Hasher>(&self, state: &mut H) {
        self.correction.calibration_id.hash(state);
    }
}

impl ScalarUDFImpl for CorrectUdf {
    fn name(&self) -> &str {
        "magpipe_correct"
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, args: &[DataType]) -> Result<DataType> {
        if args.len() != ARGUMENTS.len() {
            return plan_err!(
                "magpipe_correct takes {} columns: {}; {} given",
                ARGUMENTS.len(),
                ARGUMENTS.join(", "),
                args.len()
            );
        }
        Ok(DataType::Struct(self.schema.fields().clone()))
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let arrays = ColumnarValue::values_to_arrays(&args.args)?;
        let as_type = |i: usize, t: &DataType| -> Result<ArrayRef> {
            cast(&arrays[i], t)
                .map_err(|e| DataFusionError::Execution(format!("magpipe_correct: column {}: {e}", ARGUMENTS[i])))
        };
        let seq = as_type(0, &DataType::UInt64)?;
        let seq = seq.as_primitive::<UInt64Type>();
        let f64s: Vec<ArrayRef> = (1..14).map(|i| as_type(i, &DataType::Float64)).collect::<Result<_>>()?;
        let f64s: Vec<_> = f64s.iter().map(|a| a.as_primitive::<Float64Type>()).collect();
        let flags = as_type(14, &DataType::UInt32)?;
        let flags = flags.as_primitive::<UInt32Type>();
        let phase = as_type(15, &DataType::Utf8)?;
        let phase = phase.as_string::<i32>();
        let mut raw = Vec::with_capacity(args.number_rows);
        for row in 0..args.number_rows {
            let mut f = RawFrame {
                seq: seq.value(row),
                t_s: f64s[0].value(row),
                flags: flags.value(row),
                ..Default::default()
            };
            for k in 0..N_SENSORS {
                for a in 0..3 {
                    let c = f64s[1 + 3 * k + a];
                    f.b_nt[k][a] = if c.is_null(row) { f64::NAN } else { c.value(row) };
                }
            }
            let name = phase.value(row);
            let Some(p) = Phase::from_name(name) else {
                return exec_err!("magpipe_correct: row {row}: phase `{name}` is none of precal, bench, survey, idle");
            };
            f.set_phase(p);
            raw.push(f);
        }
        let mut corrected = Vec::with_capacity(raw.len());
        self.correction.apply_all(&raw, &mut corrected);
        let batch = to_record_batch(&corrected, &self.schema)?;
        Ok(ColumnarValue::Array(Arc::new(StructArray::from(batch))))
    }
}
