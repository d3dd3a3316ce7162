//! The CPU executor shares the denoising loop between two cores in two ways: up to
//! `team_max_rows` rows as a team (the U-Net's 128- and 256-channel convolutions split by output
//! channels, every other op by rows), above it by rows (with f32 and with f16 denoiser weights,
//! whose thresholds differ). Both must compute every row exactly as one core alone would: noise
//! is keyed by the global row and no op mixes rows, so the first rows of a larger K are the rows
//! of a smaller K.

use topodiffuser::cpu::team_max_rows;
use topodiffuser::weights::WeightSource;
use topodiffuser::{BackendChoice, CpuOptions, ModelConfig, Noise, Precision, PredictOptions, Prediction, Predictor};

fn predict(pool: &rayon::ThreadPool, k: usize, weights: Precision) -> Prediction {
    pool.install(|| {
        // The compact preset has the paper's U-Net (64/128/256 channels), so the team splits
        // its 128- and 256-channel convs; random weights exercise every path the same way.
        let cfg = ModelConfig::preset("compact").unwrap();
        let cpu = CpuOptions { denoiser_weights: weights, ..Default::default() };
        let mut p = Predictor::from_source_with(cfg.clone(), &WeightSource::init(3), false, BackendChoice::Cpu, k, cpu).unwrap();
        let bev = topodiffuser::rng::init_normals(1, "input.bev", 5 * cfg.bev.height * cfg.bev.width);
        p.predict(&bev, &PredictOptions { samples: k, steps: 4, noise: Noise::Seeded(7) }).unwrap()
    })
}

#[test]
fn team_row_split_and_one_core_compute_the_same_rows() {
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    for weights in [Precision::F32, Precision::F16] {
        let max = team_max_rows(weights);
        assert!(max >= 2, "{weights}: the team sizes below are meant to be team sizes");
        let rows = predict(&two, max + 1, weights);
        let alone = predict(&one, max + 1, weights);
        // The team with one row (member 1 has no rows of its own), two, and its largest size (with
        // f32 weights an odd split, 2 + 1); then the row split, one row above it.
        let mut pairs = Vec::new();
        for k in std::collections::BTreeSet::from([1, 2, max]) {
            let team = predict(&two, k, weights);
            let per = team.sample_norm.len();
            assert_eq!(per, k * 8 * 2);
            pairs.push((format!("team of {k} rows vs one core"), team.sample_norm.clone(), alone.sample_norm[..per].to_vec()));
            pairs.push((format!("team of {k} rows, first ε̂, vs one core"), team.first_eps.clone(), alone.first_eps[..per].to_vec()));
        }
        pairs.push((format!("row split of {} rows vs one core", max + 1), rows.sample_norm.clone(), alone.sample_norm.clone()));
        pairs.push((format!("row split of {} rows, first ε̂, vs one core", max + 1), rows.first_eps.clone(), alone.first_eps.clone()));
        // The skinny GEMM (a column's sum one chain in the same order whichever columns share
        // its calls: by class in a team of 5 rows and on one core, in order in the row split's
        // halves) and the epilogue compute every output in the same order whatever the rows and
        // channels a part holds, so they agree to the bit.
        for (name, a, b) in &pairs {
            let differ = a.iter().zip(b).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
            let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
            assert_eq!(differ, 0, "{weights} {name}: {differ} values differ (max |Δ| = {worst})");
        }
        // The check is not vacuous: the denoised rows moved away from their noise and differ.
        assert!(rows.sample_norm.iter().any(|v| v.abs() > 0.1));
        assert!(rows.sample_norm[..16] != rows.sample_norm[16..32]);
    }
}
