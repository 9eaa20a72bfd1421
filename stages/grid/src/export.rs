//! The geo stream as line data for the tools geophysicists hand it to:
//! ASEG-GDF2 (`.dat` + `.dfn`: Oasis montaj, Intrepid, Geoscience
//! Australia's tools), Geosoft XYZ and CSV, one record per frame with its
//! line (the stream's `line`; 0 in the turns), its UTM position and the units
//! in the definitions.

use std::io::Write;
use std::path::{Path, PathBuf};

use magpipe_schemas::GeoFrame;

use crate::GridError;
use crate::utm::Zone;

/// The formats written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Gdf2,
    Xyz,
    Csv,
}

impl std::str::FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "gdf2" => Ok(Self::Gdf2),
            "xyz" => Ok(Self::Xyz),
            "csv" => Ok(Self::Csv),
            other => Err(format!("`{other}`: the formats are gdf2, xyz and csv")),
        }
    }
}

/// GDF2's null and what the other formats write for a missing value.
pub const NULL: f64 = -99_999.0;

/// One exported channel: GDF2 name, CSV name, unit, format width and
/// decimals (`None`: an integer), description, value.
struct Channel {
    name: &'static str,
    csv: &'static str,
    unit: &'static str,
    width: usize,
    decimals: Option<usize>,
    what: &'static str,
    value: fn(&Row) -> f64,
}

/// A frame and what is added to it for export.
struct Row<'a> {
    g: &'a GeoFrame,
    line: u32,
    utm: [f64; 2],
}

const CHANNELS: [Channel; 17] = [
    Channel {
        name: "LINE",
        csv: "line",
        unit: "",
        width: 7,
        decimals: None,
        what: "Line number (0 in a turn)",
        value: |r| f64::from(r.line),
    },
    Channel {
        name: "FIDUCIAL",
        csv: "fiducial",
        unit: "",
        width: 11,
        decimals: None,
        what: "Frame sequence number",
        value: |r| r.g.seq as f64,
    },
    Channel {
        name: "TIME",
        csv: "t_s",
        unit: "s",
        width: 13,
        decimals: Some(3),
        what: "Time since the session start",
        value: |r| r.g.t_s,
    },
    Channel {
        name: "EASTING",
        csv: "easting_m",
        unit: "m",
        width: 13,
        decimals: Some(3),
        what: "UTM easting in the zone of the first placed frame",
        value: |r| r.utm[0],
    },
    Channel {
        name: "NORTHING",
        csv: "northing_m",
        unit: "m",
        width: 14,
        decimals: Some(3),
        what: "UTM northing in the zone of the first placed frame",
        value: |r| r.utm[1],
    },
    Channel {
        name: "LATITUDE",
        csv: "lat_deg",
        unit: "deg",
        width: 15,
        decimals: Some(9),
        what: "WGS84 latitude",
        value: |r| r.g.geodetic[0],
    },
    Channel {
        name: "LONGITUDE",
        csv: "lon_deg",
        unit: "deg",
        width: 15,
        decimals: Some(9),
        what: "WGS84 longitude",
        value: |r| r.g.geodetic[1],
    },
    Channel {
        name: "HEIGHT",
        csv: "height_m",
        unit: "m",
        width: 11,
        decimals: Some(3),
        what: "WGS84 ellipsoidal height",
        value: |r| r.g.geodetic[2],
    },
    Channel {
        name: "ANOMALY",
        csv: "anomaly_total_nt",
        unit: "nT",
        width: 12,
        decimals: Some(3),
        what: "Total-field anomaly",
        value: |r| r.g.anomaly_total_nt,
    },
    Channel {
        name: "NSS",
        csv: "nss_nt_per_m",
        unit: "nT/m",
        width: 11,
        decimals: Some(3),
        what: "Normalised source strength",
        value: |r| r.g.nss_nt_per_m,
    },
    Channel {
        name: "GNN",
        csv: "gradient_nn_nt_per_m",
        unit: "nT/m",
        width: 11,
        decimals: Some(3),
        what: "Gradient tensor dBn/dn (NED)",
        value: |r| r.g.gradient_ned_nt_per_m[0],
    },
    Channel {
        name: "GNE",
        csv: "gradient_ne_nt_per_m",
        unit: "nT/m",
        width: 11,
        decimals: Some(3),
        what: "Gradient tensor dBn/de (NED)",
        value: |r| r.g.gradient_ned_nt_per_m[1],
    },
    Channel {
        name: "GND",
        csv: "gradient_nd_nt_per_m",
        unit: "nT/m",
        width: 11,
        decimals: Some(3),
        what: "Gradient tensor dBn/dd (NED)",
        value: |r| r.g.gradient_ned_nt_per_m[2],
    },
    Channel {
        name: "GEE",
        csv: "gradient_ee_nt_per_m",
        unit: "nT/m",
        width: 11,
        decimals: Some(3),
        what: "Gradient tensor dBe/de (NED)",
        value: |r| r.g.gradient_ned_nt_per_m[3],
    },
    Channel {
        name: "GED",
        csv: "gradient_ed_nt_per_m",
        unit: "nT/m",
        width: 11,
        decimals: Some(3),
        what: "Gradient tensor dBe/dd (NED)",
        value: |r| r.g.gradient_ned_nt_per_m[4],
    },
    Channel {
        name: "GDD",
        csv: "gradient_dd_nt_per_m",
        unit: "nT/m",
        width: 11,
        decimals: Some(3),
        what: "Gradient tensor dBd/dd (NED) = -GNN-GEE",
        value: |r| -r.g.gradient_ned_nt_per_m[0] - r.g.gradient_ned_nt_per_m[3],
    },
    Channel {
        name: "FLAGS",
        csv: "flags",
        unit: "",
        width: 8,
        decimals: None,
        what: "magpipe frame flags (bit 11 = no navigation)",
        value: |r| f64::from(r.g.flags),
    },
];

