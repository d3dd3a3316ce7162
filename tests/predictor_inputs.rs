//! The library's input checks for callers that hold their data in memory (no files): a scene
//! built by `Scene::new`, supplied noise, a raster's range; and `predict_into`, which reuses the
//! caller's `Prediction`, gives what `predict` gives whatever K the loop asked for before.

use topodiffuser::bev;
use topodiffuser::scene::Scene;
use topodiffuser::weights::WeightSource;
use topodiffuser::{BackendChoice, Error, ModelConfig, Noise, PredictOptions, Prediction, Predictor};

/// The argument an [`Error::Arg`] names and what it says; panics on any other error.
fn arg_error<T: std::fmt::Debug>(r: Result<T, Error>) -> (&'static str, String) {
    match r.unwrap_err() {
        Error::Arg { name, what } => (name, what),
        other => panic!("expected an argument error, got {other}"),
    }
}

fn route() -> Vec<[f64; 2]> {
    (0..20).map(|i| [0.0, i as f64]).collect()
}

#[test]
fn an_in_memory_scene_is_refused_as_its_files_would_be() {
    let good = vec![[10.0f32, 2.0, -1.0, 0.4]];
    assert!(Scene::new(good.clone(), vec![[0.0, -4.0], [0.0, -2.0]], route()).is_ok());
    assert!(Scene::new(good.clone(), vec![], route()).is_ok(), "no history yet");
    // Reflectance on a 0–255 scale, as some drivers report it.
    let (name, what) = arg_error(Scene::new(vec![[10.0, 2.0, -1.0, 0.4], [5.0, 1.0, -1.2, 87.0]], vec![], route()));
    assert_eq!(name, "points");
    assert!(what.contains("point 1") && what.contains("reflectance 87") && what.contains("0 to 1"), "{what}");
    let (name, what) = arg_error(Scene::new(vec![[f32::NAN, 2.0, -1.0, 0.4]], vec![], route()));
    assert_eq!(name, "points");
    assert!(what.contains("point 0") && what.contains("non-finite"), "{what}");
    let (name, what) = arg_error(Scene::new(good.clone(), vec![[0.0, -4.0], [f64::INFINITY, -2.0]], route()));
    assert_eq!(name, "history");
    assert!(what.contains("point 1"), "{what}");
    let (name, what) = arg_error(Scene::new(good, vec![], vec![[0.0, 1.0]]));
    assert_eq!(name, "route");
    assert!(what.contains("at least 2 points, got 1"), "{what}");
    let (name, what) = arg_error(Scene::new(vec![], vec![], route()));
    assert_eq!(name, "points");
    assert!(what.contains("empty scan"), "{what}");
    // A history of one point draws nothing, wherever it is.
    for one in [[0.0, -2.0], [4000.0, 9000.0]] {
        let (name, what) = arg_error(Scene::new(vec![[10.0, 2.0, -1.0, 0.4]], vec![one], route()));
        assert_eq!(name, "history");
        assert!(what.contains("one point draws no line"), "{what}");
    }
    // A sentinel far past any route (1e9 m would saturate the rasteriser's pixel to a corner).
    let mut far = route();
    far[3] = [1e9, 0.0];
    let (name, what) = arg_error(Scene::new(vec![[10.0, 2.0, -1.0, 0.4]], vec![], far));
    assert_eq!(name, "route");
    assert!(what.contains("point 3") && what.contains("more than 1000000 m away"), "{what}");
}

#[test]
fn a_scene_whose_fields_were_refilled_is_checked_again_when_it_is_rasterised() {
    // The fields are public, so a loop may refill one scene frame after frame; the checked
    // rasteriser must refuse what `Scene::new` would have.
    let cfg = ModelConfig::compact().bev;
    let mut scene = Scene::new(vec![[10.0, 2.0, -1.0, 0.4], [6.0, -3.0, 0.5, 0.9]], vec![], route()).unwrap();
    assert!(scene.rasterize_checked(&cfg).is_ok());
    scene.points[1][3] = 0.9 * 255.0;
    let (name, what) = arg_error(scene.rasterize_checked(&cfg));
    assert_eq!(name, "points");
    assert!(what.contains("point 1") && what.contains("reflectance"), "{what}");
    scene.points[1][3] = 0.9;
    scene.history = vec![[0.0, -2.0]];
    assert_eq!(arg_error(scene.rasterize_checked(&cfg)).0, "history");
    scene.history.clear();
    scene.route.truncate(1);
    assert_eq!(arg_error(scene.rasterize_checked(&cfg)).0, "route");
}

