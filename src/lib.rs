//! TopoDiffuser inference engine: LiDAR + history + route → K future trajectories.
//!
//! The network is written once, as the code in [`model`] that emits a [`plan::Plan`]; the CPU
//! executor ([`cpu`]) and the wgpu executor differ only in how they run each op.
//!
//! An application needs [`Predictor`] (load once, then [`Predictor::predict_into`] per frame),
//! [`scene::Scene`] and [`bev`] for its inputs, and [`Error`]; README "Library" and
//! `examples/embed.rs` show the loop. [`metrics`], [`eval`] and [`baselines`] reproduce the
//! paper's table. The other modules (the plan, the ops, the executors, the simulator, the
//! benchmarks) are public for the tests, benchmarks and tools of this repository, and change
//! with them.

pub mod backend;
pub mod baselines;
pub mod bench;
pub mod bev;
pub mod config;
pub mod cpu;
pub mod dataset;
pub mod error;
pub mod eval;
pub mod gpu;
pub mod input_file;
pub mod kitti;
pub mod metrics;
pub mod model;
pub mod noise;
pub mod ops;
pub mod plan;
pub mod predictor;
pub mod rng;
pub mod scene;
pub mod sim;
pub mod thick_line;
pub mod viz;
pub mod weights;
pub mod xy_csv;

pub use config::ModelConfig;
pub use cpu::{CpuOptions, DenoiseSplit};
pub use error::{Error, Result};
pub use noise::Noise;
pub use ops::conv2d::ConvAlgorithm;
pub use ops::skinny_gemm::Precision;
pub use predictor::{BackendChoice, PredictOptions, Prediction, Predictor};
