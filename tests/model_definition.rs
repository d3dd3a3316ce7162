//! The model builder asks for exactly the upstream tensors, and the CPU path runs end to end.

use std::collections::BTreeMap;

use topodiffuser::weights::WeightSource;
use topodiffuser::{model, BackendChoice, ModelConfig, PredictOptions, Predictor};

fn upstream_names() -> BTreeMap<String, Vec<usize>> {
    let tsv = include_str!("../spec/upstream_state_dict.tsv");
    tsv.lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with("key\t"))
        .map(|l| l.split('\t').collect::<Vec<_>>())
        .filter(|f| !f[0].ends_with("num_batches_tracked"))
        .map(|f| (f[0].to_string(), f[1].split('x').map(|d| d.parse().unwrap()).collect()))
        .collect()
}

#[test]
fn paper_preset_requests_exactly_the_upstream_state_dict() {
    let src = WeightSource::init(0);
    model::build(&ModelConfig::paper(), &src).unwrap();
    let drawn: BTreeMap<String, Vec<usize>> = src.drawn().into_iter().map(|(n, s, _)| (n, s)).collect();
    let want = upstream_names();
    let missing: Vec<_> = want.keys().filter(|k| !drawn.contains_key(*k)).collect();
    let extra: Vec<_> = drawn.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(missing.is_empty() && extra.is_empty(), "missing {missing:?}, extra {extra:?}");
    for (name, shape) in &want {
        assert_eq!(&drawn[name], shape, "{name}");
    }
}

#[test]
fn compact_preset_encoder_fits_its_flop_budget() {
    let plan = model::build(&ModelConfig::compact(), &WeightSource::init(0)).unwrap();
    let gflop = 2.0 * topodiffuser::plan::Plan::macs(&plan.encoder, 1) as f64 / 1e9;
    assert!(gflop <= 0.5, "compact encoder: {gflop:.3} GFLOP");
    let paper = model::build(&ModelConfig::paper(), &WeightSource::init(0)).unwrap();
    let paper_gflop = 2.0 * topodiffuser::plan::Plan::macs(&paper.encoder, 1) as f64 / 1e9;
    // SPEC §10: the paper encoder is 17.09 GFLOP.
    assert!((paper_gflop - 17.09).abs() < 0.1, "paper encoder: {paper_gflop:.3} GFLOP");
    let step = 2.0 * topodiffuser::plan::Plan::macs(&paper.step, 1) as f64 / 1e6;
    println!("compact encoder {gflop:.3} GFLOP; paper encoder {paper_gflop:.3} GFLOP; paper denoiser {step:.2} MFLOP/sample");
}

#[test]
fn compact_random_weights_predict_finite_trajectories() {
    let cfg = ModelConfig::compact();
    let mut p = Predictor::from_source(cfg.clone(), &WeightSource::init(3), false, BackendChoice::Cpu, 5).unwrap();
    let bev = topodiffuser::bev::synthetic(3, cfg.bev.height, cfg.bev.width);
    let out = p.predict(&bev, &PredictOptions::default()).unwrap();
    assert_eq!(out.trajectories.len(), 5);
    assert!(out.trajectories.iter().flatten().all(|w| w[0].is_finite() && w[1].is_finite()));
    let again = p.predict(&bev, &PredictOptions::default()).unwrap();
    assert_eq!(out.trajectories, again.trajectories, "same seed, same trajectories");
    println!("{:?}", out.times);
}
