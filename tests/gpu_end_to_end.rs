//! The GPU backend end to end (on lavapipe in CI): the PyTorch goldens (tests/common, the same
//! tolerances as the CPU: 1e-4 relative on activations, 1e-4 m on trajectories), agreement with
//! the CPU path (same seed → trajectories within 1e-3 m; same supplied noise → the same),
//! backend selection and the typed errors.
//!
//! The paper preset (17 GFLOP per encoder pass, seconds on lavapipe) runs end to end exactly once
//! (`paper_10_steps_matches_pytorch_and_cpu_on_gpu`); everything else uses small configs.
//! Without an adapter every test prints a loud SKIPPED banner; with TOPODIFFUSER_REQUIRE_GPU=1
//! they fail instead.

mod common;

use std::time::Instant;

use common::Golden;
use topodiffuser::backend::{Backend, RawPrediction, Request};
use topodiffuser::cpu::CpuBackend;
use topodiffuser::gpu::{self, check_limits, AdapterPolicy, Conv1dShape, GpuBackend, GpuContext};
use topodiffuser::model::sampler::Schedule;
use topodiffuser::weights::WeightSource;
use topodiffuser::{model, BackendChoice, Error, ModelConfig, Noise, PredictOptions, Prediction, Predictor};

/// Same seed on both backends: trajectories within this many metres.
const CPU_TRAJ_M: f64 = 1e-3;

fn max_traj_diff(a: &Prediction, b: &Prediction) -> f64 {
    let fa: Vec<f64> = a.trajectories.iter().flatten().flatten().copied().collect();
    let fb: Vec<f64> = b.trajectories.iter().flatten().flatten().copied().collect();
    assert_eq!(fa.len(), fb.len());
    common::worst(fa.iter().zip(&fb).map(|(x, y)| (x - y).abs()))
}

fn golden(name: &str) {
    if gpu::test_context().is_none() {
        return;
    }
    let g = Golden::load(name);
    let mut p = g.predictor(BackendChoice::Gpu);
    assert!(p.backend_name().starts_with("gpu"), "{}", p.backend_name());
    let bev = g.bev();
    let supplied = p.predict(&bev, &g.options(g.supplied_noise())).unwrap();
    g.check(&supplied, "gpu, supplied noise");
    let seeded = p.predict(&bev, &g.options(Noise::Seeded(g.noise_seed))).unwrap();
    g.check(&seeded, "gpu, seeded noise");
    // One plan, one dispatch list: encoder ops + init + N × step ops + decode.
    let plan = p.plan();
    assert_eq!(seeded.dispatches, Some(plan.encoder.len() + 1 + g.steps * plan.step.len() + plan.finish.len()));
}

#[test]
fn small_a_10_steps_matches_pytorch_on_gpu() {
    golden("small_a_10");
}

#[test]
fn small_a_100_steps_matches_pytorch_on_gpu() {
    golden("small_a_100");
}

#[test]
fn small_b_10_steps_matches_pytorch_on_gpu() {
    golden("small_b_10");
}

#[test]
fn small_b_7_steps_k1_matches_pytorch_on_gpu() {
    golden("small_b_7");
}

