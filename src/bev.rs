//! The bird's-eye-view input raster (SPEC §2): 5 x H0 x W0 float32, CHW.
//!
//! ## Frames
//! LiDAR points arrive in the KITTI velodyne frame (x forward, y left, z up) and are taken to the
//! ego frame with `x_e = -y_v`, `y_e = x_v`, `z_e = z_v + 1.73` (SPEC §1). History and route points
//! are already in the ego frame (x right, y forward, metres).
//!
//! ## Pixel of a point, and the edge convention
//! All mapping arithmetic is f64 (the f32 inputs are widened first), and only the final cell values
//! are rounded to f32. With `x_min = cfg.x_range[0]`, `y_max = cfg.y_range[1]`, `res = cfg.resolution`:
//!
//! * continuous pixel coordinates ([`ego_to_pixel`]): `col_f = (x - x_min) / res`,
//!   `row_f = (y_max - y) / res` (row 0 is the far front);
//! * a LiDAR point is **kept** iff all four of its values are finite,
//!   `x_min <= x_e < x_max`, `y_min <= y_e < y_max` (both ranges half-open, as SPEC writes
//!   `x ∈ [-32, 32)`, `y ∈ [-16, 32)`) and `z_min <= z_e <= z_max` (closed, SPEC `z_e ∈ [-2.5, 3.5]`);
//! * its cell is `col = floor(col_f)`, `row = floor(row_f)`, each clamped to the grid.
//!
//! Consequences for the paper preset (tested in `tests/bev_rasteriser.rs`):
//! * `x = -32` is kept (col 0); `x = 32` is dropped; the largest f32 below 32 lands in col 399.
//! * `y = 32` is dropped (it would be row 0); `y = -16` is kept and its row, `floor(48 / 0.16) = 300`,
//!   is clamped to 299, the only place where the clamp matters for this preset.
//! * A column edge belongs to the cell on its right (`x = k·0.16 - 32` → col k) and a row edge to
//!   the row below it in the image (`y = 32 - k·0.16` → row k), *as evaluated in f64 on the widened
//!   f32 value*: e.g. `0.48f32` is 0.4799999893, so it falls in col 202, not 203.
//! * The ego position (0, 0) is the cell (row 200, col 200).
//!
//! ## Channels
//! `CH_INTENSITY`: mean reflectance of the cell's kept points; `CH_HEIGHT`: max over the cell of
//! `(z_e - z_min) / (z_max - z_min)`, 0 for an empty cell; `CH_DENSITY`:
//! `min(1, ln(n + 1) / ln(density_saturation))`; `CH_ROUTE` / `CH_HISTORY`: 1 on the thick polyline
//! through the route / history points, else 0. Every channel is 0 in a cell without points (or line).
//!
//! ## Polylines
//! One OpenCV-exact `cv2.line(img, p, q, 1, thickness, LINE_8)` per consecutive pair of points, in
//! the given order ([`crate::thick_line::draw_line`]), with `thickness = int(line_width_m / res)`
//! ([`line_thickness_px`]) and end points `(int(col_f), int(row_f))`, i.e. the f64 pixel coordinates
//! truncated toward zero (not floored: -0.5 maps to 0, as Python's `int()` does). A list with fewer
//! than two points draws nothing; a pair with a non-finite end point is skipped.

use crate::config::BevConfig;
use crate::thick_line::draw_line;

/// Number of raster channels.
pub const CHANNELS: usize = 5;
/// Mean reflectance.
pub const CH_INTENSITY: usize = 0;
/// Max normalised height.
pub const CH_HEIGHT: usize = 1;
/// Log point density.
pub const CH_DENSITY: usize = 2;
/// Topometric route corridor.
pub const CH_ROUTE: usize = 3;
/// Past ego keyframes corridor.
pub const CH_HISTORY: usize = 4;

/// Height of the KITTI velodyne above the ground, metres: `z_e = z_v + LIDAR_HEIGHT_M`.
pub const LIDAR_HEIGHT_M: f64 = 1.73;

/// A `[5, height, width]` CHW float32 raster.
#[derive(Clone, Debug, PartialEq)]
pub struct Bev {
    pub height: usize,
    pub width: usize,
    /// `data[(c * height + row) * width + col]`.
    pub data: Vec<f32>,
}

impl Bev {
    /// An all-zero raster.
    pub fn zeros(height: usize, width: usize) -> Self {
        Bev { height, width, data: vec![0.0; CHANNELS * height * width] }
    }

    /// One channel plane, row-major `height x width`.
    pub fn channel(&self, c: usize) -> &[f32] {
        let n = self.height * self.width;
        &self.data[c * n..(c + 1) * n]
    }

