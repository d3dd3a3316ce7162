//! The DDPM sampler's schedule with diffusers `DDPMScheduler` semantics (SPEC §5).
//!
//! Everything here is computed in f32 in the same order as diffusers, so that both executors
//! can apply one step as `x ← c_x0 · clamp((x − s₁ · ε̂) / s₀) + c_xt · x + σ · z`.

use crate::config::ScheduleConfig;
use crate::error::{Error, Result};

/// The per-step scalars of one DDPM update, in the layout the GPU reads (`shaders/ddpm.wgsl`).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct StepCoefs {
    /// The model's timestep for this step.
    pub t: u32,
    /// Noise-step index of `z` (`j + 1`; step 0 is `x_T`), see [`crate::rng::noise`].
    pub noise_step: u32,
    /// √ᾱ_t
    pub sqrt_ab: f32,
    /// √(1 − ᾱ_t)
    pub sqrt_one_minus_ab: f32,
    /// Coefficient of the clipped x̂₀ in the posterior mean.
    pub c_x0: f32,
    /// Coefficient of x_t in the posterior mean.
    pub c_xt: f32,
    /// Standard deviation of the added noise; 0 at t = 0.
    pub sigma: f32,
    /// `clip_sample_range`.
    pub clip: f32,
}

/// ᾱ for every training timestep (`squaredcos_cap_v2`).
#[derive(Clone, Debug)]
pub struct Schedule {
    pub alphas_cumprod: Vec<f32>,
    pub clip: f32,
}

impl Schedule {
    pub fn new(cfg: &ScheduleConfig) -> Self {
        let n = cfg.num_train_timesteps;
        let alpha_bar = |s: f64| ((s + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        // diffusers: betas in f64 → f32 tensor; alphas = 1 − β in f32; torch.cumprod accumulates
        // float in double on the CPU and rounds each output.
        let mut acc = 1.0f64;
        let alphas_cumprod = (0..n)
            .map(|i| {
                let beta = (1.0 - alpha_bar((i + 1) as f64 / n as f64) / alpha_bar(i as f64 / n as f64)).min(0.999) as f32;
                acc *= (1.0f32 - beta) as f64;
                acc as f32
            })
            .collect();
        Schedule { alphas_cumprod, clip: cfg.clip_sample_range }
    }

    pub fn num_train_timesteps(&self) -> usize {
        self.alphas_cumprod.len()
    }

    /// Refuses a step count the schedule does not allow: `1..=` its training steps.
    pub fn check_steps(&self, steps: usize) -> Result<()> {
        let n_train = self.num_train_timesteps();
        if steps == 0 || steps > n_train {
            return Err(Error::arg("steps", format!("expected 1..={n_train}, got {steps}")));
        }
        Ok(())
    }

    /// `leading` spacing with `steps_offset = 0`: `t_j = (N − 1 − j) · (T / N)`.
    pub fn timesteps(&self, steps: usize) -> Result<Vec<usize>> {
        self.check_steps(steps)?;
        let ratio = self.num_train_timesteps() / steps;
        Ok((0..steps).rev().map(|j| j * ratio).collect())
    }

    /// The coefficients of every step of an `steps`-step sampling run, in order.
    pub fn coefs(&self, steps: usize) -> Result<Vec<StepCoefs>> {
        let ts = self.timesteps(steps)?;
        let ratio = self.num_train_timesteps() / steps;
        Ok(ts
            .iter()
            .enumerate()
            .map(|(j, &t)| {
                // diffusers' previous_timestep: t − T/N, with ᾱ_prev = 1 below zero.
                let ab = self.alphas_cumprod[t];
                let ab_prev = if t >= ratio { self.alphas_cumprod[t - ratio] } else { 1.0 };
                let beta_prod = 1.0 - ab;
                let beta_prod_prev = 1.0 - ab_prev;
                let cur_alpha = ab / ab_prev;
                let cur_beta = 1.0 - cur_alpha;
                let variance = ((1.0 - ab_prev) / (1.0 - ab) * cur_beta).max(1e-20);
                StepCoefs {
                    t: t as u32,
                    noise_step: j as u32 + 1,
                    sqrt_ab: ab.sqrt(),
                    sqrt_one_minus_ab: beta_prod.sqrt(),
                    c_x0: (ab_prev.sqrt() * cur_beta) / beta_prod,
                    c_xt: cur_alpha.sqrt() * beta_prod_prev / beta_prod,
                    sigma: if t > 0 { variance.sqrt() } else { 0.0 },
                    clip: self.clip,
                }
            })
            .collect())
    }
}

/// One DDPM update of one element; the CPU reference of `shaders/ddpm.wgsl`.
#[inline]
pub fn ddpm_update(c: &StepCoefs, x: f32, eps: f32, z: f32) -> f32 {
    let x0 = ((x - c.sqrt_one_minus_ab * eps) / c.sqrt_ab).clamp(-c.clip, c.clip);
    let mean = c.c_x0 * x0 + c.c_xt * x;
    if c.t > 0 {
        mean + c.sigma * z
    } else {
        mean
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ModelConfig;

    fn schedule() -> Schedule {
        Schedule::new(&ModelConfig::paper().schedule)
    }

    #[test]
    fn alphas_cumprod_match_spec_values() {
        let s = schedule();
        // SPEC §5: ᾱ_0 = 0.99936873, ᾱ_49 = 0.49384353, ᾱ_99 = 2.43e-7.
        assert!((s.alphas_cumprod[0] - 0.999_368_7).abs() < 1e-7);
        assert!((s.alphas_cumprod[49] - 0.493_843_53).abs() < 1e-7);
        assert!((s.alphas_cumprod[99] / 2.43e-7 - 1.0).abs() < 0.01);
    }

    #[test]
    fn leading_timesteps_for_10_and_100_and_7_steps() {
        let s = schedule();
        assert_eq!(s.timesteps(10).unwrap(), vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
        assert_eq!(s.timesteps(100).unwrap(), (0..100).rev().collect::<Vec<_>>());
        assert_eq!(s.timesteps(7).unwrap(), vec![84, 70, 56, 42, 28, 14, 0]);
        assert!(s.timesteps(0).is_err());
        assert!(s.timesteps(101).is_err());
    }

    #[test]
    fn last_step_is_the_clipped_x0_estimate() {
        // At t = 0 with ᾱ_prev = 1: c_x0 = 1, c_xt = 0, no noise, so x_prev = x̂₀.
        let s = schedule();
        let c = *s.coefs(10).unwrap().last().unwrap();
        assert_eq!(c.t, 0);
        assert!((c.c_x0 - 1.0).abs() < 1e-6 && c.c_xt.abs() < 1e-6 && c.sigma == 0.0);
        let x0 = (0.3 - c.sqrt_one_minus_ab * 0.1) / c.sqrt_ab;
        assert!((ddpm_update(&c, 0.3, 0.1, 123.0) - x0).abs() < 1e-6);
        assert_eq!(ddpm_update(&c, 5.0, -100.0, 0.0), 1.0, "x̂₀ is clipped to the range");
    }
}
