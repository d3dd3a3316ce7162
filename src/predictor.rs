//! The public entry point: load weights once, then predict K trajectories per scene.

use std::path::Path;

use crate::backend::{Backend, RawPrediction, Request, StageTimes};
use crate::config::ModelConfig;
use crate::cpu::{CpuBackend, CpuOptions};
use crate::error::{Error, Result};
use crate::model::{self, sampler::Schedule};
use crate::noise::Noise;
use crate::plan::Plan;
use crate::weights::{TensorFile, WeightSource};

/// Which executor runs the plan.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendChoice {
    /// A real GPU adapter when there is one, else the CPU path (a software adapter is slower).
    Auto,
    /// The CPU path (AVX-512 kernels where the CPU has them), the reference the GPU is held to.
    Cpu,
    /// The wgpu backend on the best adapter there is, a software one (lavapipe) included.
    Gpu,
}

impl std::str::FromStr for BackendChoice {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "auto" => Ok(BackendChoice::Auto),
            "cpu" => Ok(BackendChoice::Cpu),
            "gpu" => Ok(BackendChoice::Gpu),
            other => Err(Error::arg("backend", format!("expected auto, cpu or gpu, got `{other}`"))),
        }
    }
}

impl std::fmt::Display for BackendChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(match self {
            BackendChoice::Auto => "auto",
            BackendChoice::Cpu => "cpu",
            BackendChoice::Gpu => "gpu",
        })
    }
}

/// The most samples (K) one prediction may draw. Every executor sizes its buffers for K rows
/// when it is built (the CPU path about 0.1 MB per row); the limit turns a mistyped K into an
/// error instead of an allocation the machine cannot make.
pub const MAX_SAMPLES: usize = 4096;

/// Refuses a K outside `1..=MAX_SAMPLES`.
pub fn check_samples(k: usize) -> Result<()> {
    if !(1..=MAX_SAMPLES).contains(&k) {
        return Err(Error::arg("samples", format!("expected K in 1..={MAX_SAMPLES}, got {k}")));
    }
    Ok(())
}

/// Per-prediction options. The default is the paper's: K = 5 samples, 10 steps, seed 0.
#[derive(Clone, Debug)]
pub struct PredictOptions {
    /// K: how many trajectories to draw, `1..=` the `max_samples` the predictor was built for.
    pub samples: usize,
    /// N: DDPM denoising steps, `1..=` the schedule's training steps (checked, then ignored, by
    /// the MTP baseline). As diffusers' `DDPMScheduler` (leading spacing), the steps are
    /// `t = j · (T_train / N)` for `j = N−1 … 0`, so N = 1 is one step at t = 0 from pure noise,
    /// essentially undenoised, and an N that does not divide the training steps (100 in both
    /// presets) starts below the last one; the paper samples N = 10.
    pub steps: usize,
    /// The sampler's noise: seeded (the default, seed 0) or supplied.
    pub noise: Noise,
}

impl Default for PredictOptions {
    fn default() -> Self {
        PredictOptions { samples: 5, steps: 10, noise: Noise::Seeded(0) }
    }
}

/// K predicted trajectories of one scene, and what produced them. [`Predictor::predict_into`]
/// refills one the caller keeps, without allocating once its vectors have grown.
#[derive(Clone, Debug, Default)]
pub struct Prediction {
    /// K trajectories of T waypoints `(x, y)` in metres, ego frame. Waypoint 0 is the model's
    /// first decoded delta (near the origin for trained weights), never forced to zero.
    pub trajectories: Vec<Vec<[f64; 2]>>,
    /// The final sample in normalised space, `[K, T, 2]`.
    pub sample_norm: Vec<f32>,
    /// ε̂ of the first denoising step, `[K, T, 2]` (empty for the MTP baseline, which does not
    /// denoise).
    pub first_eps: Vec<f32>,
    /// The sigmoid road map `[1, H1, W1]`.
    pub road_map: Vec<f32>,
    /// The condition vector.
    pub cond: Vec<f32>,
    /// The MTP baseline's mode probabilities (softmax of its logits), one per trajectory; the
    /// trajectories are then its K most probable modes, most probable first.
    pub mode_probs: Option<Vec<f64>>,
    /// Wall-clock seconds of the encoder, the denoising loop and the whole prediction (on a GPU,
    /// also its own timestamps where the adapter has them).
    pub times: StageTimes,
    /// The executor that ran it, as [`Predictor::backend_name`] gives it.
    pub backend: String,
    /// Compute dispatches the prediction recorded (GPU only).
    pub dispatches: Option<usize>,
}

