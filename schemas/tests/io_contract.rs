//! Frames ↔ Parquet and CSV round trips (property tests) and the readers'
//! errors on bad input.

use std::path::Path;

use magpipe_schemas::io::{csv, parquet, read_frames};
use magpipe_schemas::{CorrectedFrame, FileMeta, Phase, RawFrame, SchemaError, TruthFrame};
use proptest::prelude::*;

fn any_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        8 => -2e5f64..2e5,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(-0.0),
        1 => any::<f64>(),
    ]
}

prop_compose! {
    fn raw_frame()(seq in any::<u64>(), t in any_f64(), b in prop::array::uniform12(any_f64()),
                   s in any_f64(), az in any_f64(), m in any_f64(), flags in any::<u32>(), ph in 0u8..4) -> RawFrame {
        let mut f = RawFrame { seq, t_s: t, scalar_nt: s, azimuth_deg: az, moment_am2: m, flags, ..RawFrame::default() };
        for (i, v) in b.iter().enumerate() { f.b_nt[i / 3][i % 3] = *v; }
        f.phase = ph;
        f
    }
}

/// Bit-level equality, so NaN payloads and -0.0 count.
fn same_raw(a: &RawFrame, b: &RawFrame) -> bool {
    let bits = |f: &RawFrame| {
        let mut v: Vec<u64> = vec![
            f.seq,
            f.t_s.to_bits(),
            f.scalar_nt.to_bits(),
            f.azimuth_deg.to_bits(),
            f.moment_am2.to_bits(),
            u64::from(f.flags),
            u64::from(f.phase),
        ];
        v.extend(f.b_nt.iter().flatten().map(|x| x.to_bits()));
        v
    };
    bits(a) == bits(b)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn raw_frames_round_trip_through_parquet(frames in prop::collection::vec(raw_frame(), 0..300)) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("raw.parquet");
        let meta = FileMeta::new("tmg-test").with("seed", "7");
        parquet::write_parquet(&path, &frames, &meta).unwrap();
        let (back, meta_back) = parquet::read_parquet::<RawFrame>(&path).unwrap();
        prop_assert_eq!(back.len(), frames.len());
        prop_assert!(frames.iter().zip(&back).all(|(a, b)| same_raw(a, b)));
        prop_assert_eq!(meta_back.instrument_id, "tmg-test");
        prop_assert_eq!(meta_back.extra.get("seed").map(String::as_str), Some("7"));
    }

    #[test]
    fn raw_frames_round_trip_through_csv(frames in prop::collection::vec(raw_frame(), 0..100)) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("raw.csv");
        csv::write_csv(&path, &frames).unwrap();
        let back: Vec<RawFrame> = csv::read_csv(&path).unwrap();
        prop_assert_eq!(back.len(), frames.len());
        // CSV writes one NaN for every NaN payload; everything else is exact.
        for (a, b) in frames.iter().zip(&back) {
            let mut a = *a;
            for v in a.b_nt.iter_mut().flatten().chain([&mut a.t_s, &mut a.scalar_nt, &mut a.azimuth_deg, &mut a.moment_am2]) {
                if v.is_nan() { *v = f64::NAN; }
            }
            prop_assert!(same_raw(&a, b), "{:?} vs {:?}", a, b);
        }
    }
}

#[test]
fn truth_frames_round_trip_through_parquet() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("truth.parquet");
    let frames: Vec<TruthFrame> = (0..1000)
        .map(|i| {
            let mut f = TruthFrame {
                seq: i,
                t_s: i as f64 * 0.01,
                moment_true_am2: (i as f64).sin() * 100.0,
                ..Default::default()
            };
            f.b_true_nt[3][2] = 48_000.0 + i as f64;
            f.attitude_deg = [i as f64, -1.5, 0.25];
            f.phase = Phase::Bench as u8;
            f
        })
        .collect();
    parquet::write_parquet(&path, &frames, &FileMeta::new("x")).unwrap();
    let (back, _) = parquet::read_parquet::<TruthFrame>(&path).unwrap();
    assert_eq!(back.len(), frames.len());
    for (a, b) in frames.iter().zip(&back) {
        assert_eq!(a.seq, b.seq);
        assert_eq!(a.b_true_nt, b.b_true_nt);
        assert_eq!(a.attitude_deg, b.attitude_deg);
        assert_eq!(a.moment_true_am2.to_bits(), b.moment_true_am2.to_bits());
        assert_eq!(a.azimuth_true_deg.is_nan(), b.azimuth_true_deg.is_nan());
    }
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn good_csv() -> String {
    let frames: Vec<RawFrame> = (0..3).map(|i| RawFrame { seq: i, t_s: i as f64, ..Default::default() }).collect();
    let mut s = csv::header_line::<RawFrame>() + "\n";
    for f in &frames {
        s += &(csv::frame_line(f) + "\n");
    }
    s
}

