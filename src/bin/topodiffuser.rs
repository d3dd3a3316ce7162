//! The `topodiffuser` command line: parses flags, calls the library, prints one line per error.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use serde_json::json;

use topodiffuser::weights::{self, WeightSource};
use topodiffuser::{
    metrics, model, scene, viz, BackendChoice, ConvAlgorithm, CpuOptions, DenoiseSplit, Error, ModelConfig, Noise, Precision,
    PredictOptions, Predictor, Result,
};

/// Writes to stdout without panicking as `print!` does when stdout is gone: once the reader
/// of a pipe has left (`topodiffuser predict ... | head -1`), the rest of the output is
/// dropped and the command goes on to write its files and exit as it would.
macro_rules! say {
    ($($arg:tt)*) => {
        write_stdout(format_args!($($arg)*))?
    };
}

/// [`say!`] with a newline.
macro_rules! sayln {
    ($($arg:tt)*) => {
        write_stdout(format_args!("{}\n", format_args!($($arg)*)))?
    };
}

fn write_stdout(args: std::fmt::Arguments) -> Result<()> {
    use std::io::Write;
    use std::sync::atomic::{AtomicBool, Ordering};
    /// Set once a write found the pipe's reader gone.
    static READER_GONE: AtomicBool = AtomicBool::new(false);
    if READER_GONE.load(Ordering::Relaxed) {
        return Ok(());
    }
    let mut out = std::io::stdout().lock();
    match out.write_fmt(args).and_then(|()| out.flush()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {
            READER_GONE.store(true, Ordering::Relaxed);
            Ok(())
        }
        written => written.map_err(|e| Error::io("stdout", e)),
    }
}

/// TopoDiffuser: multi-modal trajectory prediction from LiDAR, history and a topometric route.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Predict the example scenes shipped in data/ with the shipped weights: metrics and figures.
    #[command(allow_negative_numbers = true)]
    Demo(DemoArgs),
    /// Predict K trajectories for one scene.
    #[command(allow_negative_numbers = true)]
    Predict(PredictArgs),
    /// Rasterise a scene into the 5-channel BEV and write it as safetensors (tensor `bev`).
    #[command(allow_negative_numbers = true)]
    Bev(BevArgs),
    /// Write a randomly initialised (untrained) checkpoint for a preset.
    #[command(allow_negative_numbers = true)]
    Init(InitArgs),
    /// Simulate LiDAR and routes around the real KITTI trajectories and write a training/test dataset.
    #[command(allow_negative_numbers = true)]
    Dataset(DatasetArgs),
    /// Compare simulated scans of KITTI 07 frames 0-4 with the real ones (statistics and a density PNG).
    #[command(allow_negative_numbers = true)]
    Realism(RealismArgs),
    /// Latency of full predictions for backend x preset x K x steps (p50, p99, max, split, GFLOP/s).
    #[command(allow_negative_numbers = true)]
    Bench(BenchArgs),
    /// Print the paper's Table I (FDE, minADE, HitRate, HD, time) on a dataset's test sequences.
    #[command(allow_negative_numbers = true)]
    Eval(EvalArgs),
    /// List the GPU adapters wgpu finds here, and the one `--backend gpu` and `--backend auto` would open.
    Adapters,
}

#[derive(Args)]
struct DatasetArgs {
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Raster grid of this preset: compact or paper.
    #[arg(long, default_value = "compact")]
    preset: String,
    /// Folder with KITTI `poses/NN.txt`.
    #[arg(long, default_value = "data/kitti")]
    kitti: PathBuf,
    /// Comma-separated sequences (default: the paper's train and test split).
    #[arg(long, default_value = "00,02,05,07,08,09,10")]
    sequences: String,
    /// World, LiDAR and route seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Keep every N-th sample (a small subset for tests); at least 1.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// At most this many samples per sequence.
    #[arg(long)]
    max_per_sequence: Option<usize>,
    /// Also write the simulated scans as KITTI .bin files.
    #[arg(long)]
    keep_scans: bool,
}

