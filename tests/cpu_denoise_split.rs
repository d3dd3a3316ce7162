//! The CPU executor shares the denoising loop between two cores in two ways
//! (`CpuOptions::denoise_split`): as a team (the U-Net's 128- and 256-channel convolutions split
//! by output channels, every other op by rows), or by rows (each core runs every step on its
//! share of the rows); `auto` takes the team up to `team_max_rows` rows. Every way, with f32 and
//! with f16 denoiser weights, must compute every row exactly as one core alone would: noise is
//! keyed by the global row and no op mixes rows, so the first rows of a larger K are the rows
//! of a smaller K.

use topodiffuser::cpu::team_max_rows;
use topodiffuser::weights::WeightSource;
use topodiffuser::{BackendChoice, CpuOptions, DenoiseSplit, ModelConfig, Noise, Precision, PredictOptions, Prediction, Predictor};

fn predict(pool: &rayon::ThreadPool, k: usize, weights: Precision, split: DenoiseSplit) -> Prediction {
    pool.install(|| {
        // The compact preset has the paper's U-Net (64/128/256 channels), so the team splits
        // its 128- and 256-channel convs; random weights exercise every path the same way.
        let cfg = ModelConfig::preset("compact").unwrap();
        let cpu = CpuOptions { denoiser_weights: weights, denoise_split: split, ..Default::default() };
        let mut p = Predictor::from_source_with(cfg.clone(), &WeightSource::init(3), false, BackendChoice::Cpu, k, cpu).unwrap();
        let bev = topodiffuser::bev::synthetic(1, cfg.bev.height, cfg.bev.width);
        p.predict(&bev, &PredictOptions { samples: k, steps: 4, noise: Noise::Seeded(7) }).unwrap()
    })
}

#[test]
fn team_row_split_and_one_core_compute_the_same_rows() {
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    const MOST: usize = 6;
    for weights in [Precision::F32, Precision::F16] {
        assert!(team_max_rows(weights) < MOST, "{weights}: auto should split by rows at K = {MOST}");
        let alone = predict(&one, MOST, weights, DenoiseSplit::Auto);
        // The team with one row (member 1 has no rows of its own), two, an odd split (3 + 2, the
        // skinny GEMM's calls on all 5 rows passed by class, the row split's halves in order),
        // and six rows; the row split on the same; auto at its threshold and one above.
        let mut runs: Vec<(String, usize, Prediction)> = Vec::new();
        for k in [1, 2, 5, MOST] {
            for (split, label) in [(DenoiseSplit::Team, "as a team"), (DenoiseSplit::Rows, "by rows")] {
                let p = predict(&two, k, weights, split);
                assert!(p.backend.contains(label), "{weights} {split}: the backend is named `{}`", p.backend);
                runs.push((format!("{split} with {k} rows"), k, p));
            }
        }
        for k in [team_max_rows(weights), team_max_rows(weights) + 1] {
            runs.push((format!("auto with {k} rows"), k, predict(&two, k, weights, DenoiseSplit::Auto)));
        }
        // The skinny GEMM (a column's sum one chain in the same order whichever columns share
        // its calls) and the epilogue compute every output in the same order whatever the rows
        // and channels a part holds, so they agree to the bit.
        for (name, k, p) in &runs {
            let per = p.sample_norm.len();
            assert_eq!(per, k * 8 * 2, "{weights} {name}: {per} values");
            for (what, a, b) in [("sample", &p.sample_norm, &alone.sample_norm[..per]), ("first ε̂", &p.first_eps, &alone.first_eps[..per])]
            {
                let differ = a.iter().zip(b).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
                let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
                assert_eq!(differ, 0, "{weights} {name}, {what} vs one core: {differ} values differ (max |Δ| = {worst})");
            }
        }
        // The check is not vacuous: the denoised rows moved away from their noise and differ.
        assert!(alone.sample_norm.iter().any(|v| v.abs() > 0.1));
        assert!(alone.sample_norm[..16] != alone.sample_norm[16..32]);
    }
}
