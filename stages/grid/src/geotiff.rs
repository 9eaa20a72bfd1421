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