    /// One channel plane, mutable.
    pub fn channel_mut(&mut self, c: usize) -> &mut [f32] {
        let n = self.height * self.width;
        &mut self.data[c * n..(c + 1) * n]
    }

    /// The value of channel `c` at (`row`, `col`).
    pub fn at(&self, c: usize, row: usize, col: usize) -> f32 {
        self.data[(c * self.height + row) * self.width + col]
    }
}

/// Thickness in pixels of the route / history corridors: `int(line_width_m / resolution)`
/// (12 for the paper preset, 6 for compact).
pub fn line_thickness_px(cfg: &BevConfig) -> i32 {
    (cfg.line_width_m / cfg.resolution + 1e-9) as i32
}

/// KITTI velodyne point (x fwd, y left, z up) to ego coordinates (x right, y fwd, z above ground), f64.
#[inline]
pub fn velo_to_ego(p: &[f32; 4]) -> [f64; 3] {
    [-(p[1] as f64), p[0] as f64, p[2] as f64 + LIDAR_HEIGHT_M]
}

/// Continuous pixel coordinates `(col, row)` of the ego-frame point (`x`, `y`):
/// `((x - x_min) / res, (y_max - y) / res)`, in f64, not clamped or rounded.
#[inline]
pub fn ego_to_pixel(cfg: &BevConfig, x: f64, y: f64) -> (f64, f64) {
    ((x - cfg.x_range[0]) / cfg.resolution, (cfg.y_range[1] - y) / cfg.resolution)
}

/// The cell `(row, col)` a velodyne-frame point falls in, or `None` when it is not kept
/// (non-finite, outside the x/y range or the z band). See the module docs for the exact convention.
#[inline]
pub fn point_cell(cfg: &BevConfig, p: &[f32; 4]) -> Option<(usize, usize)> {
    if !p.iter().all(|v| v.is_finite()) {
        return None;
    }
    let [x, y, z] = velo_to_ego(p);
    let inside = cfg.x_range[0] <= x
        && x < cfg.x_range[1]
        && cfg.y_range[0] <= y
        && y < cfg.y_range[1]
        && cfg.z_range[0] <= z
        && z <= cfg.z_range[1];
    if !inside || cfg.height == 0 || cfg.width == 0 {
        return None;
    }
    let (cf, rf) = ego_to_pixel(cfg, x, y);
    let col = (cf.floor().max(0.0) as usize).min(cfg.width - 1);
    let row = (rf.floor().max(0.0) as usize).min(cfg.height - 1);
    Some((row, col))
}

/// Draws the polyline `pts` (ego metres) into a `h x w` plane whose pixel grid is the BEV grid
/// scaled by (`sx`, `sy`): end points are `(int(col_f * sx), int(row_f * sy))`.
fn draw_polyline(plane: &mut [f32], h: usize, w: usize, cfg: &BevConfig, pts: &[[f64; 2]], scale: (f64, f64), thickness: i32) {
    let to_px = |p: &[f64; 2]| -> Option<(i32, i32)> {
        if !(p[0].is_finite() && p[1].is_finite()) {
            return None;
        }
        let (c, r) = ego_to_pixel(cfg, p[0], p[1]);
        // `as` truncates toward zero (and saturates), like Python's int() on the f64 value.
        Some(((c * scale.0) as i32, (r * scale.1) as i32))
    };
    for pair in pts.windows(2) {
        if let (Some(a), Some(b)) = (to_px(&pair[0]), to_px(&pair[1])) {
            draw_line(plane, h, w, a, b, thickness, 1.0);
        }
    }
}

/// The first value of a `[5, height, width]` raster outside 0–1 (NaN included), the range of
/// every channel (see the module docs): `(channel, row, column, value)`, the position computed
/// from `height` and `width`. A raster from [`rasterize`] has none when its points' reflectance
/// is on KITTI's 0–1 scale ([`crate::scene::Scene::check`] checks that);
/// [`crate::Predictor::predict`] refuses a raster that has one.
pub fn out_of_range(data: &[f32], height: usize, width: usize) -> Option<(usize, usize, usize, f32)> {
    let (plane, width) = ((height * width).max(1), width.max(1));
    let i = data.iter().position(|v| !(0.0..=1.0).contains(v))?;
    Some((i / plane, i % plane / width, i % width, data[i]))
}

/// A random `[5, height, width]` raster in the network's domain, for tests and benchmarks:
/// `init_normals(seed, "input.bev", 5·H·W)` clipped to 0–1, so about half the values are 0 and a
/// sixth are 1, as in a sparse real raster (`train/init_weights.py`'s `synthetic_bev`, which the
/// PyTorch goldens were made from, bit for bit).
pub fn synthetic(seed: u64, height: usize, width: usize) -> Vec<f32> {
    let mut data = crate::rng::init_normals(seed, "input.bev", 5 * height * width);
    data.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
    data
}

