use std::time::Instant;
use topodiffuser::ops::{conv1d, conv_transpose};
use topodiffuser::plan::Op;
use topodiffuser::weights::WeightSource;
use topodiffuser::{model, ModelConfig};

fn main() {
    let cfg = ModelConfig::paper();
    let plan = model::build(&cfg, &WeightSource::init(0)).unwrap();
    let rows: usize = std::env::var("ROWS").ok().and_then(|s| s.parse().ok()).unwrap_or(5);
    let mut total = 0.0;
    let mut total_macs = 0u64;
    for op in &plan.step {
        let macs = op.macs(rows);
        let big = vec![0.1f32; 1 << 20];
        let mut y = vec![0f32; 1 << 20];
        let reps = 300;
        let t0 = Instant::now();
        match op {
            Op::Conv1d(c) => {
                let mut scratch = vec![0f32; conv1d::scratch_len(c, rows)];
                let p = |id: usize| plan.params[id].data.as_slice();
                let film = c.film.map(|_| conv1d::Film { t_row: &big, cond: &big, width: plan.film.as_ref().unwrap().width, samples_per_scene: rows, first_row: 0 });
                let inputs = conv1d::Conv1dInputs { a: &big, b: c.input_b.map(|_| big.as_slice()), residual: c.residual.map(|_| big.as_slice()), film };
                let wt = topodiffuser::ops::skinny_gemm::pack(p(c.weight), c.cout, (c.cin_a + c.cin_b) * c.k);
                let params = conv1d::Conv1dParams { weight: p(c.weight), weight_packed: if std::env::var("GENERAL").is_ok() { None } else { Some(&wt) }, bias: p(c.bias), gn: c.gn_mish.as_ref().map(|g| (p(g.gamma), p(g.beta))) };
                for _ in 0..reps {
                    conv1d::conv1d(c, rows, &inputs, &params, &mut y, &mut scratch);
                }
                let dt = t0.elapsed().as_secs_f64() / reps as f64;
                println!("conv1d {:4}+{:4}->{:4} t{} k{}  {:7.1} us  {:6.1} GFLOP/s", c.cin_a, c.cin_b, c.cout, c.t_out, c.k, dt * 1e6, 2.0 * macs as f64 / dt / 1e9);
                total += dt;
            }
            Op::ConvTranspose1d(c) => {
                let p = |id: usize| plan.params[id].data.as_slice();
                let mut scratch = vec![0f32; conv_transpose::scratch_len_1d(c, rows)];
                for _ in 0..reps {
                    conv_transpose::conv_transpose1d(c, rows, &big, p(c.weight), p(c.bias), &mut y, &mut scratch, 1);
                }
                let dt = t0.elapsed().as_secs_f64() / reps as f64;
                println!("convT1d {:4}->{:4} t{}  {:7.1} us  {:6.1} GFLOP/s", c.cin, c.cout, c.t_out, dt * 1e6, 2.0 * macs as f64 / dt / 1e9);
                total += dt;
            }
            other => println!("{}", other.kind()),
        }
        total_macs += macs;
    }
    println!("total {:.1} us, {:.1} MFLOP, {:.1} GFLOP/s", total * 1e6, 2.0 * total_macs as f64 / 1e6, 2.0 * total_macs as f64 / total / 1e9);
}
