//! The CPU executor: runs a [`Plan`] over an arena allocated once, for up to `max_rows` rows.

use std::time::Instant;

use crate::backend::{Backend, RawPrediction, Request, StageTimes};
use crate::error::{Error, Result};
use crate::model::sampler::StepCoefs;
use crate::noise::Noise;
use crate::ops::{conv1d, conv2d, conv_transpose, linear, trajectory};
use crate::plan::{Op, Plan};

/// What the step ops need besides buffers.
struct Ctx<'a> {
    rows: usize,
    samples_per_scene: usize,
    step: Option<&'a StepCoefs>,
    noise: &'a Noise,
}

pub struct CpuBackend {
    bufs: Vec<Vec<f32>>,
    scratch: Vec<f32>,
    max_rows: usize,
    threads: usize,
}

fn scratch_len(op: &Op, rows: usize, threads: usize) -> usize {
    match op {
        Op::Conv2d(c) => conv2d::scratch_len(c, threads),
        Op::ConvTranspose2d(c) => conv_transpose::scratch_len_2d(c),
        Op::Linear(l) => linear::scratch_len(l),
        Op::Conv1d(c) => conv1d::scratch_len(c, rows),
        Op::ConvTranspose1d(c) => conv_transpose::scratch_len_1d(c, rows),
        Op::DdpmStep(_) | Op::Decode(_) => 0,
    }
}

impl CpuBackend {
    /// Allocates every activation buffer and the scratch for up to `max_rows` denoiser rows.
    pub fn new(plan: &Plan, max_rows: usize) -> Self {
        let threads = rayon::current_num_threads().max(1);
        let bufs = (0..plan.buffers.len()).map(|i| vec![0f32; plan.buffer_len(i, max_rows)]).collect();
        let all_ops = plan.encoder.iter().chain(&plan.step).chain(&plan.finish);
        let scratch = vec![0f32; all_ops.map(|op| scratch_len(op, max_rows, threads)).max().unwrap_or(0)];
        CpuBackend { bufs, scratch, max_rows, threads }
    }

    fn run(&mut self, plan: &Plan, op: &Op, ctx: &Ctx) {
        let threads = self.threads;
        let p = |id: usize| plan.params[id].data.as_slice();
        match op {
            Op::Conv2d(c) => {
                let mut y = std::mem::take(&mut self.bufs[c.output]);
                let res = c.residual.map(|r| self.bufs[r].as_slice());
                conv2d::conv2d(c, &self.bufs[c.input], p(c.weight), p(c.bias), res, &mut y, &mut self.scratch, threads);
                self.bufs[c.output] = y;
            }
            Op::ConvTranspose2d(c) => {
                let mut y = std::mem::take(&mut self.bufs[c.output]);
                let add = c.add.map(|r| self.bufs[r].as_slice());
                conv_transpose::conv_transpose2d(c, &self.bufs[c.input], p(c.weight), p(c.bias), add, &mut y, &mut self.scratch, threads);
                self.bufs[c.output] = y;
            }
            Op::Linear(l) => {
                let mut y = std::mem::take(&mut self.bufs[l.output]);
                linear::linear(l, &self.bufs[l.input], p(l.weight), p(l.bias), &mut y, &mut self.scratch, threads);
                self.bufs[l.output] = y;
            }
            Op::Conv1d(c) => {
                let mut y = std::mem::take(&mut self.bufs[c.output]);
                let film = match (c.film, ctx.step, &plan.film) {
                    (Some(_), Some(step), Some(f)) => Some(conv1d::Film {
                        t_row: &p(f.table_t)[step.t as usize * f.width..][..f.width],
                        cond: &self.bufs[f.cond],
                        width: f.width,
                        samples_per_scene: ctx.samples_per_scene,
                    }),
                    _ => None,
                };
                let inputs = conv1d::Conv1dInputs {
                    a: &self.bufs[c.input],
                    b: c.input_b.map(|b| self.bufs[b].as_slice()),
                    residual: c.residual.map(|r| self.bufs[r].as_slice()),
                    film,
                };
                let params =
                    conv1d::Conv1dParams { weight: p(c.weight), bias: p(c.bias), gn: c.gn_mish.as_ref().map(|g| (p(g.gamma), p(g.beta))) };
                conv1d::conv1d(c, ctx.rows, &inputs, &params, &mut y, &mut self.scratch, 1);
                self.bufs[c.output] = y;
            }
            Op::ConvTranspose1d(c) => {
                let mut y = std::mem::take(&mut self.bufs[c.output]);
                conv_transpose::conv_transpose1d(
                    c,
                    ctx.rows,
                    &self.bufs[c.input],
                    p(c.weight),
                    p(c.bias),
                    &mut y,
                    &mut self.scratch,
                    threads,
                );
                self.bufs[c.output] = y;
            }
            Op::DdpmStep(d) => {
                let step = ctx.step.expect("DDPM op runs inside a step");
                let mut x = std::mem::take(&mut self.bufs[d.sample]);
                trajectory::ddpm_step(step, ctx.noise, ctx.rows, plan.waypoints, &mut x, &self.bufs[d.eps]);
                self.bufs[d.sample] = x;
            }
            Op::Decode(d) => {
                let mut y = std::mem::take(&mut self.bufs[d.output]);
                trajectory::decode(d, ctx.rows, plan.waypoints, &self.bufs[d.sample], &mut y);
                self.bufs[d.output] = y;
            }
        }
    }

