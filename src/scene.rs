//! One scene's raw inputs (scan, history, route) as files, validated, and the raster they make.

use std::path::Path;

use crate::bev::{self, Bev, RasterScratch};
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

/// How far from the ego a history or route point may be, in metres: far past any route a map
/// gives (a few hundred metres), and far inside the rasteriser's integer pixel range (a point
/// past ≈ 3·10⁸ m would saturate to a wrong pixel and draw a wrong line on the grid).
pub const MAX_POLYLINE_M: f64 = 1e6;

impl Scene {
    /// A scene from points and polylines already in memory (a live sensor's, say), refusing what
    /// [`Scene::check`] refuses.
    pub fn new(points: Vec<[f32; 4]>, history: Vec<[f64; 2]>, route: Vec<[f64; 2]>) -> Result<Self> {
        let scene = Scene { points, history, route };
        scene.check()?;
        Ok(scene)
    }

    /// Refuses no points, a non-finite value, a reflectance off KITTI's 0–1 scale, a polyline
    /// point farther than [`MAX_POLYLINE_M`], a route of fewer than 2 points and a history of
    /// one (a polyline of one point draws nothing, as OpenCV's, which the model was trained
    /// with). The errors name the field (`points`, `history`, `route`) and the point. Allocates
    /// nothing unless it refuses, so a loop that refills one scene's fields can afford it
    /// ([`Scene::rasterize_checked_into`] runs it).
    pub fn check(&self) -> Result<()> {
        if self.points.is_empty() {
            return Err(Error::arg("points", "an empty scan: expected the LiDAR's points"));
        }
        if let Some((i, what)) = self.points.iter().enumerate().find_map(|(i, p)| kitti::point_problem(p).map(|w| (i, w))) {
            return Err(Error::arg("points", format!("point {i} {what}")));
        }
        for (name, line) in [("history", &self.history), ("route", &self.route)] {
            if let Some(i) = line.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
                return Err(Error::arg(name, format!("point {i} is {:?}: expected finite x, y in metres", line[i])));
            }
            if let Some(i) = line.iter().position(|p| p.iter().any(|v| v.abs() > MAX_POLYLINE_M)) {
                return Err(Error::arg(
                    name,
                    format!("point {i} is {:?}, more than {MAX_POLYLINE_M} m away: expected x, y in metres in the ego frame", line[i]),
                ));
            }
        }
        if let Some(what) = short_route(&self.route) {
            return Err(Error::arg("route", what));
        }
        if self.history.len() == 1 {
            return Err(Error::arg("history", "one point draws no line: expected no points, or at least 2 (past keyframes, oldest first)"));
        }
        Ok(())
    }

    /// Reads a velodyne `.bin` and two `x,y` CSV files (the history's may have no rows),
    /// refusing anything malformed and what [`Scene::check`] refuses, under the file's name.
    pub fn load(scan: &Path, history: &Path, route: &Path) -> Result<Self> {
        let scene =
            Scene { points: kitti::read_velodyne(scan)?, history: xy_csv::read_xy_csv(history)?, route: xy_csv::read_xy_csv(route)? };
        scene.check().map_err(|e| in_files(e, scan, history, route))?;
        Ok(scene)
    }

    /// The scene's BEV raster (SPEC §2).
    pub fn rasterize(&self, cfg: &BevConfig) -> Bev {
        bev::rasterize(cfg, &self.points, &self.history, &self.route)
    }

    /// [`Scene::rasterize`], refusing what [`Scene::check`] refuses (the fields are public, so a
    /// loop may have refilled them since [`Scene::new`]) and a scan, a route or a non-empty
    /// history that draws no pixel on the grid: points given in another frame than the ego's
    /// (world or map coordinates), in other units (millimetres), or far outside the raster, would
    /// otherwise leave the channel empty and the prediction silently blind to it. The error is
    /// [`Error::Arg`] named `points`, `route` or `history`.
    pub fn rasterize_checked(&self, cfg: &BevConfig) -> Result<Bev> {
        let mut raster = Bev::zeros(cfg.height, cfg.width);
        self.rasterize_checked_into(cfg, &mut raster, &mut RasterScratch::default())?;
        Ok(raster)
    }

    /// [`Scene::rasterize_checked`] into `raster`, gathering in `scratch` ([`bev::rasterize_into`]):
    /// a loop that keeps both allocates nothing after its first frame.
    pub fn rasterize_checked_into(&self, cfg: &BevConfig, raster: &mut Bev, scratch: &mut RasterScratch) -> Result<()> {
        self.check()?;
        bev::rasterize_into(cfg, &self.points, &self.history, &self.route, raster, scratch);
        let blank = |ch: usize| raster.channel(ch).iter().all(|&v| v == 0.0);
        let frame = || {
            format!(
                "expected x,y in metres in the ego frame (x right, y forward), crossing the grid x in [{}, {}), y in [{}, {})",
                cfg.x_range[0], cfg.x_range[1], cfg.y_range[0], cfg.y_range[1]
            )
        };
        if blank(bev::CH_DENSITY) {
            return Err(Error::arg(
                "points",
                format!(
                    "none of the scan's {} points falls on the grid with a height in [{}, {}] m: expected x, y, z in metres in \
                     the velodyne frame (x forward, y left), crossing the grid (ego x in [{}, {}), y in [{}, {}))",
                    self.points.len(),
                    cfg.z_range[0],
                    cfg.z_range[1],
                    cfg.x_range[0],
                    cfg.x_range[1],
                    cfg.y_range[0],
                    cfg.y_range[1]
                ),
            ));
        }
        if blank(bev::CH_ROUTE) {
            return Err(Error::arg("route", format!("the route draws no pixel on the grid: {}", frame())));
        }
        if self.history.len() >= 2 && blank(bev::CH_HISTORY) {
            return Err(Error::arg("history", format!("the history draws no pixel on the grid: {}", frame())));
        }
        Ok(())
    }
}

