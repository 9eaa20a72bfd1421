//! One map as a GeoTIFF: Float32, north up, the pixel's corner tied to its
//! UTM coordinates, the zone's EPSG code, GDAL's nodata value.

use std::path::Path;

use tiff::encoder::{TiffEncoder, colortype::Gray32Float};
use tiff::tags::Tag;

use crate::GridError;
use crate::utm::Zone;

/// Written where a node is outside the surveyed area.
pub const NODATA: f32 = -99_999.0;

/// Where the raster lies: its north-west corner and the cell, m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    pub zone: Zone,
    pub west_m: f64,
    pub north_m: f64,
    pub cell_m: f64,
    pub columns: usize,
    pub rows: usize,
}

impl Placement {
    /// Easting and northing of the centre of pixel (`row`, `column`).
    pub fn centre_m(&self, row: usize, column: usize) -> [f64; 2] {
        [self.west_m + (column as f64 + 0.5) * self.cell_m, self.north_m - (row as f64 + 0.5) * self.cell_m]
    }
}

/// Writes `values` (row by row from the north, NaN outside the area) to
/// `path`, described by `description` (the quantity and its unit).
pub fn write(path: &Path, at: &Placement, values: &[f64], description: &str) -> Result<(), GridError> {
    let err = |e: tiff::TiffError| GridError::Write { path: path.to_path_buf(), why: e.to_string() };
    let file = std::fs::File::create(path).map_err(|e| GridError::Io { path: path.to_path_buf(), source: e })?;
    let mut tiff = TiffEncoder::new(std::io::BufWriter::new(file)).map_err(err)?;
    let mut image = tiff.new_image::<Gray32Float>(at.columns as u32, at.rows as u32).map_err(err)?;
    let dir = image.encoder();
    dir.write_tag(Tag::ModelPixelScaleTag, &[at.cell_m, at.cell_m, 0.0][..]).map_err(err)?;
    // Pixel (0, 0)'s corner is the raster's north-west corner.
    dir.write_tag(Tag::ModelTiepointTag, &[0.0, 0.0, 0.0, at.west_m, at.north_m, 0.0][..]).map_err(err)?;
    // GeoKey directory (GeoTIFF 1.1): version 1.1.0, then key, location (0:
    // the value itself), count, value — a projected model, pixels as areas,
    // the zone's EPSG code, metres.
    let keys: [u16; 20] = [1, 1, 0, 4, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, at.zone.epsg(), 3076, 0, 1, 9001];
    dir.write_tag(Tag::GeoKeyDirectoryTag, &keys[..]).map_err(err)?;
    dir.write_tag(Tag::GdalNodata, &*format!("{NODATA}")).map_err(err)?;
    dir.write_tag(Tag::ImageDescription, description).map_err(err)?;
    dir.write_tag(Tag::Software, concat!("magpipe ", env!("CARGO_PKG_VERSION"))).map_err(err)?;
    let data: Vec<f32> = values.iter().map(|&v| if v.is_finite() { v as f32 } else { NODATA }).collect();
    image.write_data(&data).map_err(err)
}

/// A map read back: where it lies, its values (row by row from the north,
/// NaN where it holds nodata) and what it holds.
#[derive(Debug, Clone, PartialEq)]
pub struct Raster {
    pub placement: Placement,
    pub values: Vec<f64>,
    pub description: String,
}

impl Raster {
    /// The value at pixel (`row`, `column`).
    pub fn at(&self, row: usize, column: usize) -> f64 {
        self.values[row * self.placement.columns + column]
    }
}

/// Reads a map that [`write`] wrote (a north-up Float32 GeoTIFF in a UTM
/// zone); another layout is refused, naming what it has.
pub fn read(path: &Path) -> Result<Raster, GridError> {
    use tiff::decoder::{Decoder, DecodingResult};
    let bad = |why: String| GridError::Read { path: path.to_path_buf(), why };
    let err = |e: tiff::TiffError| bad(e.to_string());
    let file = std::fs::File::open(path).map_err(|e| GridError::Io { path: path.to_path_buf(), source: e })?;
    let mut tiff = Decoder::new(std::io::BufReader::new(file)).map_err(err)?;
    let (columns, rows) = tiff.dimensions().map_err(err)?;
    let scale = tiff.get_tag_f64_vec(Tag::ModelPixelScaleTag).map_err(err)?;
    let tie = tiff.get_tag_f64_vec(Tag::ModelTiepointTag).map_err(err)?;
    let keys = tiff.get_tag_u16_vec(Tag::GeoKeyDirectoryTag).map_err(err)?;
    let description = tiff.get_tag_ascii_string(Tag::ImageDescription).unwrap_or_default();
    if scale.len() < 2 || scale[0] != scale[1] || tie.len() < 6 || tie[0] != 0.0 || tie[1] != 0.0 {
        return Err(bad(format!(
            "not a north-up raster of square cells tied at its corner: scale {scale:?}, tie point {tie:?}"
        )));
    }
    // Key 3072 (ProjectedCSTypeGeoKey), its value in place.
    let epsg = keys.chunks(4).skip(1).find(|k| k.len() == 4 && k[0] == 3072 && k[1] == 0).map(|k| k[3]);
    let zone = match epsg {
        Some(code @ 32601..=32660) => Zone { number: (code - 32600) as u8, north: true },
        Some(code @ 32701..=32760) => Zone { number: (code - 32700) as u8, north: false },
        other => return Err(bad(format!("not in a WGS 84 / UTM zone: projected CRS {other:?}"))),
    };
    let data = match tiff.read_image().map_err(err)? {
        DecodingResult::F32(v) => v,
        _ => return Err(bad("not Float32".into())),
    };
    let values = data.iter().map(|&v| if v == NODATA || !v.is_finite() { f64::NAN } else { f64::from(v) }).collect();
    let placement = Placement {
        zone,
        west_m: tie[3],
        north_m: tie[4],
        cell_m: scale[0],
        columns: columns as usize,
        rows: rows as usize,
    };
    Ok(Raster { placement, values, description })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_map_reads_back_where_it_was_written() {
        let dir = tempfile::tempdir().unwrap();
        let at = Placement {
            zone: Zone { number: 37, north: true },
            west_m: 412_345.25,
            north_m: 6_180_000.5,
            cell_m: 0.5,
            columns: 3,
            rows: 2,
        };
        let values = [1.5, f64::NAN, -2.25, 4.0, 5.0, 1e3];
        let path = dir.path().join("m.tif");
        write(&path, &at, &values, "test, nT").unwrap();
        let r = read(&path).unwrap();
        assert_eq!(r.placement, at);
        assert_eq!(r.description, "test, nT");
        assert!(r.at(0, 1).is_nan());
        assert_eq!((r.at(0, 0), r.at(0, 2), r.at(1, 2)), (1.5, -2.25, 1e3));
        // Another zone's code, in the southern hemisphere.
        let south = Placement { zone: Zone { number: 1, north: false }, ..at };
        write(&path, &south, &values, "s").unwrap();
        assert_eq!(read(&path).unwrap().placement.zone, south.zone);
    }
}
