//! The MTP baseline (train/model.py `MTPHead`) against PyTorch on both executors, with the input
//! modalities masked by the engine (the fixture's `bev` is unmasked; its config says `LM`).
//! Tolerances: tests/common (1e-4 relative on activations, 1e-4 m on trajectories); mode
//! probabilities within 1e-5.

mod common;

use common::{assert_close, fixture_path, ranked_modes, TRAJ_M};
use topodiffuser::config::Modalities;
use topodiffuser::gpu;
use topodiffuser::weights::{TensorFile, WeightSource};
use topodiffuser::{BackendChoice, Error, Noise, PredictOptions, Predictor};

const NAME: &str = "mtp_small_a";
const OUTPUTS: &[&str] = &["bev", "road_map", "c", "mtp_x0_norm", "mtp_logits", "traj"];
const PROB_TOL: f64 = 1e-5;

struct Fixture {
    file: TensorFile,
}

impl Fixture {
    fn load() -> Self {
        Fixture { file: TensorFile::open(fixture_path(NAME)).unwrap() }
    }
    fn t(&self, name: &str) -> Vec<f32> {
        self.file.f32_any(name).unwrap().1
    }
    fn predictor(&self, backend: BackendChoice) -> Predictor {
        let config = self.file.config(None).unwrap();
        let mut weights = TensorFile::open(fixture_path(NAME)).unwrap();
        OUTPUTS.iter().for_each(|n| weights.remove(n));
        Predictor::from_source(config, &WeightSource::file(weights), false, backend, 1).unwrap()
    }
    /// PyTorch's modes, most probable first: (probability, normalised deltas [T, 2], waypoints [T, 2]).
    fn ranked(&self) -> Vec<(f64, Vec<f32>, Vec<f32>)> {
        let (logits, x0, traj) = (self.t("mtp_logits"), self.t("mtp_x0_norm"), self.t("traj"));
        let per = x0.len() / logits.len();
        ranked_modes(&logits).into_iter().map(|(m, p)| (p, x0[m * per..][..per].to_vec(), traj[m * per..][..per].to_vec())).collect()
    }
}

fn check(backend: BackendChoice) {
    let f = Fixture::load();
    let mut p = f.predictor(backend);
    assert!(p.is_mtp());
    assert_eq!(p.config().modalities, Modalities::LM);
    let bev = f.t("bev");
    let ranked = f.ranked();
    let what = p.backend_name().to_string();
    for k in [ranked.len(), 2] {
        // Steps and the seed do not apply to the MTP head: any valid value gives the same answer.
        let out = p.predict(&bev, &PredictOptions { samples: k, steps: 7, noise: Noise::Seeded(3) }).unwrap();
        assert_close(&out.road_map, &f.t("road_map"), &format!("{what} road_map"));
        assert_close(&out.cond, &f.t("c"), &format!("{what} c"));
        let probs = out.mode_probs.as_ref().expect("mode probabilities");
        assert_eq!(probs.len(), k);
        assert_eq!(out.trajectories.len(), k);
        for (i, (prob, x0, traj)) in ranked.iter().take(k).enumerate() {
            assert!((probs[i] - prob).abs() <= PROB_TOL, "{what} mode {i}: probability {} vs {prob}", probs[i]);
            let per = x0.len();
            assert_close(&out.sample_norm[i * per..][..per], x0, &format!("{what} mode {i} deltas"));
            let got: Vec<f64> = out.trajectories[i].iter().flatten().copied().collect();
            let err = common::worst(got.iter().zip(traj).map(|(a, b)| (a - *b as f64).abs()));
            assert!(err <= TRAJ_M, "{what} mode {i}: trajectory error {err:.2e} m > {TRAJ_M:.0e} m");
        }
        assert!(probs.windows(2).all(|w| w[0] >= w[1]), "{what}: modes sorted by probability");
    }
    let too_many = p.predict(&bev, &PredictOptions { samples: ranked.len() + 1, ..Default::default() });
    assert!(matches!(too_many, Err(Error::Arg { .. })), "{too_many:?}");
    // What the diffusion model would refuse is refused here too, not ignored: a step count off
    // the schedule, and supplied noise (which the MTP head has no use for).
    for steps in [0, 101] {
        let r = p.predict(&bev, &PredictOptions { samples: 1, steps, noise: Noise::Seeded(0) });
        assert!(matches!(r, Err(Error::Arg { name: "steps", .. })), "{what}, {steps} steps: {r:?}");
        // `check`, which eval and demo run before any work, refuses what predict refuses.
        assert!(matches!(p.check(1, steps), Err(Error::Arg { name: "steps", .. })), "{what}: check passed {steps} steps");
    }
    p.check(1, 10).unwrap();
    let t = p.config().waypoints;
    let noise = Noise::Supplied { samples: 1, steps: 10, waypoints: t, x_t: vec![0.0; t * 2], z: vec![0.0; 10 * t * 2] };
    let r = p.predict(&bev, &PredictOptions { samples: 1, steps: 10, noise });
    assert!(matches!(r, Err(Error::Arg { name: "noise", .. })), "{what}, supplied noise: {r:?}");
}

#[test]
fn mtp_head_matches_pytorch_on_cpu() {
    check(BackendChoice::Cpu);
}

#[test]
fn mtp_head_matches_pytorch_on_gpu() {
    if gpu::test_context().is_none() {
        return;
    }
    check(BackendChoice::Gpu);
}

#[test]
fn the_masked_channels_do_not_reach_the_network() {
    // LM: the history channel (4) is zeroed by the model, so changing it changes nothing, while
    // changing the route channel (3) does.
    let f = Fixture::load();
    let mut p = f.predictor(BackendChoice::Cpu);
    let bev = f.t("bev");
    let plane = bev.len() / 5;
    let run = |p: &mut Predictor, b: &[f32]| p.predict(b, &PredictOptions { samples: 1, ..Default::default() }).unwrap().cond;
    let base = run(&mut p, &bev);
    let mut hist = bev.clone();
    hist[4 * plane..].iter_mut().for_each(|v| *v = 1.0 - *v); // another raster in the 0–1 range
    assert_eq!(run(&mut p, &hist), base, "history channel must be ignored by an LM model");
    let mut route = bev.clone();
    route[3 * plane..4 * plane].iter_mut().for_each(|v| *v = 1.0 - *v);
    assert_ne!(run(&mut p, &route), base, "route channel must reach an LM model");
}