/// A model loaded for prediction: weights, config, the compiled plan and an executor (the CPU
/// path or a GPU) with every buffer allocated for up to `max_samples` rows. Load it once, then
/// call [`Predictor::predict_into`] (or [`Predictor::predict`]) per scene. It is `Send`: it may
/// be built on one thread and moved to the one that predicts.
pub struct Predictor {
    config: ModelConfig,
    /// Whether the weights were trained; random-init weights must never pass for a model.
    trained: bool,
    plan: Plan,
    schedule: Schedule,
    /// The step coefficients of the last valid step count asked for (recomputed when it changes).
    coefs: (Option<usize>, Vec<crate::model::sampler::StepCoefs>),
    backend: Box<dyn Backend>,
    /// [`Backend::name`], formatted once.
    backend_name: String,
    /// Why [`BackendChoice::Auto`] took the CPU path though there is a real GPU.
    fallback: Option<String>,
    /// The executor's output, refilled by every prediction.
    raw: RawPrediction,
    /// Trajectory vectors a prediction of fewer samples than the last left over ([`waypoints`]).
    spare_trajectories: Vec<Vec<[f64; 2]>>,
}

/// Refuses a non-finite output value (the inputs were checked, so the weights overflowed).
fn finite(values: &[f32], what: &str) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(Error::NonFinite(format!(
            "{what}: value {i} is {}: the weights, though finite, overflow f32 by this point in the network",
            values[i]
        ))),
        None => Ok(()),
    }
}

/// Refuses a non-finite output of the encoder, which both heads share: checked before the head's
/// own outputs, so that the error names the first part of the network that overflowed.
fn encoder_finite(raw: &RawPrediction) -> Result<()> {
    finite(&raw.road_map, "road map (the encoder's segmentation head)")?;
    finite(&raw.cond, "condition c (the encoder's output)")
}

/// `[K, T, 2]` f32 → the K trajectories of T waypoints in `out`, its vectors reused: those a
/// smaller K leaves over wait in `spare` for a larger one.
fn waypoints(flat: &[f32], t: usize, out: &mut Vec<Vec<[f64; 2]>>, spare: &mut Vec<Vec<[f64; 2]>>) {
    let rows = flat.chunks(t * 2);
    while out.len() > rows.len() {
        spare.extend(out.pop());
    }
    while out.len() < rows.len() {
        out.push(spare.pop().unwrap_or_default());
    }
    for (traj, s) in out.iter_mut().zip(rows) {
        traj.clear();
        traj.extend(s.chunks(2).map(|p| [p[0] as f64, p[1] as f64]));
    }
}

/// `[K, 2, T]` → `[K, T, 2]`, into `out` (its allocation reused).
fn to_rows_last(x: &[f32], rows: usize, t: usize, out: &mut Vec<f32>) {
    out.clear();
    out.resize(x.len(), 0.0);
    for r in 0..rows {
        for d in 0..2 {
            for w in 0..t {
                out[(r * t + w) * 2 + d] = x[(r * 2 + d) * t + w];
            }
        }
    }
}

impl Predictor {
    /// Loads a weights file and sets up `backend` for up to `max_samples` samples per
    /// prediction (K; every buffer is allocated now, about 0.1 MB per row on the CPU path; at
    /// most [`MAX_SAMPLES`]). The MTP baseline's weights ignore `max_samples`: it always
    /// predicts its modes. `preset` is needed only for files without config metadata (a
    /// converted upstream checkpoint).
    pub fn load(path: &Path, preset: Option<&str>, backend: BackendChoice, max_samples: usize) -> Result<Self> {
        Self::load_with(path, preset, backend, max_samples, CpuOptions::default())
    }