    /// The contents of buffer `id` (for debugging and tests).
    pub fn buffer(&self, id: usize) -> &[f32] {
        &self.bufs[id]
    }
}

impl Backend for CpuBackend {
    fn name(&self) -> String {
        format!("cpu ({} threads)", self.threads)
    }

    fn max_rows(&self) -> usize {
        self.max_rows
    }

    fn predict(&mut self, plan: &Plan, bev: &[f32], req: &Request) -> Result<RawPrediction> {
        let rows = req.samples;
        if rows > self.max_rows {
            return Err(Error::arg("samples", format!("this predictor was built for at most {} samples, got {rows}", self.max_rows)));
        }
        let start = Instant::now();
        self.bufs[plan.bev][..bev.len()].copy_from_slice(bev);
        let ctx = Ctx { rows, samples_per_scene: req.samples, step: None, noise: &req.noise };
        for op in &plan.encoder {
            self.run(plan, op, &ctx);
        }
        let encoder_s = start.elapsed().as_secs_f64();

        let t = plan.waypoints;
        trajectory::init_sample(&req.noise, rows, t, &mut self.bufs[plan.sample]);
        let mut first_eps = Vec::new();
        for (j, coefs) in req.coefs.iter().enumerate() {
            let ctx = Ctx { step: Some(coefs), ..ctx };
            for op in &plan.step {
                if let (0, Op::DdpmStep(d)) = (j, op) {
                    first_eps = self.bufs[d.eps][..rows * 2 * t].to_vec();
                }
                self.run(plan, op, &ctx);
            }
        }
        for op in &plan.finish {
            self.run(plan, op, &ctx);
        }
        let total_s = start.elapsed().as_secs_f64();
        Ok(RawPrediction {
            trajectories: self.bufs[plan.trajectories][..rows * t * 2].to_vec(),
            sample: self.bufs[plan.sample][..rows * 2 * t].to_vec(),
            first_eps,
            road_map: self.bufs[plan.road_map].clone(),
            cond: self.bufs[plan.cond].clone(),
            mode_logits: plan.mtp.as_ref().map(|m| self.bufs[m.logits][..m.modes].to_vec()),
            times: StageTimes { encoder_s, denoise_s: total_s - encoder_s, total_s, gpu: None },
            dispatches: None,
        })
    }
}
