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
//! `cargo test` runs one prediction of each configuration, without criterion, to keep this file
//! working (`cargo bench --bench predict -- --test` is criterion's own test mode).

use std::time::{Duration, Instant};

use criterion::{criterion_group, Criterion, SamplingMode};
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
        once_each(var, &list);
        list
    }
    // Criterion refuses two benchmarks of one name.
    fn once_each<T: PartialEq + std::fmt::Display>(var: &str, values: &[T]) {
        if let Some(v) = values.iter().enumerate().find_map(|(i, v)| values[..i].contains(v).then_some(v)) {
            fail(format!("{var}: {v} is listed twice"));
        }
    }
    fn numbers(var: &str, default: &str) -> Vec<usize> {
        let numbers: Vec<usize> = (list(var, default).iter())
            .map(|v| v.parse().unwrap_or_else(|_| fail(format!("{var}: expected comma-separated whole numbers, got `{v}`"))))
            .collect();
        once_each(var, &numbers);
        numbers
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
        // `bench::run`'s counts, unused here (criterion decides how many predictions it times);
        // `check` asks for at least one timed prediction.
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

/// The grid's configurations in order: backend, preset, K, steps.
fn configurations(opts: &BenchOptions) -> Vec<(BackendChoice, &str, usize, usize)> {
    let mut all = Vec::new();
    for &backend in &opts.backends {
        for preset in &opts.presets {
            for &k in &opts.samples {
                for &n in &opts.steps {
                    all.push((backend, preset.as_str(), k, n));
                }
            }
        }
    }
    all
}

/// The predictor of the configuration at hand and its raster, built when first asked for and
/// kept while the backend and preset stay the same: a filter or `--list` builds nothing.
struct Predictors {
    max_k: usize,
    current: Option<(BackendChoice, String, Predictor, Vec<f32>)>,
}

impl Predictors {
    fn get(&mut self, backend: BackendChoice, preset: &str) -> (&mut Predictor, &[f32]) {
        if !matches!(&self.current, Some((b, p, ..)) if *b == backend && p == preset) {
            let cfg = ModelConfig::preset(preset).expect("checked by BenchOptions::check");
            let p = Predictor::from_source(cfg.clone(), &WeightSource::init(0), false, backend, self.max_k).unwrap_or_else(|e| {
                eprintln!("error: {backend} predictor of the {preset} preset: {e}");
                std::process::exit(2)
            });
            let bev = topodiffuser::bev::synthetic(0, cfg.bev.height, cfg.bev.width);
            self.current = Some((backend, preset.to_string(), p, bev));
        }
        let (_, _, p, bev) = self.current.as_mut().expect("built above");
        (p, bev)
    }
}

fn full_prediction(c: &mut Criterion) {
    let opts = grid();
    let mut predictors = Predictors { max_k: opts.samples.iter().copied().max().unwrap_or(1), current: None };
    let mut rows = Vec::new();
    let mut group = c.benchmark_group("predict");
    // Each sample is the same number of whole predictions: their spread is the latency's.
    group.sampling_mode(SamplingMode::Flat);
    for (backend, preset, k, n) in configurations(&opts) {
        let o = PredictOptions { samples: k, steps: n, noise: Noise::Seeded(0) };
        let (mut out, mut timings, mut warm) = (Prediction::default(), Timings::default(), false);
        group.bench_function(format!("{backend}/{preset}/K={k}/{n} steps"), |b| {
            let (p, bev) = predictors.get(backend, preset);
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
        // Criterion skipped it (a filter, `--list`) if it timed nothing.
        if !timings.is_empty() {
            rows.push(timings.row(predictors.get(backend, preset).0, preset, k, n));
        }
    }
    group.finish();
    if !rows.is_empty() {
        println!("\nEvery prediction criterion timed (nearest-rank quantiles):\n\n{}", topodiffuser::bench::markdown(&rows));
    }
}

/// Under `cargo test`: one prediction of each configuration, and the table, without criterion,
/// whose command line refuses some of libtest's flags (`--test-threads`) that `cargo test --
/// ...` passes to every test binary.
fn smoke() {
    let opts = grid();
    let mut predictors = Predictors { max_k: opts.samples.iter().copied().max().unwrap_or(1), current: None };
    let mut rows = Vec::new();
    for (backend, preset, k, n) in configurations(&opts) {
        let (p, bev) = predictors.get(backend, preset);
        let (o, mut out, mut timings) =
            (PredictOptions { samples: k, steps: n, noise: Noise::Seeded(0) }, Prediction::default(), Timings::default());
        let start = Instant::now();
        p.predict_into(bev, &o, &mut out).expect("a prediction");
        timings.push(start.elapsed().as_secs_f64(), &out);
        rows.push(timings.row(p, preset, k, n));
    }
    println!(
        "One prediction of each configuration (`cargo bench --bench predict` times them):\n\n{}",
        topodiffuser::bench::markdown(&rows)
    );
}

criterion_group! {
    name = benches;
    // Two seconds of criterion's warm-up, then ten samples filling ten seconds; criterion's own
    // flags (`--measurement-time`, `--sample-size`, `--warm-up-time`) override these.
    config = Criterion::default().sample_size(10).warm_up_time(Duration::from_secs(2)).measurement_time(Duration::from_secs(10));
    targets = full_prediction
}

/// `cargo bench` passes `--bench`: criterion, as `criterion_main!` would run it. Without it this
/// is `cargo test` (or `cargo test --benches`), and only checks that every configuration runs.
fn main() {
    if std::env::args().skip(1).any(|a| a == "--bench") {
        benches();
        Criterion::default().configure_from_args().final_summary();
    } else {
        smoke();
    }
}
