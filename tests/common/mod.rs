//! Shared by the parity tests: loading golden fixtures and comparing tensors with stated tolerances.
#![allow(dead_code)]

use std::path::PathBuf;

use topodiffuser::weights::{TensorFile, WeightSource};
use topodiffuser::{BackendChoice, CpuOptions, ModelConfig, Noise, PredictOptions, Prediction, Predictor};

/// Activations: |a − b| ≤ REL · max(|b|, rms(b)) element-wise.
pub const REL: f32 = 1e-4;
/// Trajectories: |a − b| ≤ TRAJ_M metres.
pub const TRAJ_M: f64 = 1e-4;

pub fn fixture_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(format!("golden_{name}.safetensors"))
}

/// Non-weight tensors a golden fixture carries next to the weights.
const FIXTURE_TENSORS: &[&str] =
    &["bev", "x_T", "z", "road_map", "c", "eps0", "x0_norm", "traj", "rng_check", "rng_check_bits", "timesteps", "alphas_cumprod"];

pub struct Golden {
    pub name: String,
    pub file: TensorFile,
    pub config: ModelConfig,
    pub samples: usize,
    pub steps: usize,
    pub init_seed: u64,
    pub noise_seed: u64,
}

impl Golden {
    pub fn load(name: &str) -> Golden {
        let file = TensorFile::open(fixture_path(name)).unwrap();
        let meta = |k: &str| file.metadata.get(k).unwrap_or_else(|| panic!("{name}: metadata {k}")).clone();
        let config = file.config(None).unwrap();
        Golden {
            name: name.into(),
            samples: meta("samples").parse().unwrap(),
            steps: meta("steps").parse().unwrap(),
            init_seed: meta("init_seed").parse().unwrap(),
            noise_seed: meta("noise_seed").parse().unwrap(),
            config,
            file,
        }
    }

    pub fn tensor(&self, name: &str) -> Vec<f32> {
        self.file.f32_any(name).unwrap().1
    }

    fn weights_inline(&self) -> bool {
        self.file.metadata.get("weights_inline").map(String::as_str) == Some("true")
    }

    /// The fixture's input raster: stored, or regenerated from the init seed.
    pub fn bev(&self) -> Vec<f32> {
        if self.weights_inline() {
            self.tensor("bev")
        } else {
            let (h, w) = (self.config.bev.height, self.config.bev.width);
            topodiffuser::bev::synthetic(self.init_seed, h, w)
        }
    }

    pub fn predictor(&self, backend: BackendChoice) -> Predictor {
        self.predictor_with(backend, CpuOptions::default())
    }

    pub fn predictor_with(&self, backend: BackendChoice, cpu: CpuOptions) -> Predictor {
        let source = if self.weights_inline() {
            let mut weights = TensorFile::open(fixture_path(&self.name)).unwrap();
            FIXTURE_TENSORS.iter().for_each(|n| weights.remove(n));
            WeightSource::file(weights)
        } else {
            WeightSource::init(self.init_seed)
        };
        Predictor::from_source_with(self.config.clone(), &source, false, backend, self.samples, cpu).unwrap()
    }

    pub fn supplied_noise(&self) -> Noise {
        Noise::Supplied {
            samples: self.samples,
            steps: self.steps,
            waypoints: self.config.waypoints,
            x_t: self.tensor("x_T"),
            z: self.tensor("z"),
        }
    }

    pub fn options(&self, noise: Noise) -> PredictOptions {
        PredictOptions { samples: self.samples, steps: self.steps, noise }
    }

    /// Asserts every intermediate of `p` against the fixture.
    pub fn check(&self, p: &Prediction, what: &str) {
        let ctx = format!("{} ({what})", self.name);
        assert_close(&p.road_map, &self.tensor("road_map"), &format!("{ctx} road_map"));
        assert_close(&p.cond, &self.tensor("c"), &format!("{ctx} c"));
        assert_close(&p.first_eps, &self.tensor("eps0"), &format!("{ctx} eps0"));
        assert_close(&p.sample_norm, &self.tensor("x0_norm"), &format!("{ctx} x0_norm"));
        let want = self.tensor("traj");
        let got: Vec<f64> = p.trajectories.iter().flatten().flatten().copied().collect();
        assert_eq!(got.len(), want.len(), "{ctx} traj length");
        let err = worst(got.iter().zip(&want).map(|(a, b)| (a - *b as f64).abs()));
        assert!(err <= TRAJ_M, "{ctx} traj: max error {err:.2e} m > {TRAJ_M:.0e} m");
    }
}

