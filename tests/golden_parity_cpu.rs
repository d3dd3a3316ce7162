//! The CPU path against the PyTorch goldens (train/export_goldens.py): road map, c, first ε̂,
//! final sample and trajectories, with caller-supplied noise and with the same seeded noise, for
//! both ways of running the encoder's 3×3 convolutions (Winograd, the default, and direct).
//! Tolerances: tests/common (1e-4 relative on activations, 1e-4 m on trajectories).

mod common;

use common::Golden;
use topodiffuser::model::sampler::Schedule;
use topodiffuser::{rng, BackendChoice, ConvAlgorithm, CpuOptions, Noise};

fn run(name: &str) {
    let g = Golden::load(name);
    let bev = g.bev();
    for encoder_convs in [ConvAlgorithm::Winograd, ConvAlgorithm::Direct] {
        let mut p = g.predictor_with(BackendChoice::Cpu, CpuOptions { encoder_convs, ..Default::default() });
        // Without AVX-512 both run the portable path, and the name says nothing of the encoder.
        let direct = encoder_convs == ConvAlgorithm::Direct && topodiffuser::ops::conv2d::has_packed_kernels();
        assert_eq!(p.backend_name().contains("direct encoder convs"), direct, "{}", p.backend_name());
        let supplied = p.predict(&bev, &g.options(g.supplied_noise())).unwrap();
        g.check(&supplied, &format!("{encoder_convs} encoder convs, supplied noise"));
        // The fixture's noise was drawn with the documented Philox stream, so the seeded path agrees.
        let seeded = p.predict(&bev, &g.options(Noise::Seeded(g.noise_seed))).unwrap();
        g.check(&seeded, &format!("{encoder_convs} encoder convs, seeded noise"));
    }
}

#[test]
fn small_a_10_steps_matches_pytorch() {
    run("small_a_10");
}

#[test]
fn small_a_100_steps_matches_pytorch() {
    run("small_a_100");
}

#[test]
fn small_b_10_steps_matches_pytorch() {
    run("small_b_10");
}

#[test]
fn small_b_7_steps_k1_matches_pytorch() {
    run("small_b_7");
}

#[test]
fn paper_10_steps_matches_pytorch() {
    run("paper_10");
}

#[test]
fn paper_100_steps_matches_pytorch() {
    run("paper_100");
}

#[test]
fn philox_matches_the_python_port_bit_for_bit() {
    let g = Golden::load("small_a_10");
    let (_, bits) = g.file.i32_any("rng_check_bits").unwrap();
    let normals = g.tensor("rng_check");
    for i in 0..64u32 {
        let want: Vec<u32> = bits[i as usize * 4..][..4].iter().map(|&b| b as u32).collect();
        assert_eq!(rng::philox4x32(0x0123_4567_89AB_CDEF, [i, 7, 3, 0]).to_vec(), want, "bits {i}");
        assert_eq!(rng::normal(0x0123_4567_89AB_CDEF, [i, 7, 3, 0]), normals[i as usize], "normal {i}");
    }
}

#[test]
fn schedule_matches_diffusers() {
    for name in ["small_b_7", "paper_10", "paper_100"] {
        let g = Golden::load(name);
        let s = Schedule::new(&g.config.schedule);
        let ab = g.tensor("alphas_cumprod");
        assert_eq!(s.alphas_cumprod, ab, "{name}: alphas_cumprod bit-exact");
        let (_, ts) = g.file.i64_any("timesteps").unwrap();
        let mine: Vec<i64> = s.timesteps(g.steps).unwrap().into_iter().map(|t| t as i64).collect();
        assert_eq!(mine, ts, "{name}: timesteps");
    }
}
