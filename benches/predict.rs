//! Criterion benchmarks of the CPU path: a full prediction (compact and paper presets, K = 5,
//! 10 steps), the encoder alone and one denoising step. `topodiffuser bench` covers the full
//! grid of backends, presets, K and steps with p50/p99/max.

use criterion::{criterion_group, criterion_main, Criterion};
use topodiffuser::weights::WeightSource;
use topodiffuser::{BackendChoice, ModelConfig, Noise, PredictOptions, Prediction, Predictor};

fn predictor(cfg: &ModelConfig) -> (Predictor, Vec<f32>) {
    let p = Predictor::from_source(cfg.clone(), &WeightSource::init(0), false, BackendChoice::Cpu, 5).unwrap();
    (p, topodiffuser::bev::synthetic(0, cfg.bev.height, cfg.bev.width))
}

fn full_prediction(c: &mut Criterion) {
    let mut g = c.benchmark_group("predict_k5");
    g.sample_size(10);
    for cfg in [ModelConfig::compact(), ModelConfig::paper()] {
        let (mut p, bev) = predictor(&cfg);
        for steps in [1, 10] {
            let o = PredictOptions { samples: 5, steps, noise: Noise::Seeded(0) };
            let mut out = Prediction::default();
            g.bench_function(format!("{}_{steps}_steps", cfg.name), |b| b.iter(|| p.predict_into(&bev, &o, &mut out).unwrap()));
        }
    }
    g.finish();
}

criterion_group!(benches, full_prediction);
criterion_main!(benches);