    /// [`Predictor::load`] with the CPU executor's options (only with [`BackendChoice::Cpu`] where
    /// they are not the default: another backend would not honour them).
    pub fn load_with(path: &Path, preset: Option<&str>, backend: BackendChoice, max_samples: usize, cpu: CpuOptions) -> Result<Self> {
        let file = TensorFile::open(path)?;
        let config = file.config(preset)?;
        let trained = file.trained()?;
        Self::from_source_with(config, &WeightSource::file(file), trained, backend, max_samples, cpu)
    }

    /// Builds the plan from any weight source and sets up the executor for up to `max_samples` rows.
    pub fn from_source(
        config: ModelConfig,
        source: &WeightSource,
        trained: bool,
        backend: BackendChoice,
        max_samples: usize,
    ) -> Result<Self> {
        Self::from_source_with(config, source, trained, backend, max_samples, CpuOptions::default())
    }

    /// [`Predictor::from_source`] with the CPU executor's options, as for [`Predictor::load_with`].
    pub fn from_source_with(
        config: ModelConfig,
        source: &WeightSource,
        trained: bool,
        backend: BackendChoice,
        max_samples: usize,
        cpu: CpuOptions,
    ) -> Result<Self> {
        if backend != BackendChoice::Cpu {
            let default = CpuOptions::default();
            // The CPU executor's options, where one is not its default: its flag and what it asks.
            let cpu_only = [
                (
                    cpu.denoiser_weights != default.denoiser_weights,
                    "denoiser-weights",
                    format!("{} denoiser weights are", cpu.denoiser_weights),
                ),
                (cpu.encoder_convs != default.encoder_convs, "encoder-convs", format!("{} encoder convolutions are", cpu.encoder_convs)),
                (cpu.denoise_split != default.denoise_split, "denoise-split", format!("denoising split `{}` is", cpu.denoise_split)),
            ];
            if let Some((_, flag, what)) = cpu_only.into_iter().find(|(set, ..)| *set) {
                return Err(Error::arg(flag, format!("{what} an option of the CPU backend; choose backend cpu (got {backend})")));
            }
        }
        check_samples(max_samples)?;
        let plan = model::build(&config, source)?;
        let schedule = Schedule::new(&config.schedule);
        // The MTP head always fills its M rows; requests then keep the K most probable.
        let max_samples = plan.mtp.as_ref().map_or(max_samples, |m| m.modes);
        let mut fallback = None;
        let backend: Box<dyn Backend> = match backend {
            BackendChoice::Cpu => Box::new(CpuBackend::with_options(&plan, max_samples, cpu)),
            BackendChoice::Gpu => Box::new(crate::gpu::GpuBackend::new(&plan, max_samples)?),
            BackendChoice::Auto => match crate::gpu::auto_backend(&plan, max_samples) {
                Ok(Some(gpu)) => Box::new(gpu),
                Ok(None) => Box::new(CpuBackend::with_options(&plan, max_samples, cpu)),
                Err(why) => {
                    fallback = Some(why);
                    Box::new(CpuBackend::with_options(&plan, max_samples, cpu))
                }
            },
        };
        let backend_name = backend.name();
        Ok(Predictor {
            config,
            trained,
            plan,
            schedule,
            coefs: (None, Vec::new()),
            backend,
            backend_name,
            fallback,
            raw: RawPrediction::default(),
            spare_trajectories: Vec::new(),
        })
    }

    /// The model's configuration, from the weights file's metadata.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Whether the weights were trained (metadata `trained`); random-init weights must never
    /// pass for a model, so the CLI labels their output UNTRAINED.
    pub fn trained(&self) -> bool {
        self.trained
    }

    /// The compiled network both executors run.
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// The executor, e.g. `cpu (2 threads)` or the GPU adapter's name.
    pub fn backend_name(&self) -> &str {
        &self.backend_name
    }