#[test]
fn a_route_off_the_grid_is_refused_by_name_and_a_raster_off_its_range_is_found() {
    let cfg = ModelConfig::compact().bev;
    // World coordinates (hundreds of metres away) instead of the ego frame.
    let world: Vec<[f64; 2]> = (0..20).map(|i| [4500.0 + i as f64, -1200.0]).collect();
    let scene = Scene::new(vec![[10.0, 2.0, -1.0, 0.4]], vec![], world).unwrap();
    let (name, what) = arg_error(scene.rasterize_checked(&cfg));
    assert_eq!(name, "route");
    assert!(what.contains("draws no pixel") && what.contains("ego frame"), "{what}");
    // A scan in millimetres: every point lands kilometres off the grid.
    let mm = Scene::new(vec![[10_000.0, 2_000.0, -1_000.0, 0.4], [6_000.0, -3_000.0, 500.0, 0.9]], vec![], route()).unwrap();
    let (name, what) = arg_error(mm.rasterize_checked(&cfg));
    assert_eq!(name, "points");
    assert!(what.contains("none of the scan's 2 points falls on the grid") && what.contains("metres"), "{what}");
    let scene = Scene::new(vec![[10.0, 2.0, -1.0, 0.4]], vec![], route()).unwrap();
    let mut raster = scene.rasterize_checked(&cfg).unwrap();
    assert_eq!(bev::out_of_range(&raster.data, raster.height, raster.width), None);
    let (row, col) = (7, 11);
    raster.data[(bev::CH_DENSITY * raster.height + row) * raster.width + col] = 1.5;
    assert_eq!(bev::out_of_range(&raster.data, raster.height, raster.width), Some((bev::CH_DENSITY, row, col, 1.5)));
}

fn compact_predictor(max_samples: usize) -> (Predictor, Vec<f32>) {
    let cfg = ModelConfig::compact();
    let scene = Scene::new(vec![[10.0, 2.0, -1.0, 0.4], [6.0, -3.0, 0.5, 0.9]], vec![[0.0, -6.0], [0.0, -3.0]], route()).unwrap();
    let raster = scene.rasterize_checked(&cfg.bev).unwrap();
    let p = Predictor::from_source(cfg, &WeightSource::init(5), false, BackendChoice::Cpu, max_samples).unwrap();
    (p, raster.data)
}

#[test]
fn supplied_noise_of_the_wrong_shape_or_not_finite_is_an_error_not_a_panic() {
    let (mut p, bev) = compact_predictor(2);
    let t = p.config().waypoints;
    let (k, n) = (2, 3);
    let supplied = |waypoints: usize, x_len: usize, z_len: usize, bad: f32| {
        let mut x_t = vec![0.1f32; x_len];
        if let Some(v) = x_t.last_mut() {
            *v = bad;
        }
        Noise::Supplied { samples: k, steps: n, waypoints, x_t, z: vec![0.2; z_len] }
    };
    let run = |p: &mut Predictor, noise: Noise| p.predict(&bev, &PredictOptions { samples: k, steps: n, noise });
    let per = k * t * 2;
    assert!(run(&mut p, supplied(t, per, n * per, 0.1)).is_ok());
    assert!(run(&mut p, supplied(t, per, n * per, -topodiffuser::noise::MAX_ABS)).is_ok(), "the bound itself is allowed");
    for (noise, expect) in [
        (supplied(t, per - 1, n * per, 0.1), format!("x_T has {} values; [{k}, {t}, 2] is {per}", per - 1)),
        (supplied(t, per, 0, 0.1), format!("z has 0 values; [{n}, {k}, {t}, 2] is {}", n * per)),
        (supplied(1, 2 * k, n * 2 * k, 0.1), format!("T = 1 waypoints; the request is K = {k}, N = {n}, the model's T = {t}")),
        (supplied(t, per, n * per, f32::NAN), format!("x_T value {} is NaN", per - 1)),
        // Finite, but far past any standard-normal draw: it would overflow in the network and
        // be reported as overflowing weights.
        (supplied(t, per, n * per, 1e38), format!("x_T value {} is 1e38: expected standard-normal draws, finite and within ±1e6", per - 1)),
    ] {
        let (name, what) = arg_error(run(&mut p, noise));
        assert_eq!(name, "noise");
        assert!(what.contains(&expect), "`{what}` does not say `{expect}`");
    }
}