/// The only paper-preset run of the GPU suite: golden check with the seeded noise (which is the
/// fixture's noise, so this also exercises the GPU Philox end to end), and the CPU path's result.
#[test]
fn paper_10_steps_matches_pytorch_and_cpu_on_gpu() {
    if gpu::test_context().is_none() {
        return;
    }
    let g = Golden::load("paper_10");
    let bev = g.bev();
    let opts = g.options(Noise::Seeded(g.noise_seed));
    let t = Instant::now();
    let mut p = g.predictor(BackendChoice::Gpu);
    let load_s = t.elapsed().as_secs_f64();
    let out = p.predict(&bev, &opts).unwrap();
    g.check(&out, "gpu, seeded noise");
    // The two submissions' timestamps: each pass's GPU time is positive, and together they fit
    // inside the wall time.
    let host_s = out.times.host_s.expect("a GPU prediction reports its CPU part up to the last submission");
    if gpu::test_context().unwrap().gpu.timestamps {
        let t = out.times.gpu.as_ref().expect("the adapter has timestamp queries, so the stages have GPU times");
        assert!(t.encoder_s > 0.0 && t.denoise_s > 0.0, "{t:?}");
        assert!(t.encoder_s + t.denoise_s < out.times.total_s, "GPU {t:?} against a wall time of {} s", out.times.total_s);
    }
    let mut cpu = g.predictor(BackendChoice::Cpu);
    let want = cpu.predict(&bev, &opts).unwrap();
    let d = max_traj_diff(&out, &want);
    assert!(d <= CPU_TRAJ_M, "paper: gpu vs cpu trajectories differ by {d:.2e} m");
    let plan = p.plan();
    let gflop = 2.0 * topodiffuser::plan::Plan::macs(&plan.encoder, 5) as f64 / 1e9;
    println!(
        "paper K=5 N=10 on {}: load {load_s:.2} s, predict wall {:.3} s (host part {host_s:.4} s; gpu encoder {:?} s, denoise {:?} s), {} dispatches, \
         encoder {:.1} GFLOP/s; cpu: wall {:.3} s (encoder {:.3} s, denoise {:.3} s); max |Δtraj| {d:.1e} m",
        p.backend_name(),
        out.times.total_s,
        out.times.gpu.as_ref().map(|g| g.encoder_s),
        out.times.gpu.as_ref().map(|g| g.denoise_s),
        out.dispatches.unwrap(),
        out.times.gpu.as_ref().map_or(f64::NAN, |g| gflop / g.encoder_s),
        want.times.total_s,
        want.times.encoder_s,
        want.times.denoise_s,
    );
}

#[test]
fn compact_random_weights_agree_with_cpu_for_k_1_5_64_and_supplied_noise() {
    if gpu::test_context().is_none() {
        return;
    }
    let cfg = ModelConfig::compact();
    let src = WeightSource::init(3);
    let mut g = Predictor::from_source(cfg.clone(), &src, false, BackendChoice::Gpu, 64).unwrap();
    let mut c = Predictor::from_source(cfg.clone(), &WeightSource::init(3), false, BackendChoice::Cpu, 64).unwrap();
    let bev = topodiffuser::bev::synthetic(3, cfg.bev.height, cfg.bev.width);
    // K = 64 is the buffers' full size; one step keeps lavapipe's share of the test short.
    for (k, steps) in [(1, 3), (5, 10), (64, 1)] {
        let opts = PredictOptions { samples: k, steps, noise: Noise::Seeded(17) };
        let a = g.predict(&bev, &opts).unwrap();
        let b = c.predict(&bev, &opts).unwrap();
        let d = max_traj_diff(&a, &b);
        assert!(d <= CPU_TRAJ_M, "compact K={k}: gpu vs cpu {d:.2e} m");
        common::assert_close(&a.road_map, &b.road_map, "road_map");
        common::assert_close(&a.cond, &b.cond, "cond");
        common::assert_close(&a.first_eps, &b.first_eps, "first_eps");
        if k == 5 {
            let again = g.predict(&bev, &opts).unwrap();
            assert_eq!(a.trajectories, again.trajectories, "K={k}: the GPU path is deterministic");
        }
        assert!(a.times.total_s > 0.0);
    }
    // Caller-supplied noise: the same x_T and z give the same result on both paths.
    let (k, steps, t) = (5, 4, cfg.waypoints);
    let x_t = topodiffuser::rng::init_normals(21, "x_T", k * t * 2);
    let z = topodiffuser::rng::init_normals(22, "z", steps * k * t * 2);
    let noise = Noise::Supplied { samples: k, steps, waypoints: t, x_t, z };
    let opts = PredictOptions { samples: k, steps, noise };
    let a = g.predict(&bev, &opts).unwrap();
    let b = c.predict(&bev, &opts).unwrap();
    let d = max_traj_diff(&a, &b);
    assert!(d <= CPU_TRAJ_M, "compact supplied noise: gpu vs cpu {d:.2e} m");
    common::assert_close(&a.sample_norm, &b.sample_norm, "supplied-noise sample");
    // More rows than allocated is a typed argument error.
    let err = g.predict(&bev, &PredictOptions { samples: 65, steps: 2, noise: Noise::Seeded(0) }).unwrap_err();
    assert!(matches!(err, Error::Arg { .. }), "{err}");
}

