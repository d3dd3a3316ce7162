//! One scene's raw inputs (scan, history, route) as files, validated, and the raster they make.

use std::path::Path;

use crate::bev::{self, Bev};
use crate::config::BevConfig;
use crate::error::{Error, Result};
use crate::kitti;
use crate::weights::TensorFile;
use crate::xy_csv;

/// A LiDAR scan in the KITTI velodyne frame plus the ego-frame history and route polylines.
#[derive(Clone, Debug)]
pub struct Scene {
    pub points: Vec<[f32; 4]>,
    /// Past keyframes, oldest → newest, excluding the current position.
    pub history: Vec<[f64; 2]>,
    /// The topometric route in travel order.
    pub route: Vec<[f64; 2]>,
}

impl Scene {
    /// Reads a velodyne `.bin` and two `x,y` CSV files, refusing anything malformed.
    pub fn load(scan: &Path, history: &Path, route: &Path) -> Result<Self> {
        let points = kitti::read_velodyne(scan)?;
        let history = xy_csv::read_xy_csv(history)?;
        let route_pts = xy_csv::read_xy_csv(route)?;
        if route_pts.len() < 2 {
            return Err(Error::input(route, format!("a route needs at least 2 points, got {}", route_pts.len())));
        }
        Ok(Scene { points, history, route: route_pts })
    }

    pub fn rasterize(&self, cfg: &BevConfig) -> Bev {
        bev::rasterize(cfg, &self.points, &self.history, &self.route)
    }

    /// [`Scene::rasterize`], refusing a route, or a history of two or more points, that draws no
    /// pixel on the grid: points given in another frame than the ego's (world or map
    /// coordinates), or far outside the raster, would otherwise leave the channel empty and the
    /// prediction silently blind to it. `history` and `route` name the files the points were read
    /// from, for the error.
    pub fn rasterize_checked(&self, cfg: &BevConfig, history: &Path, route: &Path) -> Result<Bev> {
        let raster = self.rasterize(cfg);
        let frame = format!(
            "expected x,y in metres in the ego frame (x right, y forward), crossing the grid x in [{}, {}), y in [{}, {})",
            cfg.x_range[0], cfg.x_range[1], cfg.y_range[0], cfg.y_range[1]
        );
        let blank = |ch: usize| raster.channel(ch).iter().all(|&v| v == 0.0);
        if blank(bev::CH_ROUTE) {
            return Err(Error::input(route, format!("the route draws no pixel on the grid: {frame}")));
        }
        if self.history.len() >= 2 && blank(bev::CH_HISTORY) {
            return Err(Error::input(history, format!("the history draws no pixel on the grid: {frame}")));
        }
        Ok(raster)
    }
}

/// Reads the tensor `bev` `[5, H, W]` of a raster file written by `topodiffuser bev`, refusing
/// values outside the rasteriser's range, 0 to 1 in every channel.
pub fn read_bev_file(path: &Path, cfg: &BevConfig) -> Result<Vec<f32>> {
    let data = TensorFile::open(path)?.f32("bev", &[5, cfg.height, cfg.width])?;
    if let Some(i) = data.iter().position(|v| !(0.0..=1.0).contains(v)) {
        let plane = cfg.height * cfg.width;
        let (ch, at) = (i / plane, i % plane);
        return Err(Error::input(
            path,
            format!("tensor `bev`: channel {ch}, row {}, column {} is {}: expected 0 to 1", at / cfg.width, at % cfg.width, data[i]),
        ));
    }
    Ok(data)
}