#[test]
fn a_raster_outside_the_rasterisers_range_is_refused_by_channel_row_and_column() {
    let (mut p, bev) = compact_predictor(1);
    let (h, w) = (p.config().bev.height, p.config().bev.width);
    let opts = PredictOptions { samples: 1, steps: 2, noise: Noise::Seeded(1) };
    assert!(p.predict(&bev, &opts).is_ok());
    // Reflectance on a 0–255 scale in a raster built by the caller, a negative value, a NaN.
    for (ch, row, col, v, says) in [(0, 3, 4, 87.0, "is 87"), (2, h - 1, w - 1, -0.5, "is -0.5"), (4, 0, 0, f32::NAN, "is NaN")] {
        let mut bad = bev.clone();
        bad[(ch * h + row) * w + col] = v;
        let (name, what) = arg_error(p.predict(&bad, &opts));
        assert_eq!(name, "bev");
        assert!(what.starts_with(&format!("channel {ch}, row {row}, column {col} {says}: expected 0 to 1")), "{what}");
    }
}

/// A compact predictor whose random weights are multiplied by `scale(name)`, loaded from a file
/// as a user's would be.
fn scaled_weights(file: &str, scale: impl Fn(&str) -> f32) -> Predictor {
    let cfg = ModelConfig::compact();
    let src = WeightSource::init(5);
    topodiffuser::model::build(&cfg, &src).unwrap();
    let tensors: Vec<_> = (src.drawn().into_iter())
        .map(|(name, shape, data)| {
            let s = scale(&name);
            (name, shape, data.into_iter().map(|v| v * s).collect())
        })
        .collect();
    let path = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(file);
    topodiffuser::weights::write_f32(&path, &tensors, Default::default()).unwrap();
    let file = topodiffuser::weights::TensorFile::open(&path).unwrap();
    Predictor::from_source(cfg, &WeightSource::file(file), false, BackendChoice::Cpu, 1).unwrap()
}

#[test]
fn weights_that_overflow_are_named_by_the_first_output_they_reach() {
    // Finite weights can still overflow f32 in the network. The sampler clips x̂₀ to ±1, which
    // turns an infinite ε̂ into a finite, plausible trajectory, so the outputs are checked in the
    // order the network makes them, and the error names the first that overflowed.
    let (_, bev) = compact_predictor(1);
    let opts = PredictOptions { samples: 1, steps: 3, noise: Noise::Seeded(2) };
    let overflow = |p: &mut Predictor| match p.predict(&bev, &opts) {
        Err(Error::NonFinite(what)) => what,
        other => panic!("expected a non-finite prediction, got {other:?}"),
    };
    assert!(scaled_weights("unscaled.safetensors", |_| 1.0).predict(&bev, &opts).is_ok());
    // Two linear layers of the encoder's MLP at 1e25 each: c reaches 1e50.
    let mlp = ["feature_encoder.encoder.3.weight", "feature_encoder.encoder.6.weight"];
    let mut enc = scaled_weights("encoder_overflow.safetensors", |n| if mlp.iter().any(|m| n.ends_with(m)) { 1e25 } else { 1.0 });
    let what = overflow(&mut enc);
    assert!(what.starts_with("condition c (the encoder's output): value"), "{what}");
    // The U-Net's last convolution at 1e38: ε̂ reaches 1e38, finite; the clipped x̂₀ hid it (the
    // prediction came out Ok, its trajectories plausible).
    let mut unet = scaled_weights("unet_overflow.safetensors", |n| if n.ends_with("final_conv.1.weight") { 1e38 } else { 1.0 });
    let what = overflow(&mut unet);
    assert!(what.starts_with("first step's ε̂ (the denoiser's output): value"), "{what}");
}

#[test]
fn predict_into_gives_what_predict_gives_after_any_earlier_k() {
    let (mut p, bev) = compact_predictor(5);
    let opts = |samples: usize| PredictOptions { samples, steps: 4, noise: Noise::Seeded(11) };
    let mut reused = Prediction::default();
    // A large K, then smaller and larger ones: nothing of an earlier K may be left over.
    for k in [5, 1, 3, 5, 2] {
        p.predict_into(&bev, &opts(k), &mut reused).unwrap();
        let fresh = p.predict(&bev, &opts(k)).unwrap();
        assert_eq!(reused.trajectories, fresh.trajectories, "K = {k}");
        assert_eq!(reused.trajectories.len(), k);
        assert_eq!(reused.sample_norm, fresh.sample_norm, "K = {k}");
        assert_eq!(reused.first_eps, fresh.first_eps, "K = {k}");
        assert_eq!(reused.road_map, fresh.road_map, "K = {k}");
        assert_eq!(reused.cond, fresh.cond, "K = {k}");
        assert_eq!(reused.backend, p.backend_name());
    }
    // The samples differ from one another (the comparison above is not of constants).
    assert_ne!(reused.trajectories[0], reused.trajectories[1]);
}
