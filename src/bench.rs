//! `topodiffuser bench`: latency of a full prediction for backend × preset × K × steps, with
//! the encoder/denoiser split, FLOPs per prediction and achieved GFLOP/s.
//!
//! Weights are random (seeded): latency does not depend on their values. Every configuration
//! runs warm-up predictions first, then `iters` timed ones; the quantiles are over those.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::config::ModelConfig;
use crate::cpu::{CpuOptions, DenoiseSplit};
use crate::error::Result;
use crate::noise::Noise;
use crate::ops::conv2d::ConvAlgorithm;
use crate::ops::skinny_gemm::Precision;
use crate::plan::Plan;
use crate::predictor::{BackendChoice, PredictOptions, Prediction, Predictor};
use crate::weights::WeightSource;

#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub backends: Vec<BackendChoice>,
    /// How the CPU backend stores the denoiser's weights: each is its own row; the other
    /// backends run f32 only.
    pub denoiser_weights: Vec<Precision>,
    /// How the CPU backend runs the encoder's 3×3 stride-1 convolutions, for all its rows
    /// (a non-default choice needs every backend to be the CPU).
    pub encoder_convs: ConvAlgorithm,
    /// How the CPU backend's cores share the denoising loop: each is its own row; the other
    /// backends run [`DenoiseSplit::Auto`] only.
    pub denoise_splits: Vec<DenoiseSplit>,
    pub presets: Vec<String>,
    pub samples: Vec<usize>,
    pub steps: Vec<usize>,
    pub warmup: usize,
    pub iters: usize,
    pub progress: bool,
    /// Python of a venv with torch: runs `train/bench_peer.py` on the same weights after each
    /// of our configurations (eager, and torch.compile when `peer_compile`).
    pub peer: Option<PathBuf>,
    pub peer_compile: bool,
    /// Where the peer runs PyTorch: `cpu` (with the 2 threads of this machine's issue) or
    /// `cuda` (a GPU's peer, for the `gpu` rows on a real card).
    pub peer_device: PeerDevice,
    /// Only these K get the torch.compile peer (each run compiles afresh, minutes on 2 cores);
    /// empty: every K.
    pub peer_compile_samples: Vec<usize>,
}

impl BenchOptions {
    /// Refuses what [`run`] cannot run, before any configuration runs: no timed prediction, an
    /// unknown preset, a K or step count out of range, an empty list, or a CPU option asked of
    /// another backend.
    pub fn check(&self) -> Result<()> {
        if self.iters == 0 {
            return Err(crate::error::Error::arg("iters", "expected at least 1 timed prediction per configuration"));
        }
        for (name, empty) in [
            ("backends", self.backends.is_empty()),
            ("presets", self.presets.is_empty()),
            ("samples", self.samples.is_empty()),
            ("steps", self.steps.is_empty()),
        ] {
            if empty {
                return Err(crate::error::Error::arg(name, "expected at least one value"));
            }
        }
        for preset in &self.presets {
            let cfg = ModelConfig::preset(preset).map_err(|e| e.for_arg("presets"))?;
            for &n in &self.steps {
                crate::model::sampler::Schedule::new(&cfg.schedule).coefs(n)?;
            }
        }
        for &k in &self.samples {
            crate::predictor::check_samples(k)?;
        }
        if self.denoiser_weights.is_empty() {
            return Err(crate::error::Error::arg("denoiser-weights", "expected at least one of f32, f16"));
        }
        if let Some(b) = self.backends.iter().find(|&&b| precisions(self, b).is_empty()) {
            return Err(crate::error::Error::arg("denoiser-weights", format!("{b} runs f32 denoiser weights only (f16 is a cpu option)")));
        }
        if self.denoise_splits.is_empty() {
            return Err(crate::error::Error::arg("denoise-split", "expected at least one of auto, team, rows"));
        }
        if let Some(b) = self.backends.iter().find(|&&b| splits(self, b).is_empty()) {
            return Err(crate::error::Error::arg("denoise-split", format!("{b} runs the auto split only (team and rows are cpu options)")));
        }
        if self.encoder_convs != ConvAlgorithm::default() {
            if let Some(b) = self.backends.iter().find(|&&b| b != BackendChoice::Cpu) {
                return Err(crate::error::Error::arg(
                    "encoder-convs",
                    format!("{b} runs its own convolutions ({} is a cpu option)", self.encoder_convs),
                ));
            }
        }
        Ok(())
    }
}