/// `e` under the file its field came from, for a scene read from files: an [`Error::Arg`] named
/// `points`, `history` or `route` (as [`Scene::check`] and [`Scene::rasterize_checked`] name
/// them) becomes an [`Error::Input`] naming the scan, history or route file.
pub fn in_files(e: Error, scan: &Path, history: &Path, route: &Path) -> Error {
    match e {
        Error::Arg { name: "points", what } => Error::input(scan, what),
        Error::Arg { name: "history", what } => Error::input(history, what),
        Error::Arg { name: "route", what } => Error::input(route, what),
        other => other,
    }
}

/// What is wrong with a route too short to draw: a polyline needs two points.
fn short_route(route: &[[f64; 2]]) -> Option<String> {
    (route.len() < 2).then(|| format!("a route needs at least 2 points, got {}", route.len()))
}

/// Reads the tensor `bev` `[5, H, W]` of a raster file written by `topodiffuser bev`, refusing
/// values outside the rasteriser's range, 0 to 1 in every channel, a blank route channel (as
/// [`Scene::rasterize_checked`] does), and a file whose metadata records another grid than
/// `cfg` (a raster of the same size at another resolution or extent would be read as this one).
pub fn read_bev_file(path: &Path, cfg: &BevConfig) -> Result<Vec<f32>> {
    let file = TensorFile::open(path)?;
    if let Some(json) = file.metadata.get(crate::weights::META_CONFIG) {
        // Only the grid matters here: the rest of the config that wrote the raster may be another
        // model's, or another version's.
        let grid = serde_json::from_str::<serde_json::Value>(json).ok().and_then(|c| c.get("bev").cloned());
        let theirs: BevConfig = grid
            .ok_or_else(|| "expected JSON with a `bev` object".to_string())
            .and_then(|g| serde_json::from_value(g).map_err(|e| e.to_string()))
            .map_err(|e| Error::input(path, format!("metadata `config`, field `bev`: {e}")))?;
        let differ = bev_fields_differing(cfg, &theirs);
        if !differ.is_empty() {
            return Err(Error::input(path, format!("the raster's grid differs from the model's: {}", differ.join(", "))));
        }
    }
    let data = file.f32("bev", &[5, cfg.height, cfg.width])?;
    if let Some((ch, row, col, v)) = bev::out_of_range(&data, cfg.height, cfg.width) {
        return Err(Error::input(path, format!("tensor `bev`: channel {ch}, row {row}, column {col} is {v}: expected 0 to 1")));
    }
    let cells = cfg.height * cfg.width;
    if data[bev::CH_ROUTE * cells..][..cells].iter().all(|&v| v == 0.0) {
        return Err(Error::input(path, format!("tensor `bev`: the route channel ({}) is blank: expected the route drawn", bev::CH_ROUTE)));
    }
    Ok(data)
}

/// The fields of `theirs` that differ from `ours`, as `field ours vs theirs`.
pub fn bev_fields_differing(ours: &BevConfig, theirs: &BevConfig) -> Vec<String> {
    let (ours, theirs) = (serde_json::to_value(ours).expect("a BevConfig serialises"), serde_json::to_value(theirs).expect("serialises"));
    (ours.as_object().expect("a struct").iter())
        .filter(|(field, v)| theirs.get(field.as_str()) != Some(*v))
        .map(|(field, v)| format!("bev.{field} {v} vs {}", theirs[field.as_str()]))
        .collect()
}