#[derive(Args)]
struct BenchArgs {
    /// Comma-separated backends: cpu, gpu, auto.
    #[arg(long, default_value = "cpu")]
    backends: String,
    /// Comma-separated storage of the CPU denoiser's weights, each its own rows: f32 (the
    /// model as defined), f16 (half the bytes per step; see docs/PERFORMANCE.md). Other
    /// backends run f32 only.
    #[arg(long, default_value = "f32")]
    denoiser_weights: String,
    /// How the CPU backend runs the encoder's 3×3 convolutions in every row: winograd or direct
    /// (direct needs --backends cpu).
    #[arg(long, default_value = "winograd")]
    encoder_convs: String,
    /// Comma-separated ways the CPU backend's two denoising threads share the loop, each its
    /// own rows: auto, team, rows. Other backends run auto only.
    #[arg(long, default_value = "auto")]
    denoise_split: String,
    /// Comma-separated presets.
    #[arg(long, default_value = "compact,paper")]
    presets: String,
    /// Comma-separated K values.
    #[arg(long, default_value = "1,5,20,100")]
    samples: String,
    /// Comma-separated step counts.
    #[arg(long, default_value = "10,100")]
    steps: String,
    /// Untimed predictions per configuration.
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Timed predictions per configuration (at least 1).
    #[arg(long, default_value_t = 20)]
    iters: usize,
    /// Write the rows as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the markdown table here.
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// Python of a venv with torch (train/torch-venv.sh): also time PyTorch on the same weights,
    /// right after each of our configurations.
    #[arg(long)]
    peer: Option<PathBuf>,
    /// With --peer, also time torch.compile.
    #[arg(long)]
    peer_compile: bool,
    /// With --peer, where PyTorch runs: cpu (as many threads as ours) or cuda (the peer of the
    /// gpu rows on a real card).
    #[arg(long)]
    peer_device: Option<String>,
    /// Comma-separated K values that get the torch.compile peer (default: all; each one
    /// compiles afresh, which takes minutes on a small CPU).
    #[arg(long)]
    peer_compile_samples: Option<String>,
}

#[derive(Args)]
struct RealismArgs {
    /// Folder with `poses/07.txt` and `velodyne/07/00000[0-4].bin`.
    #[arg(long, default_value = "data/kitti")]
    kitti: PathBuf,
    /// Seed of the simulated world and LiDAR.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write the real | simulated BEV density of frame 0 (paper grid) here (PNG).
    #[arg(long)]
    png: Option<PathBuf>,
}

#[derive(Args)]
struct EvalArgs {
    /// Weights (safetensors, config in metadata).
    #[arg(long)]
    weights: PathBuf,
    /// Preset for a weights file without config metadata.
    #[arg(long)]
    preset: Option<String>,
    /// Dataset folder written by `topodiffuser dataset`.
    #[arg(long)]
    data: PathBuf,
    /// Comma-separated test sequences.
    #[arg(long, default_value = "08,09,10")]
    sequences: String,
    #[command(flatten)]
    sampling: SamplingArgs,
    /// Evaluate at most this many (evenly spaced) scenes per sequence.
    #[arg(long)]
    max_scenes: Option<usize>,
    /// Write the rows as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also evaluate the MTP baseline with these weights (`train/train.py --head mtp`), same scenes.
    #[arg(long)]
    mtp: Option<PathBuf>,
    /// Also run the denoising-steps ablation at these step counts (K from --samples), pooled.
    #[arg(long)]
    ablate_steps: Option<String>,
    /// Also run the samples ablation at these K (steps from --steps), pooled.
    #[arg(long)]
    ablate_samples: Option<String>,
}

/// How to sample: K, N, the noise seed and the executor.
#[derive(Args)]
struct SamplingArgs {
    /// K: number of trajectories to sample per scene.
    #[arg(long, default_value_t = 5)]
    samples: usize,
    /// N: denoising steps, 1 to 100.
    #[arg(long, default_value_t = 10)]
    steps: usize,
    /// Seed of the counter-based sampler noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Executor: auto (a real GPU adapter if present, else the CPU path), cpu or gpu.
    #[arg(long, default_value = "auto")]
    backend: String,
    /// How the CPU backend stores the denoiser's weights: f32 (the model as defined) or f16
    /// (rounded to half floats, f32 arithmetic: a faster denoising loop at a small deviation,
    /// docs/PERFORMANCE.md); f16 needs --backend cpu.
    #[arg(long, default_value = "f32")]
    denoiser_weights: String,
    /// How the CPU backend runs the encoder's 3×3 convolutions: winograd (F(4×4, 3×3), a
    /// quarter of the multiply-adds) or direct (closer to the exact sum, slower); direct needs
    /// --backend cpu.
    #[arg(long, default_value = "winograd")]
    encoder_convs: String,
    /// How the CPU backend's two denoising threads share the loop: auto (as a team for small K,
    /// by rows above), team or rows; the same numbers every way, only the time differs; team and
    /// rows need --backend cpu.
    #[arg(long, default_value = "auto")]
    denoise_split: String,
}

impl SamplingArgs {
    fn cpu_options(&self) -> Result<CpuOptions> {
        Ok(CpuOptions {
            denoiser_weights: parse_precision(&self.denoiser_weights)?,
            encoder_convs: parse_algorithm(&self.encoder_convs)?,
            denoise_split: parse_split(&self.denoise_split)?,
        })
    }
}

