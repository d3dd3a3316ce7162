//! The sampler's noise: seeded (counter-based, [`crate::rng::noise`]) or supplied by the caller.
//!
//! A noise file is a safetensors file with `x_T [K, T, 2]` and `z [N, K, T, 2]` in the model's
//! normalised space; `z[j]` is added by denoising step `j` and ignored at t = 0.

use std::path::Path;

use crate::error::{Error, Result};
use crate::rng;
use crate::weights::TensorFile;

/// The largest magnitude a supplied noise value may have. The noise is standard normal (a draw
/// past 10 has probability 10⁻²³); a value far past it is a caller's bug, and one near f32's
/// limit would overflow in the network, where it would look like overflowing weights.
pub const MAX_ABS: f32 = 1e6;

/// Where the sampler's Gaussian noise comes from.
#[derive(Clone, Debug)]
pub enum Noise {
    /// Philox noise keyed by `(seed, step, row, element)`.
    Seeded(u64),
    /// Caller-supplied noise for exactly `samples` rows and `steps` steps.
    Supplied { samples: usize, steps: usize, waypoints: usize, x_t: Vec<f32>, z: Vec<f32> },
}

impl Noise {
    /// Reads `x_T` and `z` from a safetensors file, checking them against the request.
    pub fn from_file(path: &Path, samples: usize, steps: usize, waypoints: usize) -> Result<Self> {
        let f = TensorFile::open(path)?;
        let x_t = f.f32("x_T", &[samples, waypoints, 2])?;
        let z = f.f32("z", &[steps, samples, waypoints, 2])?;
        Ok(Noise::Supplied { samples, steps, waypoints, x_t, z })
    }

    /// Checks that supplied noise is for `samples` rows, `steps` steps and `waypoints` waypoints,
    /// holds `x_t` and `z` of those shapes, and is finite (all of `z`, the step that ignores its
    /// part included). Allocates only for an error.
    pub fn check(&self, samples: usize, steps: usize, waypoints: usize) -> Result<()> {
        let Noise::Supplied { samples: k, steps: n, waypoints: t, x_t, z } = self else {
            return Ok(());
        };
        if (*k, *n, *t) != (samples, steps, waypoints) {
            return Err(Error::arg(
                "noise",
                format!(
                    "supplied noise is for K = {k}, N = {n} steps, T = {t} waypoints; the request is K = {samples}, N = {steps}, \
                     the model's T = {waypoints}"
                ),
            ));
        }
        let shapes: [(&str, &[f32], &[usize]); 2] = [("x_T", x_t, &[*k, *t, 2]), ("z", z, &[*n, *k, *t, 2])];
        for (name, values, shape) in shapes {
            let want: usize = shape.iter().product();
            if values.len() != want {
                let dims = shape.iter().map(usize::to_string).collect::<Vec<_>>().join(", ");
                return Err(Error::arg("noise", format!("supplied {name} has {} values; [{dims}] is {want}", values.len())));
            }
            if let Some(i) = values.iter().position(|v| !(-MAX_ABS..=MAX_ABS).contains(v)) {
                return Err(Error::arg(
                    "noise",
                    format!("supplied {name} value {i} is {:?}: expected standard-normal draws, finite and within ±{MAX_ABS:e}", values[i]),
                ));
            }
        }
        Ok(())
    }

    /// Element `element` (index into one `[T, 2]` sample) of row `row` at noise step `step`
    /// (0 is `x_T`, `j + 1` is `z[j]`).
    pub fn value(&self, step: usize, row: usize, element: usize) -> f32 {
        match self {
            Noise::Seeded(seed) => rng::noise(*seed, step as u32, row as u32, element as u32),
            Noise::Supplied { samples, waypoints, x_t, z, .. } => {
                let per = waypoints * 2;
                if step == 0 {
                    x_t[row * per + element]
                } else {
                    z[((step - 1) * samples + row) * per + element]
                }
            }
        }
    }
}