/// Where the PyTorch peer runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PeerDevice {
    #[default]
    Cpu,
    Cuda,
}

impl PeerDevice {
    /// The name `train/bench_peer.py --device` takes.
    pub fn name(self) -> &'static str {
        match self {
            PeerDevice::Cpu => "cpu",
            PeerDevice::Cuda => "cuda",
        }
    }
}

impl std::str::FromStr for PeerDevice {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(PeerDevice::Cpu),
            "cuda" => Ok(PeerDevice::Cuda),
            other => Err(crate::error::Error::arg("peer-device", format!("expected cpu or cuda, got `{other}`"))),
        }
    }
}

/// The PyTorch peer's timing of one configuration.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct PeerTiming {
    pub mode: String,
    /// `cpu` or `cuda` (absent in a failure line from before the device was known).
    #[serde(default)]
    pub device: Option<String>,
    pub p50_s: Option<f64>,
    pub p99_s: Option<f64>,
    pub max_s: Option<f64>,
    pub error: Option<String>,
}

/// One configuration's measurements (seconds).
#[derive(Clone, Debug, Serialize)]
pub struct BenchRow {
    pub backend: String,
    /// Whether the backend ran on GPU hardware (not the CPU path or a software adapter).
    pub real_gpu: bool,
    pub preset: String,
    pub samples: usize,
    pub steps: usize,
    /// Timed predictions: the sample the quantiles are over.
    pub iters: usize,
    pub p50_s: f64,
    pub p99_s: f64,
    pub max_s: f64,
    /// Median encoder and denoising-loop times.
    pub encoder_p50_s: f64,
    pub denoise_p50_s: f64,
    /// FLOPs of one prediction (2 × multiply-accumulates of the plan's ops).
    pub flops: f64,
    /// `flops / p50`.
    pub gflops_per_s: f64,
    /// The encoder's FLOPs over its median time (the convolutions' achieved rate).
    pub encoder_gflops_per_s: f64,
    pub dispatches: Option<usize>,
    /// GPU backends: the median of the CPU's part up to the last submission (`StageTimes::host_s`).
    pub host_p50_s: Option<f64>,
    /// PyTorch on the same weights, K and steps, measured right after this row.
    pub peer: Vec<PeerTiming>,
}

/// The PyTorch peer's script.
fn peer_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("train/bench_peer.py")
}

/// Refuses a `python` that cannot run the peer on `opts.peer_device` (`bench_peer.py --check`:
/// what a run imports, and the device), before any configuration runs.
fn check_peer(python: &Path, opts: &BenchOptions) -> Result<()> {
    let refused = |why: String| {
        crate::error::Error::arg("peer", format!("{} cannot run the PyTorch peer ({}): {why}", python.display(), peer_script().display()))
    };
    let out = (std::process::Command::new(python).arg(peer_script()))
        .args(["--check", "--device", opts.peer_device.name()])
        .output()
        .map_err(|e| refused(e.to_string()))?;
    // Its answer is the last JSON line (a library may print before it).
    let stdout = String::from_utf8_lossy(&out.stdout);
    let answer = stdout.lines().rev().find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok().filter(|v| v.is_object()));
    match answer {
        Some(v) if out.status.success() && v.get("torch").is_some() => Ok(()),
        Some(v) if v.get("error").is_some() => Err(refused(v["error"].as_str().unwrap_or_default().to_string())),
        _ => {
            let stderr = String::from_utf8_lossy(&out.stderr);
            let last = stderr.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("nothing on stderr");
            Err(refused(format!("no answer ({}): {last}", out.status)))
        }
    }
}