#[test]
fn csv_errors_name_file_row_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let text = good_csv();

    let p = write(dir.path(), "missing.csv", &text.replacen("scalar_nt,", "", 1));
    match read_frames::<RawFrame>(&p) {
        Err(SchemaError::MissingColumn { column, path, .. }) => {
            assert_eq!(column, "scalar_nt");
            assert!(path.ends_with("missing.csv"));
        }
        other => panic!("expected MissingColumn, got {other:?}"),
    }

    let p = write(dir.path(), "unit.csv", &text.replacen("s2_y_nt", "s2_y_ut", 1));
    let e = read_frames::<RawFrame>(&p).unwrap_err();
    assert!(
        matches!(&e, SchemaError::WrongUnit { column, found, .. } if column == "s2_y_nt" && found == "s2_y_ut"),
        "{e}"
    );
    assert!(e.to_string().contains("nT"), "{e}");

    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[2] = lines[2].replacen(",", ",,", 1);
    let p = write(dir.path(), "broken.csv", &(lines.join("\n") + "\n"));
    let e = read_frames::<RawFrame>(&p).unwrap_err();
    assert!(matches!(&e, SchemaError::BrokenRow { row: 2, line: 3, .. }), "{e}");
    assert!(e.to_string().contains("broken.csv"), "{e}");

    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[3] = lines[3].replacen("idle", "flying", 1);
    let p = write(dir.path(), "phase.csv", &(lines.join("\n") + "\n"));
    let e = read_frames::<RawFrame>(&p).unwrap_err();
    assert!(
        matches!(&e, SchemaError::BadValue { row: 3, column, value, .. } if column == "phase" && value == "flying"),
        "{e}"
    );

    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[1] = lines[1].replacen("0,", "x1,", 1);
    let p = write(dir.path(), "seq.csv", &(lines.join("\n") + "\n"));
    let e = read_frames::<RawFrame>(&p).unwrap_err();
    assert!(matches!(&e, SchemaError::BadValue { row: 1, column, .. } if column == "seq"), "{e}");
}

#[test]
fn parquet_errors_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    // A raw-frame reader given a truth file: the first missing column is named.
    let p = dir.path().join("truth.parquet");
    parquet::write_parquet(&p, &[TruthFrame::default()], &FileMeta::new("x")).unwrap();
    let e = read_frames::<RawFrame>(&p).unwrap_err();
    assert!(matches!(&e, SchemaError::MissingColumn { column, .. } if column == "s1_x_nt"), "{e}");

    // A file cut short (a writer killed before its footer).
    let good = dir.path().join("good.parquet");
    parquet::write_parquet(&good, &[RawFrame::default(); 100], &FileMeta::new("x")).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let cut = write(dir.path(), "cut.parquet", "");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = read_frames::<RawFrame>(&cut).unwrap_err();
    assert!(matches!(e, SchemaError::Parquet { .. }), "{e}");
    assert!(e.to_string().contains("cut.parquet"));
}

#[test]
fn schema_carries_units_and_provenance() {
    let schema = magpipe_schemas::io::arrow_schema::<RawFrame>(&FileMeta::new("tmg-1"));
    let f = schema.field_with_name("s3_z_nt").unwrap();
    assert_eq!(f.metadata().get("unit").map(String::as_str), Some("nT"));
    assert_eq!(f.metadata().get("frame").map(String::as_str), Some("sensor3"));
    assert_eq!(schema.field_with_name("moment_am2").unwrap().metadata().get("unit").map(String::as_str), Some("A·m²"));
    let md = &schema.metadata;
    for key in [
        "magpipe.schema_version",
        "magpipe.software_version",
        "magpipe.instrument_id",
        "magpipe.calibration_id",
        "magpipe.created_utc",
    ] {
        assert!(md.contains_key(key), "{key}");
    }
}

#[test]
fn parquet_field_in_another_unit_is_refused() {
    use std::sync::Arc;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ut.parquet");
    let good = magpipe_schemas::io::arrow_schema::<RawFrame>(&FileMeta::new("x"));
    // Another tool wrote s1_y_nt with µT values and said so in the field metadata.
    let fields: Vec<arrow_schema::Field> = good
        .fields()
        .iter()
        .map(|f| {
            let mut f = f.as_ref().clone();
            if f.name() == "s1_y_nt" {
                f = f.with_metadata([("unit", "µT")]);
            }
            f
        })
        .collect();
    let schema = Arc::new(arrow_schema::Schema::new(fields));
    let batch = parquet::to_record_batch(&[RawFrame::default(); 3], &schema).unwrap();
    let mut w = ::parquet::arrow::ArrowWriter::try_new(std::fs::File::create(&p).unwrap(), schema, None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
    let e = read_frames::<RawFrame>(&p).unwrap_err();
    assert!(matches!(&e, SchemaError::WrongUnit { column, .. } if column == "s1_y_nt"), "{e}");
    assert!(e.to_string().contains("µT") && e.to_string().contains("ut.parquet"), "{e}");
}

#[test]
fn corrected_frames_round_trip_through_parquet_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("corrected.parquet");
    let frames: Vec<CorrectedFrame> = (0..500u64)
        .map(|i| {
            let x = i as f64;
            let mut f = CorrectedFrame { seq: i, t_s: x * 0.01, flags: (i % 3) as u32 * 0x200, ..Default::default() };
            f.b_nt = [[x, -x, 0.5 * x], [1.0, 2.0, 3.0], [f64::NAN; 3], [-0.0, f64::INFINITY, 1e-300]];
            f.centre_nt = [17_000.0 + x, 2_300.0, 48_000.0];
            f.gradient_nt_per_m = [x.sin(), x.cos(), 0.1, -0.2, 0.3];
            f.nss_nt_per_m = x.sqrt();
            f.phase = Phase::Survey as u8;
            f
        })
        .collect();
    parquet::write_parquet(&path, &frames, &FileMeta::new("x")).unwrap();
    let (back, _) = parquet::read_parquet::<CorrectedFrame>(&path).unwrap();
    assert_eq!(back.len(), frames.len());
    let bits = |f: &CorrectedFrame| -> Vec<u64> {
        f.b_nt
            .iter()
            .flatten()
            .chain(&f.centre_nt)
            .chain(&f.gradient_nt_per_m)
            .chain([&f.tensor_norm_nt_per_m, &f.nss_nt_per_m, &f.fit_residual_nt])
            .map(|v| v.to_bits())
            .collect()
    };
    for (a, b) in frames.iter().zip(&back) {
        assert_eq!((a.seq, a.flags, a.phase), (b.seq, b.flags, b.phase));
        assert_eq!(bits(a), bits(b));
    }
}
