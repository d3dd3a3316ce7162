//! The sample buffer on the CPU: initial noise, the batched DDPM update and decoding.

use crate::model::sampler::{ddpm_update, StepCoefs};
use crate::noise::Noise;
use crate::plan::Decode;

/// Fills the sample `[R, 2, T]` with `x_T`.
pub fn init_sample(noise: &Noise, rows: usize, t: usize, sample: &mut [f32]) {
    for r in 0..rows {
        for d in 0..2 {
            for w in 0..t {
                sample[(r * 2 + d) * t + w] = noise.value(0, r, w * 2 + d);
            }
        }
    }
}

/// One DDPM update of every element of `rows` rows of the sample, in place; the slices start at
/// global row `row0` (the noise is keyed by the global row).
pub fn ddpm_step(c: &StepCoefs, noise: &Noise, row0: usize, rows: usize, t: usize, sample: &mut [f32], eps: &[f32]) {
    for r in 0..rows {
        for d in 0..2 {
            for w in 0..t {
                let i = (r * 2 + d) * t + w;
                let z = if c.t > 0 { noise.value(c.noise_step as usize, row0 + r, w * 2 + d) } else { 0.0 };
                sample[i] = ddpm_update(c, sample[i], eps[i], z);
            }
        }
    }
}

/// Normalised deltas `[R, 2, T]` → waypoints in metres `[R, T, 2]` (un-normalise, then cumsum).
pub fn decode(op: &Decode, rows: usize, t: usize, sample: &[f32], out: &mut [f32]) {
    for r in 0..rows {
        for d in 0..2 {
            let mut acc = 0f32;
            for w in 0..t {
                let n = sample[(r * 2 + d) * t + w];
                acc += (n + 1.0) / 2.0 * (op.max[d] - op.min[d]) + op.min[d];
                out[(r * t + w) * 2 + d] = acc;
            }
        }
    }
}