/// The raw inputs of one scene.
#[derive(Args)]
struct SceneArgs {
    /// KITTI velodyne scan (.bin: float32 x, y, z, reflectance, sensor frame).
    #[arg(long, requires_all = ["history", "route"])]
    scan: Option<PathBuf>,
    /// Past ego keyframes: CSV of `x,y` rows in metres, ego frame, oldest → newest, without the current position.
    #[arg(long)]
    history: Option<PathBuf>,
    /// The topometric route: CSV of `x,y` rows in metres, ego frame, in travel order.
    #[arg(long)]
    route: Option<PathBuf>,
}

#[derive(Args)]
struct PredictArgs {
    /// Weights (safetensors, config in metadata).
    #[arg(long)]
    weights: PathBuf,
    /// Preset for a weights file without config metadata (a converted upstream checkpoint): paper or compact.
    #[arg(long)]
    preset: Option<String>,
    #[command(flatten)]
    scene: SceneArgs,
    /// A precomputed raster (safetensors with tensor `bev` [5, H0, W0]) instead of --scan/--history/--route.
    #[arg(long, conflicts_with_all = ["scan", "history", "route"])]
    bev: Option<PathBuf>,
    #[command(flatten)]
    sampling: SamplingArgs,
    /// Caller-supplied noise (safetensors: x_T [K,8,2], z [N,K,8,2], normalised space) instead of --seed.
    #[arg(long)]
    noise: Option<PathBuf>,
    /// Write the trajectories, backend and per-stage timing as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Draw the BEV with the route (blue), the history (orange) and the predictions (green) as PNG.
    #[arg(long)]
    png: Option<PathBuf>,
}

#[derive(Args)]
struct DemoArgs {
    /// Weights (safetensors, config in metadata).
    #[arg(long, default_value = "weights/topodiffuser-compact.safetensors")]
    weights: PathBuf,
    /// Scenes in the dataset format (`topodiffuser dataset`).
    #[arg(long, default_value = "data/examples/kitti-sim")]
    data: PathBuf,
    /// Folder for the figures (one PNG per scene).
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    #[command(flatten)]
    sampling: SamplingArgs,
}