    /// Why [`BackendChoice::Auto`] took the CPU path though the machine has a real GPU (it could
    /// not be opened, or the GPU backend not set up); `None` otherwise, also where there is no
    /// GPU at all. The library prints nothing: the CLI prints this to stderr.
    pub fn gpu_fallback(&self) -> Option<&str> {
        self.fallback.as_deref()
    }

    /// Whether predictions run on GPU hardware (not the CPU path or a software adapter).
    pub fn on_real_gpu(&self) -> bool {
        self.backend.real_gpu()
    }

    /// Refuses, before any work, what [`Predictor::predict`] would refuse of these K and steps:
    /// K outside `1..=` the samples this predictor was built for (the MTP baseline: its modes),
    /// or a step count the schedule does not allow (the MTP baseline's included).
    pub fn check(&self, samples: usize, steps: usize) -> Result<()> {
        self.check_rows(samples)?;
        self.schedule.check_steps(steps)
    }

    /// Refuses a K outside `1..=` the samples this predictor was built for (the MTP baseline:
    /// its modes).
    fn check_rows(&self, samples: usize) -> Result<()> {
        check_samples(samples)?;
        if samples > self.backend.max_rows() {
            let what = if self.is_mtp() { "the MTP baseline predicts" } else { "this predictor was built for at most" };
            return Err(Error::arg("samples", format!("{what} {} samples, asked for K = {samples}", self.backend.max_rows())));
        }
        Ok(())
    }

    /// Predicts `opts.samples` trajectories for one BEV raster `[5, H0, W0]` (CHW, as
    /// [`crate::bev::rasterize`] makes it), refusing a raster with a value outside 0–1, the
    /// range of every channel (a raster built otherwise, with reflectance on a 0–255 scale say,
    /// would give confident answers from outside the network's domain). Allocates a new
    /// [`Prediction`]; a loop that predicts frame after frame should keep one and call
    /// [`Predictor::predict_into`].
    pub fn predict(&mut self, bev: &[f32], opts: &PredictOptions) -> Result<Prediction> {
        let mut out = Prediction::default();
        self.predict_into(bev, opts, &mut out)?;
        Ok(out)
    }

    /// [`Predictor::predict`] into `out`, reusing its vectors: on the CPU path, once they have
    /// grown to the largest K asked for, and while the step count stays the one asked for last
    /// (a new one recomputes the schedule's coefficients), a prediction allocates nothing in this
    /// crate, only in the `gemm` crate (its packing buffers, on each call) and in rayon (a
    /// job-queue block per 63 predictions); `tests/predictor_embedding.rs` counts them. The MTP
    /// baseline allocates its ranking. On an error `out` is unspecified.
    pub fn predict_into(&mut self, bev: &[f32], opts: &PredictOptions, out: &mut Prediction) -> Result<()> {
        let (h, w) = (self.config.bev.height, self.config.bev.width);
        if bev.len() != 5 * h * w {
            return Err(Error::arg("bev", format!("expected [5, {h}, {w}] = {} values, got {}", 5 * h * w, bev.len())));
        }
        if let Some((ch, row, col, v)) = crate::bev::out_of_range(bev, h, w) {
            return Err(Error::arg(
                "bev",
                format!("channel {ch}, row {row}, column {col} is {v}: expected 0 to 1, the range of every channel (bev::rasterize)"),
            ));
        }
        self.check_rows(opts.samples)?;
        if let Some(m) = &self.plan.mtp {
            // Nothing is sampled, but a request the diffusion model would refuse is refused
            // here too, rather than silently ignored.
            self.schedule.check_steps(opts.steps)?;
            if matches!(opts.noise, Noise::Supplied { .. }) {
                return Err(Error::arg("noise", "the MTP baseline samples nothing: supplied noise does not apply (pass a seed)"));
            }
            return self.predict_mtp(bev, opts.samples, m.modes, out);
        }
        if self.coefs.0 != Some(opts.steps) {
            self.coefs = (Some(opts.steps), self.schedule.coefs(opts.steps)?);
        }
        opts.noise.check(opts.samples, opts.steps, self.config.waypoints)?;
        let req = Request { samples: opts.samples, coefs: &self.coefs.1, noise: &opts.noise };
        let raw = &mut self.raw;
        self.backend.predict(&self.plan, bev, &req, raw)?;
        // In the order the network computes them, so the error names the first part that
        // overflowed: the sampler's clipping of x̂₀ would turn an infinite ε̂ into a finite,
        // plausible-looking trajectory.
        encoder_finite(raw)?;
        // ε̂ estimates standard-normal noise: one past the supplied noise's bound is the weights'
        // doing, and would be clipped away as silently as an infinite one.
        let eps_bound = crate::noise::MAX_ABS;
        if let Some(i) = raw.first_eps.iter().position(|v| !(-eps_bound..=eps_bound).contains(v)) {
            return Err(Error::NonFinite(format!(
                "first step's ε̂ (the denoiser's output): value {i} is {:?}, where the denoiser estimates standard-normal \
                 noise (expected within ±{eps_bound:e}): the weights, though finite, blow it up",
                raw.first_eps[i]
            )));
        }
        finite(&raw.trajectories, "trajectories")?;
        let t = self.config.waypoints;
        waypoints(&raw.trajectories, t, &mut out.trajectories, &mut self.spare_trajectories);
        to_rows_last(&raw.sample, opts.samples, t, &mut out.sample_norm);
        to_rows_last(&raw.first_eps, opts.samples, t, &mut out.first_eps);
        std::mem::swap(&mut out.road_map, &mut raw.road_map);
        std::mem::swap(&mut out.cond, &mut raw.cond);
        out.mode_probs = None;
        out.times = raw.times.clone();
        out.backend.clone_from(&self.backend_name);
        out.dispatches = raw.dispatches;
        Ok(())
    }

