//! Per-kernel GPU times from timestamp queries (one op per compute pass), for docs/GPU_KERNELS.md.
//! Not part of the suite (paper-sized work); run it by hand:
//!
//! `PRESET=paper ROWS=5 cargo test --release --test gpu_profile -- --ignored --nocapture`
//!
//! `CONV1D=narrow,wide` profiles the GPU backend once per 1-D convolution shape (`Conv1dShape`;
//! `wide` is the widest the device allows, `wide256` 256 threads); by default, the adapter's own
//! shape only.

use std::collections::BTreeMap;

use topodiffuser::backend::{Backend, RawPrediction, Request};
use topodiffuser::cpu::CpuBackend;
use topodiffuser::gpu::executor::OpTime;
use topodiffuser::gpu::{test_context, Conv1dShape, GpuBackend};
use topodiffuser::model::sampler::Schedule;
use topodiffuser::weights::WeightSource;
use topodiffuser::{model, ModelConfig, Noise};

#[test]
#[ignore = "profiling run; see the module docs"]
fn per_kernel_gpu_times() {
    let Some(ctx) = test_context() else { return };
    let preset = std::env::var("PRESET").unwrap_or_else(|_| "paper".into());
    let rows: usize = std::env::var("ROWS").ok().and_then(|s| s.parse().ok()).unwrap_or(5);
    let steps: usize = std::env::var("STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(10);
    let cfg = ModelConfig::preset(&preset).unwrap();
    let plan = model::build(&cfg, &WeightSource::init(1)).unwrap();
    let bev = topodiffuser::bev::synthetic(1, cfg.bev.height, cfg.bev.width);
    let coefs = Schedule::new(&cfg.schedule).coefs(steps).unwrap();
    let req = Request { samples: rows, coefs: &coefs, noise: &Noise::Seeded(2) };
    let widest = Conv1dShape::widest(&ctx.gpu.limits);
    let shapes: Vec<Option<Conv1dShape>> = match std::env::var("CONV1D") {
        Err(_) => vec![None],
        Ok(list) => list
            .split(',')
            .map(|s| match (s, s.strip_prefix("wide").map(str::parse::<u32>)) {
                ("narrow", _) => Some(Conv1dShape::Narrow),
                ("wide", _) => Some(widest),
                (_, Some(Ok(threads))) => Some(Conv1dShape::Wide(threads)),
                _ => panic!("CONV1D: expected narrow, wide or wideN (N threads), got `{s}`"),
            })
            .collect(),
    };
    let mut cpu = CpuBackend::new(&plan, rows);
    let mut c = RawPrediction::default();
    cpu.predict(&plan, &bev, &req, &mut c).unwrap();
    cpu.predict(&plan, &bev, &req, &mut c).unwrap();
    let enc_gflop = 2.0 * topodiffuser::plan::Plan::macs(&plan.encoder, rows) as f64 / 1e9;
    let step_gflop = 2.0 * topodiffuser::plan::Plan::macs(&plan.step, rows) as f64 / 1e9;
    println!(
        "{preset} K={rows} N={steps}, cpu: wall {:.3} s; encoder {:.3} s ({:.2} GFLOP/s), denoise {:.3} s ({:.2} GFLOP/s)",
        c.times.total_s,
        c.times.encoder_s,
        enc_gflop / c.times.encoder_s,
        c.times.denoise_s,
        steps as f64 * step_gflop / c.times.denoise_s
    );
    for shape in shapes {
        let mut gpu = match shape {
            Some(shape) => GpuBackend::with_conv1d_shape(ctx.clone(), &plan, rows, shape).unwrap(),
            None => GpuBackend::with_context(ctx.clone(), &plan, rows).unwrap(),
        };
        // Warm-up, then one timed prediction.
        let mut g = RawPrediction::default();
        gpu.predict(&plan, &bev, &req, &mut g).unwrap();
        gpu.predict(&plan, &bev, &req, &mut g).unwrap();
        println!("{preset} K={rows} N={steps} on {}, conv1d {:?}: {} dispatches", gpu.name(), gpu.conv1d_shape(), g.dispatches.unwrap());
        println!(
            "  gpu: wall {:.3} s, host part {:.4} s; timestamps encoder {:.3} s ({:.2} GFLOP/s), denoise {:.3} s ({:.2} GFLOP/s)",
            g.times.total_s,
            g.times.host_s.unwrap_or(f64::NAN),
            g.times.encoder_s,
            enc_gflop / g.times.encoder_s,
            g.times.denoise_s,
            steps as f64 * step_gflop / g.times.denoise_s
        );
        per_kernel(&gpu.profile(&plan, &bev, &req).unwrap());
    }
}

/// Sums the profile's ops per (stage, kernel) and prints them (each op with `ALL` set).
fn per_kernel(times: &[OpTime]) {
    let mut per_kernel: BTreeMap<(&str, String), (u64, f64, usize)> = BTreeMap::new();
    for t in times {
        let e = per_kernel.entry((t.stage, t.kernel.clone())).or_default();
        e.0 += t.macs;
        e.1 += t.seconds;
        e.2 += 1;
        if std::env::var("ALL").is_ok() {
            println!(
                "  {} {} {} {:.3} ms {:.2} GFLOP/s",
                t.stage,
                t.index,
                t.kernel,
                t.seconds * 1e3,
                2.0 * t.macs as f64 / t.seconds / 1e9
            );
        }
    }
    println!("  per kernel (one op per pass; step ops are one denoising step):");
    for ((stage, kernel), (macs, s, n)) in per_kernel {
        println!("  {stage:8} {kernel:28} x{n:3} {:9.3} ms {:7.2} GFLOP/s", s * 1e3, 2.0 * macs as f64 / s / 1e9);
    }
}