#[derive(Args)]
struct BevArgs {
    #[command(flatten)]
    scene: SceneArgs,
    /// Grid of this preset (paper or compact; default compact), or with --weights the preset of
    /// a weights file without config metadata.
    #[arg(long)]
    preset: Option<String>,
    /// The grid of this weights file's config.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Output raster (safetensors, tensor `bev`).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct InitArgs {
    /// paper or compact.
    #[arg(long, default_value = "compact")]
    preset: String,
    /// Seed of the random initialisation.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output weights file (safetensors, config in metadata, marked untrained).
    #[arg(long)]
    out: PathBuf,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(a) => demo(a),
        Command::Predict(a) => predict(a),
        Command::Bev(a) => bev(a),
        Command::Init(a) => init(a),
        Command::Dataset(a) => dataset(a),
        Command::Eval(a) => eval(a),
        Command::Realism(a) => realism(a),
        Command::Bench(a) => bench(a),
        Command::Adapters => adapters(),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Refuses an image path whose extension is not `.png` (the figures are PNG).
fn png_path(path: &Path) -> Result<()> {
    match path.extension().and_then(|e| e.to_str()) {
        Some(e) if e.eq_ignore_ascii_case("png") => Ok(()),
        _ => Err(Error::input(path, "figures are written as PNG: expected a file name ending in .png")),
    }
}

/// The scene from --scan/--history/--route rasterised on `cfg`'s grid, with a clear error when
/// they are missing, malformed, or miss the grid; and the scene itself.
fn load_scene(a: &SceneArgs, cfg: &ModelConfig) -> Result<(scene::Scene, topodiffuser::bev::Bev)> {
    match (&a.scan, &a.history, &a.route) {
        (Some(s), Some(h), Some(r)) => {
            let scene = scene::Scene::load(s, h, r)?;
            // The library names the field; the error names the file it came from.
            let raster = scene.rasterize_checked(&cfg.bev).map_err(|e| scene::in_files(e, s, h, r))?;
            Ok((scene, raster))
        }
        _ => Err(Error::arg("scene", "give --scan, --history and --route (or --bev)")),
    }
}

/// Says on stderr why `--backend auto` took the CPU path on a machine with a real GPU (the
/// library prints nothing).
fn say_gpu_fallback(p: &Predictor) {
    if let Some(why) = p.gpu_fallback() {
        eprintln!("topodiffuser: {why}; using the CPU path");
    }
}

fn config_of(weights_path: &Path, preset: Option<&str>) -> Result<ModelConfig> {
    weights::TensorFile::open(weights_path)?.config(preset)
}

fn predict(a: PredictArgs) -> Result<()> {
    let backend: BackendChoice = a.sampling.backend.parse()?;
    if let Some(path) = &a.png {
        png_path(path)?;
    }
    let mut predictor = Predictor::load_with(&a.weights, a.preset.as_deref(), backend, a.sampling.samples, a.sampling.cpu_options()?)?;
    say_gpu_fallback(&predictor);
    let cfg = predictor.config().clone();
    let (bev, scene) = match &a.bev {
        Some(path) => (scene::read_bev_file(path, &cfg.bev)?, None),
        None => {
            let (s, raster) = load_scene(&a.scene, &cfg)?;
            (raster.data, Some(s))
        }
    };
    let noise = match &a.noise {
        Some(path) => Noise::from_file(path, a.sampling.samples, a.sampling.steps, cfg.waypoints)?,
        None => Noise::Seeded(a.sampling.seed),
    };
    let opts = PredictOptions { samples: a.sampling.samples, steps: a.sampling.steps, noise };
    // After every input was read and checked, so that a refused one creates no output folder.
    for path in [&a.json, &a.png].into_iter().flatten() {
        ensure_writable(path)?;
    }
    let out = predictor.predict(&bev, &opts)?;

    let label = if predictor.trained() { "trained" } else { "UNTRAINED (random-initialised weights: these are not predictions)" };
    sayln!("weights: {} [{label}], preset {}, backend {}", a.weights.display(), cfg.name, out.backend);
    for (k, traj) in out.trajectories.iter().enumerate() {
        let end = traj.last().unwrap();
        match &out.mode_probs {
            Some(p) => sayln!("  mode {k} (p = {:.3}): end point ({:+.2}, {:+.2}) m", p[k], end[0], end[1]),
            None => sayln!("  sample {k}: end point ({:+.2}, {:+.2}) m", end[0], end[1]),
        }
    }
    let stage = if predictor.is_mtp() { "MTP head".to_string() } else { format!("denoising ({} steps)", a.sampling.steps) };
    sayln!(
        "  time: encoder {:.1} ms, {stage} {:.1} ms, total {:.1} ms",
        out.times.encoder_s * 1e3,
        out.times.denoise_s * 1e3,
        out.times.total_s * 1e3
    );
    if let Some(path) = &a.json {
        let doc = json!({
            "weights": a.weights.display().to_string(),
            "trained": predictor.trained(),
            "label": label,
            "preset": cfg.name,
            "backend": out.backend,
            "samples": a.sampling.samples,
            "steps": a.sampling.steps,
            "noise": match &a.noise { Some(p) => json!({"file": p.display().to_string()}), None => json!({"seed": a.sampling.seed}) },
            "trajectories": out.trajectories,
            "mode_probs": out.mode_probs,
            "timing_s": out.times,
            "dispatches": out.dispatches,
        });
        write_file(path, serde_json::to_string_pretty(&doc).expect("json").as_bytes())?;
    }
    if let Some(path) = &a.png {
        let img = viz::render_scene(
            &bev,
            cfg.bev.height,
            cfg.bev.width,
            &cfg.bev,
            &out.trajectories,
            None,
            scene.as_ref().map(|s| s.history.as_slice()),
        );
        ensure_parent(path)?;
        viz::save_png(&img, path)?;
    }
    Ok(())
}

fn demo(a: DemoArgs) -> Result<()> {
    let mut predictor = Predictor::load_with(&a.weights, None, a.sampling.backend.parse()?, a.sampling.samples, a.sampling.cpu_options()?)?;
    say_gpu_fallback(&predictor);
    predictor.check(a.sampling.samples, a.sampling.steps)?;
    let data = topodiffuser::dataset::DatasetReader::open(&a.data)?;
    let cfg = predictor.config().clone();
    same_grid(&a.weights, &cfg, &a.data, &data.config)?;
    let label = if predictor.trained() { "trained" } else { "UNTRAINED: random weights, not predictions" };
    sayln!(
        "weights {} ({label}), backend {}, K = {}, N = {} steps",
        a.weights.display(),
        predictor.backend_name(),
        a.sampling.samples,
        a.sampling.steps
    );
    sayln!("| scene | kind | minADE (m) | minFDE (m) | hit (2 m) | HD (m) | time |\n|---|---|---|---|---|---|---|");
    std::fs::create_dir_all(&a.out).map_err(|e| Error::io(&a.out, e))?;
    for seq in &data.sequences {
        for r in data.records(seq)? {
            let bev = data.bev(seq, r.frame)?;
            let opts = PredictOptions { samples: a.sampling.samples, steps: a.sampling.steps, noise: Noise::Seeded(a.sampling.seed) };
            let out = predictor.predict(&bev, &opts)?;
            let m = metrics::scene_metrics(&out.trajectories, &r.future, &metrics::MetricOptions::paper())?;
            let kind = r.kind.as_deref().unwrap_or("");
            sayln!(
                "| {} | {kind} | {:.2} | {:.2} | {} | {:.2} | {:.0} ms |",
                r.id,
                m.ade,
                m.fde,
                if m.hit { "yes" } else { "no" },
                m.hd,
                out.times.total_s * 1e3
            );
            let img =
                viz::render_scene(&bev, cfg.bev.height, cfg.bev.width, &cfg.bev, &out.trajectories, Some(&r.future), Some(&r.history));
            viz::save_png(&img, a.out.join(format!("{}.png", r.id)))?;
        }
    }
    sayln!("figures in {} (route blue, history orange, ground truth red, predictions green)", a.out.display());
    Ok(())
}

/// Refuses weights whose raster settings (`config.bev`) are not the dataset's: its rasters were
/// made with those.
fn same_grid(weights: &Path, cfg: &ModelConfig, data: &Path, data_cfg: &ModelConfig) -> Result<()> {
    let differ = scene::bev_fields_differing(&cfg.bev, &data_cfg.bev);
    if !differ.is_empty() {
        return Err(Error::input(
            weights,
            format!(
                "config.bev (preset {}) differs from that of the dataset {} (preset {}): {}; use weights and data of one preset",
                cfg.name,
                data.display(),
                data_cfg.name,
                differ.join(", ")
            ),
        ));
    }
    Ok(())
}

fn bev(a: BevArgs) -> Result<()> {
    let cfg = match &a.weights {
        Some(w) => config_of(w, a.preset.as_deref())?,
        None => ModelConfig::preset(a.preset.as_deref().unwrap_or("compact"))?,
    };
    let (_, raster) = load_scene(&a.scene, &cfg)?;
    let meta = HashMap::from([("format".to_string(), "topodiffuser-bev/1".to_string()), ("config".to_string(), cfg.to_json())]);
    ensure_parent(&a.out)?;
    weights::write_f32(&a.out, &[("bev".into(), vec![5, raster.height, raster.width], raster.data)], meta)?;
    sayln!("wrote {} ([5, {}, {}], preset {})", a.out.display(), raster.height, raster.width, cfg.name);
    Ok(())
}

fn init(a: InitArgs) -> Result<()> {
    let cfg = ModelConfig::preset(&a.preset)?;
    let src = WeightSource::init(a.seed);
    model::build(&cfg, &src)?;
    let meta = HashMap::from([
        (weights::META_FORMAT.to_string(), weights::FORMAT_WEIGHTS.to_string()),
        (weights::META_CONFIG.to_string(), cfg.to_json()),
        (weights::META_TRAINED.to_string(), "false".to_string()),
        ("init_seed".to_string(), a.seed.to_string()),
    ]);
    ensure_parent(&a.out)?;
    weights::write_f32(&a.out, &src.drawn(), meta)?;
    sayln!("wrote {} (preset {}, seed {}, UNTRAINED random weights)", a.out.display(), cfg.name, a.seed);
    Ok(())
}

fn adapters() -> Result<()> {
    use topodiffuser::gpu::device::{self, AdapterPolicy};
    let found = device::survey();
    if found.is_empty() {
        sayln!("wgpu finds no adapter here (no Vulkan, Metal, DX12 or GL driver; lavapipe is in mesa-vulkan-drivers)");
    } else {
        sayln!("wgpu adapters here, best ranked first:");
    }
    for (i, a) in found.iter().enumerate() {
        sayln!(
            "{:>3}. {}{}\n     driver: {}; timestamp queries {}; largest storage binding {} MiB; 1-D convolutions {}",
            i + 1,
            a.describe(),
            if a.real_gpu() { "" } else { " (software)" },
            format!("{} {}", a.info.driver, a.info.driver_info).trim(),
            if a.timestamps { "yes" } else { "no" },
            a.max_storage_binding >> 20,
            a.conv1d
        );
    }
    let filter = device::adapter_filter_from_env();
    match &filter {
        Some(f) => sayln!("{}=`{f}`: only adapters whose name contains it", device::ADAPTER_ENV),
        None => sayln!("{} is not set: any adapter name", device::ADAPTER_ENV),
    }
    let choice = |policy| match device::select_adapter(policy, filter.as_deref()) {
        Ok(Some(a)) => device::AdapterReport::of(&a).describe(),
        Ok(None) => "none: the CPU path (auto takes only real GPUs; software adapters are slower than the CPU)".into(),
        Err(e) => format!("none ({e})"),
    };
    sayln!("--backend gpu opens:  {}", choice(AdapterPolicy::Any));
    sayln!("--backend auto opens: {}", choice(AdapterPolicy::RealGpu));
    Ok(())
}

/// The entries of a comma-separated list, refusing an empty list or an empty entry (`1,,5`).
fn nonempty_list(s: &str, flag: &'static str) -> Result<Vec<String>> {
    let list: Vec<String> = s.split(',').map(|x| x.trim().to_string()).collect();
    if list.iter().any(String::is_empty) {
        return Err(Error::arg(flag, format!("expected a comma-separated list with no empty entry, got `{s}`")));
    }
    Ok(list)
}

fn dataset(a: DatasetArgs) -> Result<()> {
    if a.stride == 0 {
        return Err(Error::arg("stride", "expected at least 1 (keep every N-th sample)"));
    }
    let opts = topodiffuser::dataset::DatasetOptions {
        out: a.out.clone(),
        kitti_dir: a.kitti,
        config: ModelConfig::preset(&a.preset)?,
        sequences: nonempty_list(&a.sequences, "sequences")?,
        seed: a.seed,
        stride: a.stride,
        max_per_sequence: a.max_per_sequence,
        keep_scans: a.keep_scans,
        progress: true,
    };
    let start = std::time::Instant::now();
    let counts = topodiffuser::dataset::write(&opts)?;
    sayln!("wrote {} in {:.0} s (preset {}, seed {})", a.out.display(), start.elapsed().as_secs_f64(), a.preset, a.seed);
    let paper: HashMap<&str, usize> = topodiffuser::dataset::PAPER_COUNTS.into_iter().collect();
    let train: usize = counts.iter().filter(|(s, _)| topodiffuser::dataset::TRAIN.contains(&s.as_str())).map(|(_, n)| n).sum();
    sayln!("| sequence | samples | paper |\n|---|---|---|");
    for (seq, n) in &counts {
        let p = paper.get(seq.as_str()).map_or("–".to_string(), |p| p.to_string());
        sayln!("| {seq} | {n} | {p} |");
    }
    sayln!("| train (00, 02, 05, 07) | {train} | {} |", paper["train"]);
    Ok(())
}

fn parse_precision(s: &str) -> Result<Precision> {
    s.parse().map_err(|e: String| Error::arg("denoiser-weights", e))
}

fn parse_algorithm(s: &str) -> Result<ConvAlgorithm> {
    s.parse().map_err(|e: String| Error::arg("encoder-convs", e))
}

fn parse_split(s: &str) -> Result<DenoiseSplit> {
    s.parse().map_err(|e: String| Error::arg("denoise-split", e))
}

/// A non-empty comma-separated list of numbers.
fn parse_list<T: std::str::FromStr>(s: &str, flag: &'static str) -> Result<Vec<T>> {
    nonempty_list(s, flag)?.iter().map(|x| x.parse().map_err(|_| Error::arg(flag, format!("cannot parse `{x}`")))).collect()
}

fn bench(a: BenchArgs) -> Result<()> {
    if !a.peer_compile && a.peer_compile_samples.is_some() {
        return Err(Error::arg("peer-compile-samples", "chooses the K values of --peer-compile: give --peer-compile as well"));
    }
    if a.peer.is_none() && a.peer_compile {
        return Err(Error::arg("peer-compile", "times torch.compile beside the PyTorch peer: give --peer as well"));
    }
    if a.peer.is_none() && a.peer_device.is_some() {
        return Err(Error::arg("peer-device", "chooses where the PyTorch peer runs: give --peer as well"));
    }
    let peer_device = a.peer_device.as_deref().map(str::parse).transpose()?.unwrap_or_default();
    let opts = topodiffuser::bench::BenchOptions {
        backends: (nonempty_list(&a.backends, "backends")?.iter())
            .map(|b| b.parse().map_err(|e: Error| e.for_arg("backends")))
            .collect::<Result<_>>()?,
        denoiser_weights: nonempty_list(&a.denoiser_weights, "denoiser-weights")?
            .iter()
            .map(|w| parse_precision(w))
            .collect::<Result<_>>()?,
        encoder_convs: parse_algorithm(&a.encoder_convs)?,
        denoise_splits: nonempty_list(&a.denoise_split, "denoise-split")?.iter().map(|s| parse_split(s)).collect::<Result<_>>()?,
        presets: nonempty_list(&a.presets, "presets")?,
        samples: parse_list(&a.samples, "samples")?,
        steps: parse_list(&a.steps, "steps")?,
        warmup: a.warmup,
        iters: a.iters,
        progress: true,
        peer: a.peer,
        peer_compile: a.peer_compile,
        peer_device,
        peer_compile_samples: a
            .peer_compile_samples
            .as_deref()
            .map(|l| parse_list(l, "peer-compile-samples"))
            .transpose()?
            .unwrap_or_default(),
    };
    // The options first, so that a refused run creates no folder for its outputs.
    opts.check()?;
    for path in [&a.json, &a.markdown].into_iter().flatten() {
        ensure_writable(path)?;
    }
    // The peak before the first configuration, as the table's header says (measured after the
    // last one, one reading came out at half of the same hour's others).
    let peak = a.markdown.as_ref().and_then(|_| topodiffuser::bench::fma_peak_gflops());
    let rows = topodiffuser::bench::run(&opts)?;
    let table = topodiffuser::bench::markdown(&rows);
    say!("{table}");
    if let Some(p) = &a.json {
        write_file(p, serde_json::to_string_pretty(&rows).expect("json").as_bytes())?;
    }
    if let Some(p) = &a.markdown {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|c| c.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
            .unwrap_or_else(|| "unknown CPU".into());
        let doc = format!(
            "# Benchmarks\n\nGenerated by `topodiffuser bench {}` on {cpu}, {}. Random weights \
             (latency does not depend on their values); {} warm-up and {} timed predictions per row, the rows of a \
             configuration interleaved prediction by prediction; quantiles are nearest-rank over the timed ones (with \
             fewer than 100, p99 is the max). FLOPs \
             are 2 × the plan's multiply-accumulates, as the model defines them (direct convolutions); {convs} The \
             PyTorch columns (when `--peer` is given) time `train/model.py` ({peer}) on the same weights, K and steps, right \
             after our rows (rows marked `f16 denoiser weights`, from `--denoiser-weights`, store the U-Net's weights \
             as half floats, docs/PERFORMANCE.md; rows marked `denoising as a team` or `by rows`, from \
             `--denoise-split`, pin how the two cores share the denoising loop; a configuration's rows share one peer \
             run).\n\n\
             {gpu}\n\n\
             f32 peak of this machine: {peak} (`bench::fma_peak_gflops`: every thread runs independent AVX-512 FMA \
             chains; threads × FMAs × 16 lanes × 2 FLOP / time, the best of {trials} trials). `encoder GFLOP/s` is the \
             encoder's FLOPs over its median time.\n\n{table}",
            std::env::args().skip(2).collect::<Vec<_>>().join(" "),
            threads(rayon::current_num_threads()),
            a.warmup,
            a.iters,
            peer = match opts.peer_device {
                topodiffuser::bench::PeerDevice::Cpu => format!("PyTorch on the CPU, {}", threads(rayon::current_num_threads())),
                topodiffuser::bench::PeerDevice::Cuda => {
                    "PyTorch on the GPU through CUDA, each timed span ending in a synchronize".to_string()
                }
            },
            convs = match opts.encoder_convs {
                ConvAlgorithm::Winograd =>
                    "the CPU runs the encoder's 3×3 stride-1 convolutions by Winograd F(4×4, 3×3), which \
                    executes a quarter of their multiply-accumulates, so its GFLOP/s are effective rates (docs/PERFORMANCE.md \
                    gives the executed count).",
                ConvAlgorithm::Direct => "the CPU ran every convolution directly (`--encoder-convs direct`).",
            },
            gpu = if rows.iter().any(|r| r.real_gpu) {
                "**Real GPU:** the `gpu` rows ran on the adapter named in the row."
            } else {
                "**Real GPU: not measured on a real GPU.** `gpu` rows, if any, ran on the software adapter named in the row."
            },
            peak = peak.map_or("not measured (no AVX-512F)".to_string(), |g| format!(
                "**{g:.0} GFLOP/s** measured before the first configuration"
            )),
            trials = topodiffuser::bench::PEAK_TRIALS,
        );
        write_file(p, doc.as_bytes())?;
    }
    Ok(())
}

/// `1 thread`, `2 threads`.
fn threads(n: usize) -> String {
    format!("{n} thread{}", if n == 1 { "" } else { "s" })
}

fn realism(a: RealismArgs) -> Result<()> {
    if let Some(p) = &a.png {
        png_path(p)?;
        ensure_writable(p)?;
    }
    let rows = topodiffuser::sim::realism::compare_07(&a.kitti, a.seed, &ModelConfig::paper().bev, a.png.as_deref())?;
    say!("{}", topodiffuser::sim::realism::markdown(&rows));
    Ok(())
}

fn eval(a: EvalArgs) -> Result<()> {
    let backend: BackendChoice = a.sampling.backend.parse()?;
    let steps_grid: Vec<usize> = a.ablate_steps.as_deref().map(|l| parse_list(l, "ablate-steps")).transpose()?.unwrap_or_default();
    let samples_grid: Vec<usize> = a.ablate_samples.as_deref().map(|l| parse_list(l, "ablate-samples")).transpose()?.unwrap_or_default();
    if a.max_scenes == Some(0) {
        return Err(Error::arg("max-scenes", "expected at least 1 scene per sequence"));
    }
    for &k in &samples_grid {
        topodiffuser::predictor::check_samples(k).map_err(|e| e.for_arg("ablate-samples"))?;
    }
    let max_k = samples_grid.iter().copied().chain([a.sampling.samples]).max().unwrap_or(1);
    let mut predictor = Predictor::load_with(&a.weights, a.preset.as_deref(), backend, max_k, a.sampling.cpu_options()?)?;
    say_gpu_fallback(&predictor);
    // Every (steps, K) the table and the ablations will ask for, refused now rather than after
    // the runs before it, under the flag that asked for it.
    predictor.check(a.sampling.samples, a.sampling.steps)?;
    let steps_pairs: Vec<(usize, usize)> = steps_grid.iter().map(|&n| (n, a.sampling.samples)).collect();
    let samples_pairs: Vec<(usize, usize)> = samples_grid.iter().map(|&k| (a.sampling.steps, k)).collect();
    topodiffuser::eval::check_ablation(&predictor, &steps_pairs).map_err(|e| e.for_arg("ablate-steps"))?;
    topodiffuser::eval::check_ablation(&predictor, &samples_pairs).map_err(|e| e.for_arg("ablate-samples"))?;
    let data = topodiffuser::dataset::DatasetReader::open(&a.data)?;
    let opts = topodiffuser::eval::EvalOptions {
        sequences: nonempty_list(&a.sequences, "sequences")?,
        samples: a.sampling.samples,
        steps: a.sampling.steps,
        seed: a.sampling.seed,
        max_scenes: a.max_scenes,
        progress: true,
    };
    for seq in &opts.sequences {
        data.sequence_number(seq).map_err(|e| e.for_arg("sequences"))?;
    }
    let mut mtp = a.mtp.as_deref().map(|w| Predictor::load(w, None, backend, a.sampling.samples)).transpose()?;
    if let Some(m) = &mtp {
        m.check(a.sampling.samples, a.sampling.steps).map_err(|e| e.for_arg("mtp"))?;
    }
    if let Some(path) = &a.json {
        ensure_writable(path)?;
    }
    let rows = topodiffuser::eval::evaluate(&mut predictor, mtp.as_mut(), &data, &opts)?;
    sayln!(
        "weights {} ({}), backend {}, K = {}, N = {} steps",
        a.weights.display(),
        if predictor.trained() { "trained" } else { "UNTRAINED" },
        predictor.backend_name(),
        a.sampling.samples,
        a.sampling.steps
    );
    say!("{}", topodiffuser::eval::markdown(&rows));
    let steps_rows = topodiffuser::eval::ablate(&mut predictor, &data, &opts, &steps_pairs)?;
    let samples_rows = topodiffuser::eval::ablate(&mut predictor, &data, &opts, &samples_pairs)?;
    if !steps_rows.is_empty() {
        say!("{}", topodiffuser::eval::ablation_markdown("denoising steps", &steps_rows));
    }
    if !samples_rows.is_empty() {
        say!("{}", topodiffuser::eval::ablation_markdown("samples K", &samples_rows));
    }
    if let Some(path) = &a.json {
        let doc = json!({"table": rows, "ablation_steps": steps_rows, "ablation_samples": samples_rows});
        write_file(path, serde_json::to_string_pretty(&doc).expect("json").as_bytes())?;
    }
    Ok(())
}

/// Refuses an output file that cannot be written (a directory, no permission), creating its
/// folder: checked before the work whose result it is to hold, which would be lost at the end.
/// A file this creates to find out is removed again.
fn ensure_writable(path: &Path) -> Result<()> {
    ensure_parent(path)?;
    if path.is_dir() {
        return Err(Error::input(path, "is a directory: expected a file name to write"));
    }
    if path.exists() {
        std::fs::OpenOptions::new().append(true).open(path).map_err(|e| Error::io(path, e))?;
    } else if std::fs::symlink_metadata(path).is_err() {
        // Nothing there, not even a dangling link (whose target a probe would create).
        std::fs::OpenOptions::new().write(true).create_new(true).open(path).map_err(|e| Error::io(path, e))?;
        std::fs::remove_file(path).map_err(|e| Error::io(path, e))?;
    }
    Ok(())
}

/// Creates the folder an output file goes in.
fn ensure_parent(path: &Path) -> Result<()> {
    match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) => std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e)),
        None => Ok(()),
    }
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    ensure_parent(path)?;
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}
