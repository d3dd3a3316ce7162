//! The predictor embedded in an application: loaded once, moved to the thread that predicts,
//! fed each frame's scan, history and route from memory, rasterising into one kept raster and
//! predicting into one kept `Prediction` (after the first frames, neither allocates anything of
//! this crate's; README, "Library").
//!
//! The frames here are the real HDL-64E scan of KITTI 07 frame 0 with its history and route
//! (data/examples/07_000000), read from files once and handed over as a sensor driver and a
//! planner would hand theirs.
//! Run: `cargo run --release --example embed`

use std::path::Path;
use std::time::Instant;

use topodiffuser::bev::{Bev, RasterScratch};
use topodiffuser::scene::Scene;
use topodiffuser::{kitti, xy_csv, BackendChoice, Noise, PredictOptions, Prediction, Predictor};

fn main() -> topodiffuser::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // Load once: weights, config (from the file's metadata), plan, and every buffer for K ≤ 5.
    let predictor = Predictor::load(&root.join("weights/topodiffuser-compact.safetensors"), None, BackendChoice::Cpu, 5)?;
    let points = kitti::read_velodyne(&root.join("data/kitti/velodyne/07/000000.bin"))?;
    let history = xy_csv::read_xy_csv(&root.join("data/examples/07_000000/history.csv"))?;
    let route = xy_csv::read_xy_csv(&root.join("data/examples/07_000000/route.csv"))?;

    let worker = std::thread::spawn(move || -> topodiffuser::Result<()> {
        let mut predictor = predictor;
        let grid = predictor.config().bev.clone();
        let mut out = Prediction::default();
        let (mut raster, mut scratch) = (Bev::zeros(grid.height, grid.width), RasterScratch::default());
        for frame in 0..10u64 {
            // A new frame, handed over as owned vectors (cloned here, moved in by a driver):
            // checked (finite values, reflectance 0–1, a route of 2+ points, a history of none or
            // 2+), then rasterised, refusing a route that misses the grid (another frame than the
            // ego's).
            let scene = Scene::new(points.clone(), history.clone(), route.clone())?;
            scene.rasterize_checked_into(&grid, &mut raster, &mut scratch)?;
            let opts = PredictOptions { samples: 5, steps: 10, noise: Noise::Seeded(frame) };
            let start = Instant::now();
            predictor.predict_into(&raster.data, &opts, &mut out)?;
            let end = out.trajectories[0].last().expect("8 waypoints");
            println!(
                "frame {frame}: {} trajectories in {:.1} ms ({}), the first ending at ({:.2}, {:.2}) m",
                out.trajectories.len(),
                start.elapsed().as_secs_f64() * 1e3,
                out.backend,
                end[0],
                end[1]
            );
        }
        Ok(())
    });
    worker.join().expect("the prediction thread panicked")
}