/// Runs `train/bench_peer.py` with `python` and parses its JSON line. PyTorch gets as many
/// threads as our rows (the pool's), and at least one warm-up whatever ours: its first call is its
/// slowest.
fn run_peer(python: &Path, weights: &Path, k: usize, n: usize, opts: &BenchOptions, mode: &str) -> PeerTiming {
    let out = std::process::Command::new(python)
        .arg(peer_script())
        .arg("--weights")
        .arg(weights)
        .args(["--samples", &k.to_string(), "--steps", &n.to_string(), "--iters", &opts.iters.to_string()])
        .args(["--warmup", &opts.warmup.max(1).to_string(), "--mode", mode, "--device", opts.peer_device.name()])
        .args(["--threads", &rayon::current_num_threads().to_string()])
        .output();
    let failed = |e: String| PeerTiming {
        mode: mode.into(),
        device: Some(opts.peer_device.name().into()),
        p50_s: None,
        p99_s: None,
        max_s: None,
        error: Some(e),
    };
    match out {
        Err(e) => failed(format!("cannot run {}: {e}", python.display())),
        Ok(o) => {
            let stdout = String::from_utf8_lossy(&o.stdout);
            match stdout.lines().last().map(serde_json::from_str::<PeerTiming>) {
                Some(Ok(t)) => t,
                _ => failed(format!("no timing from the peer: {}", String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or(""))),
            }
        }
    }
}

/// FLOPs of one prediction with `samples` rows and `steps` steps.
pub fn prediction_flops(plan: &Plan, samples: usize, steps: usize) -> f64 {
    2.0 * (Plan::macs(&plan.encoder, samples) + steps as u64 * Plan::macs(&plan.step, samples)) as f64
}

/// This machine's f32 peak in GFLOP/s, measured: every thread of the pool runs independent
/// AVX-512 FMA chains at once (12 zmm accumulators, enough to cover the FMA latency on two
/// ports) for ≈ 60 ms (3·10⁷ iterations); peak = threads × FMAs × 16 lanes × 2 FLOP / wall time,
/// the best of [`PEAK_TRIALS`] such trials after one warm-up. A peak is what the machine can do:
/// a trial in which another process holds one of the cores takes up to twice as long, and
/// measures the host's load instead. `None` without AVX-512F.
pub fn fma_peak_gflops() -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            return None;
        }
        const ITERS: u64 = 30_000_000;
        // SAFETY: AVX-512F is present (checked above).
        let run = || unsafe { fma_loop(ITERS) };
        std::hint::black_box(rayon::broadcast(|_| run())); // warm up the clocks
        let secs = (0..PEAK_TRIALS)
            .map(|_| {
                let t = Instant::now();
                std::hint::black_box(rayon::broadcast(|_| run()));
                t.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min);
        Some(rayon::current_num_threads() as f64 * (ITERS * FMA_CHAINS as u64 * 16 * 2) as f64 / secs / 1e9)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        None
    }
}

/// Timed trials of [`fma_peak_gflops`], of which it keeps the fastest.
pub const PEAK_TRIALS: usize = 5;

/// Independent accumulators of [`fma_loop`].
const FMA_CHAINS: usize = 12;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_loop(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    let mut acc = [_mm512_set1_ps(1.0); FMA_CHAINS];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm512_fmadd_ps(*v, a, b);
        }
    }
    acc.iter().map(|v| _mm512_reduce_add_ps(*v)).sum()
}

/// The `q`-quantile (nearest rank) of `v`.
pub fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1]
}

/// The denoiser weight precisions `backend` runs: all asked for on the CPU, f32 elsewhere.
fn precisions(opts: &BenchOptions, backend: BackendChoice) -> Vec<Precision> {
    opts.denoiser_weights.iter().copied().filter(|&w| backend == BackendChoice::Cpu || w == Precision::F32).collect()
}

/// The denoising splits `backend` runs: all asked for on the CPU, auto elsewhere.
fn splits(opts: &BenchOptions, backend: BackendChoice) -> Vec<DenoiseSplit> {
    opts.denoise_splits.iter().copied().filter(|&s| backend == BackendChoice::Cpu || s == DenoiseSplit::Auto).collect()
}