/// |a − b| ≤ REL · max(|b|, rms(b)) element-wise; the message names the worst element.
pub fn assert_close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    let rms = (b.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / b.len().max(1) as f64).sqrt() as f32;
    let (mut worst, mut at) = (0f32, 0);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let ratio = (x - y).abs() / y.abs().max(rms).max(f32::MIN_POSITIVE);
        // NaN counts as the worst (`>` alone would pass over it).
        if ratio.is_nan() || ratio > worst {
            (worst, at) = (ratio, i);
        }
    }
    assert!(worst <= REL, "{what}: element {at}: {} vs {} (relative {worst:.2e} > {REL:.0e})", a[at], b[at]);
}

/// `(mode index, softmax probability)` of MTP logits, most probable first: the reference ranking
/// the engine's `Prediction::mode_probs` must reproduce.
pub fn ranked_modes(logits: &[f32]) -> Vec<(usize, f64)> {
    let top = logits.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)) as f64;
    let sum: f64 = logits.iter().map(|&l| (l as f64 - top).exp()).sum();
    let mut modes: Vec<(usize, f64)> = logits.iter().enumerate().map(|(m, &l)| (m, (l as f64 - top).exp() / sum)).collect();
    modes.sort_by(|a, b| b.1.total_cmp(&a.1));
    modes
}

/// `tests/fixtures/trained_parity.safetensors` (`train/export_parity.py`): real test scenes,
/// the noise, and PyTorch's outputs on the shipped weights it names.
pub struct TrainedParity {
    pub file: TensorFile,
    /// The shipped weights file the fixture was made from.
    pub weights: PathBuf,
    pub samples: usize,
    pub steps: usize,
    pub scenes: usize,
}

impl TrainedParity {
    pub fn load() -> TrainedParity {
        let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
        let file = TensorFile::open(root.join("tests/fixtures/trained_parity.safetensors")).unwrap();
        let meta = |k: &str| file.metadata[k].clone();
        TrainedParity {
            weights: root.join("weights").join(meta("weights_file")),
            samples: meta("samples").parse().unwrap(),
            steps: meta("steps").parse().unwrap(),
            scenes: meta("n_scenes").parse().unwrap(),
            file,
        }
    }

    pub fn meta(&self, key: &str) -> String {
        self.file.metadata[key].clone()
    }

    /// Tensor `name` of scene `i` (`bev`, `road_map`, `c`, `eps0`, `x0_norm`, `traj`).
    pub fn scene(&self, name: &str, i: usize) -> Vec<f32> {
        self.file.f32_any(&format!("{name}_{i}")).unwrap().1
    }

    /// The fixture's K, steps and noise.
    pub fn options(&self, waypoints: usize) -> PredictOptions {
        let noise = Noise::Supplied {
            samples: self.samples,
            steps: self.steps,
            waypoints,
            x_t: self.file.f32_any("x_T").unwrap().1,
            z: self.file.f32_any("z").unwrap().1,
        };
        PredictOptions { samples: self.samples, steps: self.steps, noise }
    }
}

/// The largest |predicted − wanted| over all waypoint coordinates, metres.
pub fn trajectory_error(p: &Prediction, want: &[f32]) -> f64 {
    let got = p.trajectories.iter().flatten().flatten();
    worst(got.zip(want).map(|(g, w)| (g - *w as f64).abs()))
}

/// The largest of `errors`, NaN if any is NaN: `f64::max` would pass over a NaN, so an output
/// gone NaN would pass a tolerance.
pub fn worst(errors: impl IntoIterator<Item = f64>) -> f64 {
    errors.into_iter().fold(0.0, |m, e| if e.is_nan() || e > m { e } else { m })
}