/// Rasterises one scene (SPEC §2).
///
/// * `points`: LiDAR points in the KITTI velodyne frame (x, y, z, reflectance, the reflectance on
///   KITTI's 0–1 scale), the sensor [`LIDAR_HEIGHT_M`] above the ground as KITTI's was; points
///   are not checked here (non-finite ones are dropped silently): [`crate::scene::Scene::new`]
///   and the file loaders refuse bad ones.
/// * `history`: past ego keyframes in the ego frame, oldest → newest, without the current position.
/// * `route`: route points in the ego frame, in travel order.
pub fn rasterize(cfg: &BevConfig, points: &[[f32; 4]], history: &[[f64; 2]], route: &[[f64; 2]]) -> Bev {
    let mut bev = Bev::zeros(cfg.height, cfg.width);
    rasterize_into(cfg, points, history, route, &mut bev, &mut RasterScratch::default());
    bev
}

/// The per-cell sums [`rasterize_into`] gathers the points in, kept by a caller that
/// rasterises frame after frame.
#[derive(Clone, Debug, Default)]
pub struct RasterScratch {
    count: Vec<u32>,
    refl_sum: Vec<f64>,
    hmax: Vec<f64>,
}

/// [`rasterize`] into `bev` (set to the grid and overwritten), gathering in `scratch`: a loop
/// that keeps both allocates nothing after its first frame.
pub fn rasterize_into(
    cfg: &BevConfig,
    points: &[[f32; 4]],
    history: &[[f64; 2]],
    route: &[[f64; 2]],
    bev: &mut Bev,
    scratch: &mut RasterScratch,
) {
    let (h, w) = (cfg.height, cfg.width);
    let n_cells = h * w;
    (bev.height, bev.width) = (h, w);
    bev.data.clear();
    bev.data.resize(CHANNELS * n_cells, 0.0);
    let RasterScratch { count, refl_sum, hmax } = scratch;
    for (v, fill) in [(&mut *refl_sum, 0.0), (&mut *hmax, f64::NEG_INFINITY)] {
        v.clear();
        v.resize(n_cells, fill);
    }
    count.clear();
    count.resize(n_cells, 0);
    let z_span = cfg.z_range[1] - cfg.z_range[0];
    for p in points {
        if let Some((row, col)) = point_cell(cfg, p) {
            let i = row * w + col;
            count[i] += 1;
            refl_sum[i] += p[3] as f64;
            let z_e = p[2] as f64 + LIDAR_HEIGHT_M;
            let hv = (z_e - cfg.z_range[0]) / z_span;
            if hv > hmax[i] {
                hmax[i] = hv;
            }
        }
    }
    let ln_sat = cfg.density_saturation.ln();
    for i in 0..n_cells {
        let n = count[i];
        if n == 0 {
            continue;
        }
        bev.data[CH_INTENSITY * n_cells + i] = (refl_sum[i] / n as f64) as f32;
        bev.data[CH_HEIGHT * n_cells + i] = hmax[i] as f32;
        bev.data[CH_DENSITY * n_cells + i] = ((n as f64 + 1.0).ln() / ln_sat).min(1.0) as f32;
    }
    let t = line_thickness_px(cfg);
    draw_polyline(bev.channel_mut(CH_ROUTE), h, w, cfg, route, (1.0, 1.0), t);
    draw_polyline(bev.channel_mut(CH_HISTORY), h, w, cfg, history, (1.0, 1.0), t);
}

/// The road-segmentation training target: the ground-truth `path` (past + future, in order, ego
/// metres) drawn with `thickness` px on the `out_hw = (H1, W1)` grid (75 x 100 for the paper
/// preset, thickness 3), row-major. End points are `int(col_f * W1 / W0)`, `int(row_f * H1 / H0)`
/// with (`col_f`, `row_f`) the f64 BEV pixel coordinates ([`ego_to_pixel`]), i.e. the scaled
/// coordinate is truncated, not the full-resolution pixel.
pub fn road_target(cfg: &BevConfig, out_hw: (usize, usize), path: &[[f64; 2]], thickness: i32) -> Vec<f32> {
    let (oh, ow) = out_hw;
    let mut plane = vec![0.0f32; oh * ow];
    if cfg.height == 0 || cfg.width == 0 {
        return plane;
    }
    let scale = (ow as f64 / cfg.width as f64, oh as f64 / cfg.height as f64);
    draw_polyline(&mut plane, oh, ow, cfg, path, scale, thickness);
    plane
}