/// The timed predictions of one configuration on one predictor, one entry each, and the
/// [`BenchRow`] they make: `topodiffuser bench`'s rows, and `benches/predict.rs`'s table of every
/// prediction criterion timed.
#[derive(Clone, Debug, Default)]
pub struct Timings {
    total: Vec<f64>,
    encoder: Vec<f64>,
    denoise: Vec<f64>,
    host: Vec<f64>,
    dispatches: Option<usize>,
}

impl Timings {
    /// Records one prediction: `total_s` as its caller timed it (the whole `predict_into` call),
    /// its stages as `out` reports them.
    pub fn push(&mut self, total_s: f64, out: &Prediction) {
        self.total.push(total_s);
        self.encoder.push(out.times.encoder_s);
        self.denoise.push(out.times.denoise_s);
        self.host.extend(out.times.host_s);
        self.dispatches = out.dispatches;
    }

    /// Predictions recorded.
    pub fn len(&self) -> usize {
        self.total.len()
    }

    pub fn is_empty(&self) -> bool {
        self.total.is_empty()
    }

    /// The row of `p`'s predictions with `k` samples and `n` steps of `preset` (no peer).
    ///
    /// # Panics
    /// If no prediction was recorded.
    pub fn row(&self, p: &Predictor, preset: &str, k: usize, n: usize) -> BenchRow {
        assert!(!self.is_empty(), "a benchmark row needs at least one timed prediction");
        let flops = prediction_flops(p.plan(), k, n);
        let p50 = quantile(&self.total, 0.5);
        let encoder_p50 = quantile(&self.encoder, 0.5);
        BenchRow {
            backend: p.backend_name().to_string(),
            real_gpu: p.on_real_gpu(),
            preset: preset.to_string(),
            samples: k,
            steps: n,
            iters: self.len(),
            p50_s: p50,
            p99_s: quantile(&self.total, 0.99),
            max_s: quantile(&self.total, 1.0),
            encoder_p50_s: encoder_p50,
            denoise_p50_s: quantile(&self.denoise, 0.5),
            flops,
            gflops_per_s: flops / p50 / 1e9,
            encoder_gflops_per_s: 2.0 * Plan::macs(&p.plan().encoder, k) as f64 / encoder_p50 / 1e9,
            dispatches: self.dispatches,
            host_p50_s: (!self.host.is_empty()).then(|| quantile(&self.host, 0.5)),
            peer: Vec::new(),
        }
    }
}

/// One configuration on each predictor (no peer yet): their warm-ups, then `opts.iters` rounds
/// of one timed prediction each, so that the host's drift falls on all of them alike. Each
/// predicts into a `Prediction` it keeps, as a real-time loop would (`predict_into`).
fn time_rows(predictors: &mut [Predictor], preset: &str, bev: &[f32], k: usize, n: usize, opts: &BenchOptions) -> Result<Vec<BenchRow>> {
    let o = PredictOptions { samples: k, steps: n, noise: Noise::Seeded(0) };
    let mut out = Prediction::default();
    for p in predictors.iter_mut() {
        for _ in 0..opts.warmup {
            p.predict_into(bev, &o, &mut out)?;
        }
    }
    let mut timings = vec![Timings::default(); predictors.len()];
    for _ in 0..opts.iters {
        for (p, t) in predictors.iter_mut().zip(&mut timings) {
            let start = Instant::now();
            p.predict_into(bev, &o, &mut out)?;
            t.push(start.elapsed().as_secs_f64(), &out);
        }
    }
    Ok(predictors.iter().zip(&timings).map(|(p, t)| t.row(p, preset, k, n)).collect())
}

/// Pause after each peer run before our next configuration.
const PEER_SETTLE: std::time::Duration = std::time::Duration::from_secs(3);

