//! Criterion benchmarks of a full prediction (raster in, K trajectories out) for backend ×
//! preset × K × steps: by default the CPU backend, both presets, K = 1, 5, 20, 100 and 10 and
//! 100 steps, on random weights (latency does not depend on their values).
//!
//! ```sh
//! cargo bench --bench predict                               # the grid above
//! cargo bench --bench predict -- 'cpu/paper/K=5/'           # criterion's filter (a regex)
//! TOPODIFFUSER_BENCH_BACKENDS=cpu,gpu TOPODIFFUSER_BENCH_SAMPLES=5 cargo bench --bench predict
//! ```
//!
//! `TOPODIFFUSER_BENCH_BACKENDS`, `_PRESETS`, `_SAMPLES` and `_STEPS` (comma-separated) replace
//! the grid's lists; `gpu` is not in the default one, since on a software adapter (lavapipe) the
//! paper preset takes seconds to minutes a prediction. Each benchmark is named
//! `backend/preset/K=k/n steps`. Criterion reports its mean and median with their confidence
//! intervals (and the change since the last run); after the last benchmark a table gives each
//! configuration's p50, p99 and max over every prediction criterion timed (its warm-up's
//! included, all after two untimed warm-ups of our own), the encoder/denoiser split, FLOPs per
//! prediction and GFLOP/s: `topodiffuser bench`'s table, from the same code (`bench::Timings`).
//! `cargo test` runs each benchmark once (criterion's test mode) to keep this file working.

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode};
use topodiffuser::bench::{BenchOptions, Timings};
use topodiffuser::weights::WeightSource;
use topodiffuser::{BackendChoice, ModelConfig, Noise, PredictOptions, Prediction, Predictor};

/// Untimed predictions of each configuration before criterion's first.
const WARMUP: usize = 2;

/// The grid: the issue's, or what the environment variables say.
fn grid() -> BenchOptions {
    fn fail(what: impl std::fmt::Display) -> ! {
        eprintln!("error: {what}");
        std::process::exit(2)
    }
    fn list(var: &str, default: &str) -> Vec<String> {
        let value = std::env::var(var).unwrap_or_else(|_| default.to_string());
        let list: Vec<String> = value.split(',').map(|v| v.trim().to_string()).collect();
        if list.iter().any(String::is_empty) {
            fail(format!("{var}: expected a comma-separated list with no empty entry, got `{value}`"));
        }
        list
    }
    fn numbers(var: &str, default: &str) -> Vec<usize> {
        (list(var, default).iter())
            .map(|v| v.parse().unwrap_or_else(|_| fail(format!("{var}: expected comma-separated whole numbers, got `{v}`"))))
            .collect()
    }
    let backends = list("TOPODIFFUSER_BENCH_BACKENDS", "cpu")
        .iter()
        .map(|b| b.parse().unwrap_or_else(|_| fail(format!("TOPODIFFUSER_BENCH_BACKENDS: expected auto, cpu or gpu, got `{b}`"))))
        .collect();
    let opts = BenchOptions {
        backends,
        presets: list("TOPODIFFUSER_BENCH_PRESETS", "compact,paper"),
        samples: numbers("TOPODIFFUSER_BENCH_SAMPLES", "1,5,20,100"),
        steps: numbers("TOPODIFFUSER_BENCH_STEPS", "10,100"),
        denoiser_weights: vec![Default::default()],
        encoder_convs: Default::default(),
        denoise_splits: vec![Default::default()],
        warmup: WARMUP,
        iters: 1,
        progress: false,
        peer: None,
        peer_compile: false,
        peer_device: Default::default(),
        peer_compile_samples: Vec::new(),
    };
    opts.check().unwrap_or_else(|e| match e {
        topodiffuser::Error::Arg { name, what } => fail(format!("TOPODIFFUSER_BENCH_{}: {what}", name.to_uppercase())),
        e => fail(e),
    });
    opts
}

fn full_prediction(c: &mut Criterion) {
    let opts = grid();
    let max_k = opts.samples.iter().copied().max().unwrap_or(1);
    let mut rows = Vec::new();
    let mut group = c.benchmark_group("predict");
    // Each sample is the same number of whole predictions: their spread is the latency's.
    group.sampling_mode(SamplingMode::Flat);
    for &backend in &opts.backends {
        for preset in &opts.presets {
            let cfg = ModelConfig::preset(preset).expect("checked by BenchOptions::check");
            // Built when the first of its benchmarks runs: a filter or `--list` builds nothing.
            let mut built: Option<(Predictor, Vec<f32>)> = None;
            for &k in &opts.samples {
                for &n in &opts.steps {
                    let o = PredictOptions { samples: k, steps: n, noise: Noise::Seeded(0) };
                    let (mut out, mut timings, mut warm) = (Prediction::default(), Timings::default(), false);
                    group.bench_function(format!("{backend}/{preset}/K={k}/{n} steps"), |b| {
                        let (p, bev) = built.get_or_insert_with(|| build(&cfg, backend, max_k));
                        if !warm {
                            for _ in 0..WARMUP {
                                p.predict_into(bev, &o, &mut out).expect("a warm-up prediction");
                            }
                            warm = true;
                        }
                        b.iter_custom(|iters| {
                            let mut sum = Duration::ZERO;
                            for _ in 0..iters {
                                let start = Instant::now();
                                p.predict_into(bev, &o, &mut out).expect("a timed prediction");
                                let took = start.elapsed();
                                timings.push(took.as_secs_f64(), &out);
                                sum += took;
                            }
                            sum
                        })
                    });
                    if let Some((p, _)) = built.as_ref().filter(|_| !timings.is_empty()) {
                        rows.push(timings.row(p, preset, k, n));
                    }
                }
            }
        }
    }
    group.finish();
    if !rows.is_empty() {
        println!("\nEvery prediction criterion timed (nearest-rank quantiles):\n\n{}", topodiffuser::bench::markdown(&rows));
    }
}

/// `backend`'s predictor of `cfg` on seeded random weights, for up to `max_k` rows, and a raster.
fn build(cfg: &ModelConfig, backend: BackendChoice, max_k: usize) -> (Predictor, Vec<f32>) {
    let p = Predictor::from_source(cfg.clone(), &WeightSource::init(0), false, backend, max_k).unwrap_or_else(|e| {
        eprintln!("error: {backend} predictor of the {} preset: {e}", cfg.name);
        std::process::exit(2)
    });
    (p, topodiffuser::bev::synthetic(0, cfg.bev.height, cfg.bev.width))
}

criterion_group! {
    name = benches;
    // Two seconds of criterion's warm-up, then ten samples filling ten seconds; criterion's own
    // flags (`--measurement-time`, `--sample-size`, `--warm-up-time`) override these.
    config = Criterion::default().sample_size(10).warm_up_time(Duration::from_secs(2)).measurement_time(Duration::from_secs(10));
    targets = full_prediction
}
criterion_main!(benches);
