//! Per-op CPU times, for docs/PERFORMANCE.md: every encoder op with the executor's thread count,
//! every denoiser-step op single-threaded (as each half of the row split runs it), each the best
//! of a few warm repetitions on constant inputs. Not part of the suite; run it by hand:
//!
//! `PRESET=paper ROWS=5 cargo test --release --test cpu_profile -- --ignored --nocapture`
//!
//! Warm repetitions keep an op's weights and input in cache, so ops run faster here than inside
//! a real prediction: the denoiser's ≈ 9 MB of weights stream through once per step there, and
//! each encoder op reads an input the previous op left in L3 or memory (≈ 1.1–1.5× the warm time
//! for the paper encoder; docs/PERFORMANCE.md). `TOP=N` prints N ops per table (default 15);
//! `WEIGHTS=f16` stores the denoiser's weights as the executor's `CpuOptions` would, and
//! `ENCODER=direct` runs the encoder's 3×3 stride-1 convs on the direct kernel instead of Winograd.

use std::time::Instant;

use topodiffuser::ops::conv1d::{Seq, SeqLayout};
use topodiffuser::ops::skinny_gemm::{Kernel, PackedBuf, Precision};
use topodiffuser::ops::{conv1d, conv2d, conv_transpose, linear};
use topodiffuser::plan::{Op, Plan};
use topodiffuser::weights::WeightSource;
use topodiffuser::{model, ConvAlgorithm, ModelConfig};

fn best_of(reps: usize, mut f: impl FnMut()) -> f64 {
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn describe(op: &Op) -> String {
    match op {
        Op::Conv2d(c) => format!("conv2d {}→{} k{} s{} @{}×{}", c.cin, c.cout, c.k, c.stride, c.oh, c.ow),
        Op::ConvTranspose2d(c) => format!("conv_transpose2d {}→{} @{}×{}", c.cin, c.cout, c.oh, c.ow),
        Op::Linear(l) => format!("linear {}×{}→{}", l.rows, l.inp, l.out),
        Op::Conv1d(c) => format!("conv1d {}+{}→{} k{} t{}", c.cin_a, c.cin_b, c.cout, c.k, c.t_out),
        Op::ConvTranspose1d(c) => format!("conv_transpose1d {}→{} t{}", c.cin, c.cout, c.t_out),
        other => other.kind().to_string(),
    }
}

fn report(title: &str, rows: usize, mut times: Vec<(f64, u64, String)>) {
    let total: f64 = times.iter().map(|t| t.0).sum();
    let macs: u64 = times.iter().map(|t| t.1).sum();
    println!("\n{title}: {:.2} ms, {:.1} GFLOP/s over {} ops (K = {rows})", total * 1e3, 2.0 * macs as f64 / total / 1e9, times.len());
    times.sort_by(|a, b| b.0.total_cmp(&a.0));
    let top: usize = std::env::var("TOP").ok().and_then(|s| s.parse().ok()).unwrap_or(15);
    for (t, m, d) in times.iter().take(top) {
        println!("  {:8.1} µs {:5.1} %  {:6.1} GFLOP/s  {d}", t * 1e6, 100.0 * t / total, 2.0 * *m as f64 / t / 1e9);
    }
}

#[test]
#[ignore = "profiling run; see the module docs"]
fn per_op_cpu_times() {
    // On a pool of its own, as the executor runs a prediction: each op's parallel work is then
    // a job of that pool's, not one sent into the global pool from this thread.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(rayon::current_num_threads()).build().expect("the profile's pool");
    pool.install(profile);
}

fn profile() {
    let preset = std::env::var("PRESET").unwrap_or_else(|_| "paper".into());
    let rows: usize = std::env::var("ROWS").ok().and_then(|s| s.parse().ok()).unwrap_or(5);
    let plan: Plan = model::build(&ModelConfig::preset(&preset).unwrap(), &WeightSource::init(0)).unwrap();
    let p = |id: usize| plan.params[id].data.as_slice();
    let threads = rayon::current_num_threads();
    let x = vec![0.1f32; 8 << 20];
    let mut y = vec![0f32; 8 << 20];
    let mut scratch = vec![0f32; 16 << 20];

    let algorithm: ConvAlgorithm = std::env::var("ENCODER").map_or(ConvAlgorithm::Winograd, |a| a.parse().expect("ENCODER: winograd or direct"));
    let mut enc = Vec::new();
    for op in &plan.encoder {
        let packed = match op {
            Op::Conv2d(c) => conv2d::pack(c, p(c.weight), algorithm),
            _ => None,
        };
        let t = best_of(5, || match op {
            Op::Conv2d(c) => {
                conv2d::conv2d(c, &x, p(c.weight), packed.as_ref(), p(c.bias), c.residual.map(|_| x.as_slice()), &mut y, &mut scratch, threads)
            }
            Op::ConvTranspose2d(c) => {
                conv_transpose::conv_transpose2d(c, &x, p(c.weight), p(c.bias), c.add.map(|_| x.as_slice()), &mut y, &mut scratch, threads)
            }
            Op::Linear(l) => linear::linear(l, &x, p(l.weight), p(l.bias), &mut y, &mut scratch, threads),
            _ => {}
        });
        let winograd = packed.as_ref().is_some_and(|p| p.algorithm == ConvAlgorithm::Winograd);
        enc.push((t, op.macs(rows), describe(op) + if winograd { " (Winograd)" } else { "" }));
    }
    report(&format!("encoder ({preset}, {threads} threads)"), rows, enc);

    // The executor's layout for the U-Net's inner convs: channels-last with one zero row at each
    // end (the paper U-Net's k3); the sample and ε̂ convs, which stage channels-first operands in
    // the executor, are timed the same way here (they are tiny).
    let film = plan.film.as_ref();
    let precision: Precision = std::env::var("WEIGHTS").map_or(Precision::F32, |w| w.parse().expect("WEIGHTS: f32 or f16"));
    let last = SeqLayout::ChannelsLast { pad: 1 };
    let seq = Seq { data: &x, layout: last };
    let mut step = Vec::new();
    for op in &plan.step {
        let t = match op {
            Op::Conv1d(c) => {
                let packed = PackedBuf::new(conv1d::pack(c, p(c.weight)), precision);
                let film = c.film.zip(film).map(|(_, f)| conv1d::Film { t_row: &x, cond: &x, width: f.width, samples_per_scene: rows, first_row: 0 });
                let inputs = conv1d::Conv1dInputs { a: seq, b: c.input_b.map(|_| seq), residual: c.residual.map(|_| seq), film };
                let gn = c.gn_mish.as_ref().map(|g| (p(g.gamma), p(g.beta)));
                let params = conv1d::Conv1dParams { packed: packed.as_packed(), bias: p(c.bias), gn, kernel: Kernel::best() };
                best_of(50, || conv1d::conv1d(c, rows, &inputs, &params, &mut y, last, &mut scratch))
            }
            Op::ConvTranspose1d(c) => {
                let packed = PackedBuf::new(conv1d::pack_transposed(c, p(c.weight)), precision);
                let params = conv1d::TransposedParams { packed: packed.as_packed(), bias: p(c.bias), kernel: Kernel::best() };
                best_of(50, || conv1d::conv_transpose1d(c, rows, seq, &params, &mut y, last, &mut scratch))
            }
            _ => continue,
        };
        step.push((t, op.macs(rows), describe(op)));
    }
    report(&format!("one denoiser step ({preset}, 1 thread, warm {precision} weights)"), rows, step);
}