    /// The MTP baseline: one pass, no sampling (the steps, checked as for the diffusion model,
    /// and the seed do not apply); the `samples` most probable of its `modes` trajectories, most
    /// probable first.
    fn predict_mtp(&mut self, bev: &[f32], samples: usize, modes: usize, out: &mut Prediction) -> Result<()> {
        let req = Request { samples: modes, coefs: &[], noise: &Noise::Seeded(0) };
        let raw = &mut self.raw;
        self.backend.predict(&self.plan, bev, &req, raw)?;
        encoder_finite(raw)?;
        finite(&raw.trajectories, "trajectories")?;
        let logits = raw.mode_logits.as_deref().ok_or_else(|| Error::Internal("the executor returned no mode logits".into()))?;
        finite(logits, "mode logits")?;
        let top = logits.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)) as f64;
        let e: Vec<f64> = logits.iter().map(|&l| (l as f64 - top).exp()).collect();
        let sum: f64 = e.iter().sum();
        let mut order: Vec<usize> = (0..modes).collect();
        order.sort_by(|&a, &b| e[b].total_cmp(&e[a]));
        order.truncate(samples);
        let t = self.config.waypoints;
        let mut rows = Vec::new();
        to_rows_last(&raw.sample, modes, t, &mut rows);
        let mut all = Vec::new();
        waypoints(&raw.trajectories, t, &mut all, &mut Vec::new());
        out.trajectories = order.iter().map(|&m| all[m].clone()).collect();
        out.sample_norm = order.iter().flat_map(|&m| rows[m * t * 2..][..t * 2].iter().copied()).collect();
        out.first_eps.clear();
        std::mem::swap(&mut out.road_map, &mut raw.road_map);
        std::mem::swap(&mut out.cond, &mut raw.cond);
        out.mode_probs = Some(order.iter().map(|&m| e[m] / sum).collect());
        out.times = raw.times.clone();
        out.backend.clone_from(&self.backend_name);
        out.dispatches = raw.dispatches;
        Ok(())
    }

    /// Whether these weights are the MTP baseline rather than the diffusion model.
    pub fn is_mtp(&self) -> bool {
        self.plan.mtp.is_some()
    }
}