/// Runs every configuration; one predictor per (backend, preset, denoiser weight precision,
/// denoising split), built for the largest K. A configuration's rows (one per precision and
/// split) run interleaved, prediction by prediction, then the peer once for all of them.
pub fn run(opts: &BenchOptions) -> Result<Vec<BenchRow>> {
    opts.check()?;
    if let Some(python) = &opts.peer {
        check_peer(python, opts)?;
    }
    let configs = opts.presets.len() * opts.samples.len() * opts.steps.len();
    let total = configs * opts.backends.iter().map(|&b| precisions(opts, b).len() * splits(opts, b).len()).sum::<usize>();
    let bar = crate::dataset::progress_bar(opts.progress, total as u64, "bench");
    let mut rows = Vec::new();
    let max_k = opts.samples.iter().copied().max().unwrap_or(1);
    for &backend in &opts.backends {
        for preset in &opts.presets {
            let cfg = ModelConfig::preset(preset)?;
            let source = WeightSource::init(0);
            let mut predictors = (precisions(opts, backend).into_iter())
                .flat_map(|w| splits(opts, backend).into_iter().map(move |s| (w, s)))
                .map(|(w, s)| {
                    let cpu = CpuOptions { denoiser_weights: w, encoder_convs: opts.encoder_convs, denoise_split: s };
                    Predictor::from_source_with(cfg.clone(), &source, false, backend, max_k, cpu)
                })
                .collect::<Result<Vec<_>>>()?;
            if let Some(why) = predictors.first().and_then(Predictor::gpu_fallback) {
                eprintln!("topodiffuser: {why}; using the CPU path");
            }
            // The peer reads the very same weights from a file.
            let weights_file = std::env::temp_dir().join(format!("topodiffuser-bench-{preset}-{}.safetensors", std::process::id()));
            if opts.peer.is_some() {
                let meta = std::collections::HashMap::from([
                    (crate::weights::META_CONFIG.to_string(), cfg.to_json()),
                    (crate::weights::META_TRAINED.to_string(), "false".to_string()),
                ]);
                crate::weights::write_f32(&weights_file, &source.drawn(), meta)?;
            }
            let bev = crate::bev::synthetic(0, cfg.bev.height, cfg.bev.width);
            for &k in &opts.samples {
                for &n in &opts.steps {
                    let first = rows.len();
                    rows.extend(time_rows(&mut predictors, preset, &bev, k, n, opts)?);
                    bar.inc(predictors.len() as u64);
                    if let Some(python) = &opts.peer {
                        let mut peer = vec![run_peer(python, &weights_file, k, n, opts, "eager")];
                        if opts.peer_compile && (opts.peer_compile_samples.is_empty() || opts.peer_compile_samples.contains(&k)) {
                            peer.push(run_peer(python, &weights_file, k, n, opts, "compile"));
                        }
                        for t in peer.iter().filter(|t| t.error.is_some()) {
                            bar.suspend(|| {
                                eprintln!(
                                    "warning: PyTorch {} peer, {preset}, K = {k}, steps = {n}: {}",
                                    t.mode,
                                    t.error.as_deref().unwrap_or_default()
                                )
                            });
                        }
                        for row in &mut rows[first..] {
                            row.peer = peer.clone();
                        }
                        // The kernel tears the peer's process down (GBs of PyTorch) for a second
                        // or two after it exits; without a pause that lands on our next row (its
                        // encoder measured 136–147 ms against 92–104 ms without the peer).
                        std::thread::sleep(PEER_SETTLE);
                    }
                }
            }
            if opts.peer.is_some() {
                std::fs::remove_file(&weights_file).ok();
            }
        }
    }
    bar.finish_and_clear();
    Ok(rows)
}