/// A real GPU's 1-D convolution shape (wide workgroups, K split over lanes, tree sums), which
/// lavapipe would not be given, run here end to end: compact, K = 5, 10 steps, against the CPU
/// and against the narrow shape this adapter gets.
#[test]
fn compact_with_the_wide_conv1d_shape_agrees_with_cpu_and_the_narrow_shape() {
    let Some(ctx) = gpu::test_context() else { return };
    let cfg = ModelConfig::compact();
    let plan = model::build(&cfg, &WeightSource::init(3)).unwrap();
    let bev = topodiffuser::bev::synthetic(3, cfg.bev.height, cfg.bev.width);
    let coefs = Schedule::new(&cfg.schedule).coefs(10).unwrap();
    let req = Request { samples: 5, coefs: &coefs, noise: &Noise::Seeded(17) };
    let run = |backend: &mut dyn Backend| {
        let mut out = RawPrediction::default();
        backend.predict(&plan, &bev, &req, &mut out).unwrap();
        out.trajectories
    };
    let wide = Conv1dShape::widest(&ctx.gpu.limits);
    let got = run(&mut GpuBackend::with_conv1d_shape(ctx.clone(), &plan, 5, wide).unwrap());
    let narrow = run(&mut GpuBackend::with_conv1d_shape(ctx.clone(), &plan, 5, Conv1dShape::Narrow).unwrap());
    let cpu = run(&mut CpuBackend::new(&plan, 5));
    let diff = |a: &[f32], b: &[f32]| common::worst(a.iter().zip(b).map(|(x, y)| (x - y).abs() as f64));
    let (d_cpu, d_narrow) = (diff(&got, &cpu), diff(&got, &narrow));
    assert!(d_cpu <= CPU_TRAJ_M, "{wide:?}: gpu vs cpu trajectories differ by {d_cpu:.2e} m");
    assert!(d_narrow <= CPU_TRAJ_M, "{wide:?} vs Narrow: trajectories differ by {d_narrow:.2e} m");
    assert_eq!(got.len(), 5 * cfg.waypoints * 2);
    // A shape the kernel cannot take (not a power of two, or more threads than it or this device
    // allows) is a typed error.
    for bad in [Conv1dShape::Wide(96), Conv1dShape::Wide(ctx.gpu.limits.max_compute_invocations_per_workgroup * 2)] {
        let err = GpuBackend::with_conv1d_shape(ctx.clone(), &plan, 5, bad).err().expect("an error");
        assert!(matches!(err, Error::Gpu(_)) && err.to_string().contains("conv1d workgroups"), "{bad:?}: {err}");
    }
    println!("compact K=5 N=10, {wide:?}: max |Δtraj| {d_cpu:.1e} m to the CPU, {d_narrow:.1e} m to Narrow");
}

#[test]
fn auto_uses_a_real_gpu_or_the_cpu_path_never_a_software_adapter() {
    if gpu::test_context().is_none() {
        return;
    }
    let named = gpu::device::adapter_filter_from_env();
    let real = gpu::device::select_adapter(AdapterPolicy::RealGpu, None).unwrap();
    let cfg = ModelConfig::compact();
    let p = Predictor::from_source(cfg, &WeightSource::init(1), false, BackendChoice::Auto, 1).unwrap();
    match (&named, &real) {
        (None, None) => {
            assert!(p.backend_name().starts_with("cpu"), "no real GPU: Auto must pick the CPU, got {}", p.backend_name());
            // No GPU to fall back from: the normal case is not reported as a failure.
            assert_eq!(p.gpu_fallback(), None);
        }
        (None, Some(a)) => {
            assert!(p.backend_name().contains(&a.get_info().name), "Auto should use {}, got {}", a.get_info().name, p.backend_name())
        }
        (Some(_), _) => assert!(p.backend_name().starts_with("gpu"), "{}", p.backend_name()),
    }
    println!("Auto chose: {}", p.backend_name());
}