impl Channel {
    fn cell(&self, v: f64) -> String {
        let v = if v.is_finite() { v } else { NULL };
        match self.decimals {
            Some(d) => format!("{v:>w$.d$}", w = self.width),
            None => format!("{:>w$}", v.round() as i64, w = self.width),
        }
    }

    fn gdf2_format(&self) -> String {
        match self.decimals {
            Some(d) => format!("F{}.{d}", self.width),
            None => format!("I{}", self.width),
        }
    }
}

/// Writes `frames` (the geo stream, in order) as `format` into `dir`,
/// named `stem.*`; returns the files written.
pub fn export(frames: &[GeoFrame], format: Format, dir: &Path, stem: &str) -> Result<Vec<PathBuf>, GridError> {
    std::fs::create_dir_all(dir).map_err(|e| GridError::Io { path: dir.to_path_buf(), source: e })?;
    let zone = frames
        .iter()
        .find(|g| g.geodetic[0].is_finite() && g.geodetic[1].is_finite())
        .map(|g| Zone::of(g.geodetic[0], g.geodetic[1]));
    let rows = frames.iter().map(|g| Row {
        g,
        line: g.line,
        utm: match zone {
            Some(z) if g.geodetic[0].is_finite() => z.project(g.geodetic[0], g.geodetic[1]),
            _ => [f64::NAN; 2],
        },
    });
    let crs = zone.map_or("no geodetic position".to_string(), |z| {
        format!("WGS 84 / UTM zone {}{} (EPSG:{})", z.number, if z.north { "N" } else { "S" }, z.epsg())
    });
    let path = |ext: &str| dir.join(format!("{stem}.{ext}"));
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |e: std::io::Error| GridError::Io { path: p.clone(), source: e }
    };
    let open = |p: &Path| std::fs::File::create(p).map(std::io::BufWriter::new).map_err(io(p));
    match format {
        Format::Gdf2 => {
            let (dat, dfn) = (path("dat"), path("dfn"));
            let mut d = open(&dat)?;
            let failed = io(&dat);
            for r in rows {
                let line: String = CHANNELS.iter().map(|c| c.cell((c.value)(&r))).collect();
                writeln!(d, "{line}").map_err(&failed)?;
            }
            d.flush().map_err(&failed)?;
            let mut f = open(&dfn)?;
            // The zone goes in the easting's and northing's names: a
            // definition's name may hold neither `:` nor `,`.
            let zone_name = crs.replace([':', ','], " ");
            let mut text = String::from("DEFN   ST=RECD,RT=COMM;RT:A4;COMMENTS:A76\n");
            for (k, c) in CHANNELS.iter().enumerate() {
                let unit = if c.unit.is_empty() { String::new() } else { format!("UNITS={}, ", c.unit) };
                let what = if c.unit == "m" && c.name.ends_with("ING") {
                    format!("{} {zone_name}", c.what)
                } else {
                    c.what.to_string()
                };
                text += &format!(
                    "DEFN {} ST=RECD,RT=;{}:{}:{unit}NULL={NULL}, NAME={what}\n",
                    k + 1,
                    c.name,
                    c.gdf2_format()
                );
            }
            text += &format!("DEFN {} ST=RECD,RT=;END DEFN\n", CHANNELS.len() + 1);
            f.write_all(text.as_bytes()).and_then(|_| f.flush()).map_err(io(&dfn))?;
            Ok(vec![dat, dfn])
        }
        Format::Xyz => {
            let xyz = path("xyz");
            let mut f = open(&xyz)?;
            let failed = io(&xyz);
            let mut head = format!("/ magpipe geo stream, {crs}; turns (line 0) left out; missing values {NULL}\n/");
            for c in &CHANNELS[1..] {
                head +=
                    &format!(" {}{}", c.name, if c.unit.is_empty() { String::new() } else { format!("[{}]", c.unit) });
            }
            writeln!(f, "{head}").map_err(&failed)?;
            let mut current = 0;
            for r in rows.filter(|r| r.line > 0) {
                if r.line != current {
                    current = r.line;
                    writeln!(f, "Line {current}").map_err(&failed)?;
                }
                let line: String = CHANNELS[1..].iter().map(|c| c.cell((c.value)(&r))).collect();
                writeln!(f, "{line}").map_err(&failed)?;
            }
            f.flush().map_err(&failed)?;
            Ok(vec![xyz])
        }
        Format::Csv => {
            let csv = path("csv");
            let mut f = open(&csv)?;
            let failed = io(&csv);
            let head: Vec<&str> = CHANNELS.iter().map(|c| c.csv).collect();
            writeln!(f, "{}", head.join(",")).map_err(&failed)?;
            for r in rows {
                // An empty cell where a value is missing (pandas reads NaN).
                let cells: Vec<String> = CHANNELS
                    .iter()
                    .map(|c| (c.value)(&r))
                    .zip(&CHANNELS)
                    .map(|(v, c)| if v.is_finite() { c.cell(v).trim().to_string() } else { String::new() })
                    .collect();
                writeln!(f, "{}", cells.join(",")).map_err(&failed)?;
            }
            f.flush().map_err(&failed)?;
            Ok(vec![csv])
        }
    }
}