/// The rows as a markdown table, with the PyTorch peer's columns when a row has a peer run; a
/// failed peer run is listed under it, once per configuration (its rows share the run).
pub fn markdown(rows: &[BenchRow]) -> String {
    let with_peer = rows.iter().any(|r| !r.peer.is_empty());
    let mut s = String::from(
        "| backend | preset | K | steps | p50 (ms) | p99 (ms) | max (ms) | encoder p50 (ms) | denoise p50 (ms) | GFLOP / prediction | GFLOP/s | encoder GFLOP/s |",
    );
    s += if with_peer { " PyTorch eager p50 (ms) | ours / eager | torch.compile p50 (ms) | ours / compile |\n" } else { "\n" };
    s += &"|---".repeat(if with_peer { 16 } else { 12 });
    s += "|\n";
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.3} | {:.1} | {:.1} |",
            r.backend,
            r.preset,
            r.samples,
            r.steps,
            r.p50_s * 1e3,
            r.p99_s * 1e3,
            r.max_s * 1e3,
            r.encoder_p50_s * 1e3,
            r.denoise_p50_s * 1e3,
            r.flops / 1e9,
            r.gflops_per_s,
            r.encoder_gflops_per_s
        );
        if with_peer {
            for mode in ["eager", "compile"] {
                s += &match r.peer.iter().find(|t| t.mode == mode).and_then(|t| t.p50_s) {
                    Some(t) => format!(" {:.2} | {:.2} |", t * 1e3, r.p50_s / t),
                    None => " – | – |".to_string(),
                };
            }
        }
        s += "\n";
    }
    let mut listed = Vec::new();
    for r in rows {
        for t in r.peer.iter().filter(|t| t.error.is_some()) {
            let line = format!(
                "\nPyTorch {} peer, {}, K = {}, steps = {}, failed: {}\n",
                t.mode,
                r.preset,
                r.samples,
                r.steps,
                t.error.as_deref().unwrap_or_default()
            );
            if !listed.contains(&line) {
                s += &line;
                listed.push(line);
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_quantiles() {
        let v: Vec<f64> = (1..=100).map(|x| x as f64).collect();
        assert_eq!(quantile(&v, 0.5), 50.0);
        assert_eq!(quantile(&v, 0.99), 99.0);
        assert_eq!(quantile(&v, 1.0), 100.0);
        assert_eq!(quantile(&[3.0], 0.99), 3.0);
    }

    fn row(p50_s: f64, peer: Vec<PeerTiming>) -> BenchRow {
        BenchRow {
            backend: "cpu (2 threads)".into(),
            real_gpu: false,
            preset: "paper".into(),
            samples: 5,
            steps: 10,
            iters: 3,
            p50_s,
            p99_s: 2.0 * p50_s,
            max_s: 3.0 * p50_s,
            encoder_p50_s: 0.75 * p50_s,
            denoise_p50_s: 0.25 * p50_s,
            flops: 1.7e10,
            gflops_per_s: 1.7e10 / p50_s / 1e9,
            encoder_gflops_per_s: 1.0,
            dispatches: None,
            host_p50_s: None,
            peer,
        }
    }

    /// The table has the peer's four columns only when a row has a peer run, every line as many
    /// cells as the header, and our time over the peer's in the ratio columns.
    #[test]
    fn the_table_shows_the_peer_columns_only_with_a_peer() {
        let cells = |line: &str| line.matches('|').count() - 1;
        let alone = markdown(&[row(0.05, Vec::new())]);
        let lines: Vec<&str> = alone.lines().collect();
        assert_eq!(lines.len(), 3, "{alone}");
        assert!(lines.iter().all(|l| cells(l) == 12), "{alone}");
        assert!(!alone.contains("PyTorch"), "{alone}");
        assert!(lines[2].contains("| 50.00 | 100.00 | 150.00 | 37.50 | 12.50 | 17.000 | 340.0 |"), "{alone}");

        let timing = |mode: &str, p50_s: Option<f64>, error: Option<&str>| PeerTiming {
            mode: mode.into(),
            device: Some("cpu".into()),
            p50_s,
            p99_s: p50_s,
            max_s: p50_s,
            error: error.map(String::from),
        };
        let peer = vec![timing("eager", Some(0.2), None), timing("compile", None, Some("no compiler"))];
        let both = markdown(&[row(0.05, peer.clone()), row(0.1, Vec::new())]);
        let lines: Vec<&str> = both.lines().collect();
        assert!(lines[..4].iter().all(|l| cells(l) == 16), "{both}");
        assert!(lines[2].ends_with("| 200.00 | 0.25 | – | – |"), "{both}");
        assert!(lines[3].ends_with("| – | – | – | – |"), "{both}");
        assert_eq!(both.matches("failed: no compiler").count(), 1, "{both}");
    }
}
