//! What an executor must do: run the whole prediction of one scene from a raster.

use crate::error::Result;
use crate::model::sampler::StepCoefs;
use crate::noise::Noise;
use crate::plan::Plan;

/// One prediction request, already validated; it borrows everything, so making one allocates
/// nothing.
#[derive(Clone, Copy, Debug)]
pub struct Request<'a> {
    /// K: rows of the sample buffer.
    pub samples: usize,
    /// The DDPM coefficients of each step, in order (their count is N).
    pub coefs: &'a [StepCoefs],
    pub noise: &'a Noise,
}

/// Seconds spent per stage, by the wall clock (on a GPU, where the CPU only records and submits
/// the stages, the encoder and denoising times are the GPU's timestamps', NaN without them).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct StageTimes {
    /// The conditioning encoder: raster to condition vector and road map.
    pub encoder_s: f64,
    /// The denoising loop, DDPM updates and decoding included.
    pub denoise_s: f64,
    /// The whole prediction, as the executor saw it.
    pub total_s: f64,
    /// GPU-side times from timestamp queries, when the adapter has them.
    pub gpu: Option<GpuTimes>,
    /// On a GPU backend: the CPU's part, from the prediction's start to its last submission
    /// (uploads, recording both passes). The rest of `total_s` is the GPU finishing and the
    /// readback.
    pub host_s: Option<f64>,
}

/// Seconds between the GPU's timestamp queries around the encoder pass and the denoising pass.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct GpuTimes {
    pub encoder_s: f64,
    pub denoise_s: f64,
}

/// An executor's raw output, in the plan's layouts. An executor refills one that the caller
/// keeps (`Vec::clear` and `extend_from_slice`), so that once its vectors have grown to the
/// largest K asked for, a prediction allocates none of them again.
#[derive(Clone, Debug, Default)]
pub struct RawPrediction {
    /// `[K, T, 2]` metres.
    pub trajectories: Vec<f32>,
    /// Final normalised sample `[K, 2, T]`.
    pub sample: Vec<f32>,
    /// ε̂ of the first step `[K, 2, T]`.
    pub first_eps: Vec<f32>,
    /// `[1, H1, W1]`.
    pub road_map: Vec<f32>,
    /// `[cond_dim]`.
    pub cond: Vec<f32>,
    /// `[M]` mode logits of the MTP baseline.
    pub mode_logits: Option<Vec<f32>>,
    pub times: StageTimes,
    /// Compute dispatches per prediction (GPU only).
    pub dispatches: Option<usize>,
}

/// An executor. `Send`, so that a [`crate::Predictor`] can be built on one thread and moved to
/// the thread that predicts.
pub trait Backend: Send {
    fn name(&self) -> String;
    /// The largest K this executor's buffers were allocated for.
    fn max_rows(&self) -> usize;
    /// Whether it runs on GPU hardware (not the CPU, nor a software adapter such as lavapipe).
    fn real_gpu(&self) -> bool {
        false
    }
    /// Runs one prediction and writes its results into `out` (every field; `first_eps` empty
    /// without denoising steps, `mode_logits` `None` without an MTP head).
    fn predict(&mut self, plan: &Plan, bev: &[f32], req: &Request, out: &mut RawPrediction) -> Result<()>;
}

/// `dst = src`, reusing `dst`'s allocation.
pub(crate) fn refill(dst: &mut Vec<f32>, src: &[f32]) {
    dst.clear();
    dst.extend_from_slice(src);
}