#[test]
fn errors_are_typed_never_panics() {
    let Some(ctx) = gpu::test_context() else { return };
    // An adapter name that matches nothing.
    let err = gpu::device::select_adapter(AdapterPolicy::Any, Some("no-such-adapter-xyz")).unwrap_err();
    assert!(matches!(&err, Error::Gpu(m) if m.contains("no-such-adapter-xyz")), "{err}");
    // Shader errors (parse, and a binding that contradicts the layout) come back from the error scopes.
    let err = ctx.compile_wgsl("broken", "this is not wgsl", "main").unwrap_err();
    assert!(matches!(err, Error::Gpu(_)), "{err}");
    let bad_binding = "@group(0) @binding(6) var<uniform> x: vec4<f32>;\n@compute @workgroup_size(1) fn main() { _ = x; }";
    let err = ctx.compile_wgsl("bad binding", bad_binding, "main").unwrap_err();
    assert!(matches!(err, Error::Gpu(_)), "{err}");
    // The shared device still works after captured errors.
    ctx.gpu.check().unwrap();
    // Buffers beyond the device limits are refused at load, naming the buffer.
    let plan = model::build(&ModelConfig::compact(), &WeightSource::init(0)).unwrap();
    let mut small = ctx.gpu.limits.clone();
    small.max_storage_buffer_binding_size = 1 << 20;
    let err = check_limits(&plan, 5, &small).unwrap_err();
    assert!(matches!(&err, Error::Gpu(m) if m.contains("max_storage_buffer_binding_size")), "{err}");
    check_limits(&plan, 64, &ctx.gpu.limits).unwrap();
    // A lost device is an error on the next prediction, not a panic.
    let own = GpuContext::open(AdapterPolicy::Any).unwrap().unwrap();
    let mut b = GpuBackend::with_context(own.clone(), &plan, 1).unwrap();
    own.gpu.device.destroy();
    let _ = own.gpu.device.poll(wgpu::PollType::Poll);
    let coefs = topodiffuser::model::sampler::Schedule::new(&ModelConfig::compact().schedule).coefs(2).unwrap();
    let req = topodiffuser::backend::Request { samples: 1, coefs: &coefs, noise: &Noise::Seeded(0) };
    let bev = vec![0f32; plan.buffer_len(plan.bev, 1)];
    use topodiffuser::backend::Backend;
    let err = b.predict(&plan, &bev, &req, &mut Default::default()).unwrap_err();
    assert!(matches!(err, Error::Gpu(_)), "{err}");
    println!("lost device: {err}");
}

#[test]
fn adapter_names_match_case_insensitively_and_vulkan_is_preferred() {
    let Some(ctx) = gpu::test_context() else { return };
    let name = ctx.gpu.info.name.clone();
    let upper = name.to_uppercase();
    let a = gpu::device::select_adapter(AdapterPolicy::Any, Some(&upper[..upper.len().min(6)])).unwrap().unwrap();
    assert!(a.get_info().name.to_lowercase().contains(&name.to_lowercase()[..name.len().min(6)]));
    // A named software adapter is used even where Auto would refuse it.
    let named = gpu::device::select_adapter(AdapterPolicy::RealGpu, Some(&name)).unwrap();
    assert!(named.is_some());
    // lavapipe is also reachable through GL (llvmpipe); the Vulkan one wins.
    if ctx.gpu.info.backend == wgpu::Backend::Vulkan {
        assert_eq!(a.get_info().backend, wgpu::Backend::Vulkan);
    }
    println!("adapter: {} ({:?}, {:?})", name, ctx.gpu.info.backend, ctx.gpu.info.device_type);
}
