//! The shipped trained weights against PyTorch on the same weights (train/export_parity.py):
//! road map, c, first ε̂, final sample and trajectories of real test scenes, with the noise the
//! fixture carries; and the shipped MTP baseline the same way on both executors. Tolerances as
//! for the goldens (tests/common), mode probabilities within 1e-5.

mod common;

use std::path::PathBuf;

use common::{assert_close, ranked_modes, trajectory_error, TrainedParity, TRAJ_M};
use topodiffuser::weights::TensorFile;
use topodiffuser::{BackendChoice, PredictOptions, Predictor};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn shipped_weights_match_pytorch_on_test_scenes() {
    let fixture = TrainedParity::load();
    let mut p = Predictor::load(&fixture.weights, None, BackendChoice::Cpu, fixture.samples).unwrap();
    assert!(p.trained(), "the shipped weights say they are trained");
    assert_eq!(
        p.config().to_json(),
        topodiffuser::ModelConfig::from_json(&fixture.meta("config")).unwrap().to_json(),
        "fixture made from these weights' config"
    );
    let opts = fixture.options(p.config().waypoints);
    assert!(fixture.scenes >= 2);
    for i in 0..fixture.scenes {
        let t = |name: &str| fixture.scene(name, i);
        let out = p.predict(&t("bev"), &opts).unwrap();
        assert_close(&out.road_map, &t("road_map"), &format!("scene {i} road_map"));
        assert_close(&out.cond, &t("c"), &format!("scene {i} c"));
        assert_close(&out.first_eps, &t("eps0"), &format!("scene {i} eps0"));
        assert_close(&out.sample_norm, &t("x0_norm"), &format!("scene {i} x0_norm"));
        let err = trajectory_error(&out, &t("traj"));
        assert!(err <= TRAJ_M, "scene {i} traj: max error {err:.2e} m");
    }
}

/// The shipped MTP baseline against PyTorch (`export_parity.py` on an MTP checkpoint): road map,
/// c, every mode (ranked by PyTorch's logits) and its probability, on both executors.
#[test]
fn shipped_mtp_baseline_matches_pytorch_on_test_scenes() {
    let fixture = TensorFile::open(root().join("tests/fixtures/trained_parity_mtp.safetensors")).unwrap();
    let meta = |k: &str| fixture.metadata[k].clone();
    assert_eq!(meta("head"), "mtp");
    let weights = root().join("weights").join(meta("weights_file"));
    let modes: usize = meta("samples").parse().unwrap();
    let mut backends = vec![BackendChoice::Cpu];
    if topodiffuser::gpu::test_context().is_some() {
        backends.push(BackendChoice::Gpu);
    }
    for backend in backends {
        let mut p = Predictor::load(&weights, None, backend, modes).unwrap();
        assert!(p.trained() && p.is_mtp(), "the shipped MTP baseline says it is trained and an MTP head");
        let what = p.backend_name().to_string();
        for i in 0..meta("n_scenes").parse::<usize>().unwrap() {
            let t = |name: &str| fixture.f32_any(&format!("{name}_{i}")).unwrap().1;
            let out = p.predict(&t("bev"), &PredictOptions { samples: modes, ..Default::default() }).unwrap();
            assert_close(&out.road_map, &t("road_map"), &format!("{what} scene {i} road_map"));
            assert_close(&out.cond, &t("c"), &format!("{what} scene {i} c"));
            let traj = t("traj");
            let probs = out.mode_probs.as_ref().expect("mode probabilities");
            let per = traj.len() / modes;
            for (rank, (m, want_p)) in ranked_modes(&t("mtp_logits")).into_iter().enumerate() {
                assert!((probs[rank] - want_p).abs() <= 1e-5, "{what} scene {i} mode {m}: p {} vs {want_p}", probs[rank]);
                let got: Vec<f64> = out.trajectories[rank].iter().flatten().copied().collect();
                let err = got.iter().zip(&traj[m * per..][..per]).map(|(a, b)| (a - *b as f64).abs());
                let err = common::worst(err);
                assert!(err <= TRAJ_M, "{what} scene {i} mode {m}: trajectory error {err:.2e} m");
            }
        }
    }
}
