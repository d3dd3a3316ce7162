//! The CPU executor: runs a [`Plan`] over an arena allocated once, for up to `max_rows` rows.
//!
//! Threads: the encoder's ops split their own work (tiles of output pixels) over the cores.
//! The denoising loop is split once per prediction instead: its ops are row-independent (every
//! denoiser row is its own sample), so each core runs all N steps on its share of the K rows,
//! with no synchronisation inside the loop. Per-op splitting was tried first and lost: the
//! denoiser's ops take 10–80 µs, comparable to waking a sleeping worker thread.

use std::time::Instant;

use crate::backend::{Backend, RawPrediction, Request, StageTimes};
use crate::error::{Error, Result};
use crate::model::sampler::StepCoefs;
use crate::noise::Noise;
use crate::cpu_arena::{self, Placement};
use crate::ops::{conv1d, conv2d, conv2d_direct, conv_transpose, linear, skinny_gemm, trajectory};
use crate::plan::{Extent, Op, Plan};

/// What an op needs besides buffers: which rows it runs on and the step's data.
#[derive(Clone, Copy)]
struct Ctx<'a> {
    /// Rows in this part.
    rows: usize,
    /// Global index of the part's first row (noise and FiLM scene lookups).
    row0: usize,
    samples_per_scene: usize,
    step: Option<&'a StepCoefs>,
    noise: &'a Noise,
}

/// One thread's view of the buffers: per buffer, its rows of this part (mutable), a read-only
/// buffer shared by all parts, nothing while an op holds it as its output, or a place in the
/// encoder's arena ([`crate::cpu_arena`]).
enum Slot<'a> {
    Mut(&'a mut [f32]),
    Shared(&'a [f32]),
    Taken,
    /// `(offset, len)` in the encoder arena.
    Arena(usize, usize),
}

struct Bufs<'a> {
    slots: Vec<Slot<'a>>,
    /// The encoder arena, borrowed mutably for `'a`; slices of it are made per op.
    arena: *mut f32,
    _arena: std::marker::PhantomData<&'a mut [f32]>,
}

// SAFETY: `arena` stands for the `&'a mut [f32]` it was made from (a unique borrow, which is
// Send); the slots are references.
unsafe impl Send for Bufs<'_> {}

impl<'a> Bufs<'a> {
    fn new(slots: Vec<Slot<'a>>, arena: &'a mut [f32]) -> Self {
        Bufs { slots, arena: arena.as_mut_ptr(), _arena: std::marker::PhantomData }
    }

    fn get(&self, id: usize) -> &[f32] {
        match &self.slots[id] {
            Slot::Mut(s) => s,
            Slot::Shared(s) => s,
            Slot::Taken => unreachable!("an op reads its own output buffer {id}"),
            // SAFETY: the placement keeps `offset..offset + len` inside the arena, and apart from
            // the output of the op now reading it (the op's inputs and output are alive together).
            &Slot::Arena(at, len) => unsafe { std::slice::from_raw_parts(self.arena.add(at), len) },
        }
    }

    fn take(&mut self, id: usize) -> &'a mut [f32] {
        match std::mem::replace(&mut self.slots[id], Slot::Taken) {
            Slot::Mut(s) => s,
            Slot::Arena(at, len) => {
                self.slots[id] = Slot::Arena(at, len);
                // SAFETY: as in `get`: no buffer alive during this op overlaps the output, and
                // the slice is handed back through `put` when the op ends.
                unsafe { std::slice::from_raw_parts_mut(self.arena.add(at), len) }
            }
            _ => unreachable!("buffer {id} is not writable in this part (the plan writes a shared buffer)"),
        }
    }

    fn put(&mut self, id: usize, s: &'a mut [f32]) {
        if !matches!(self.slots[id], Slot::Arena(..)) {
            self.slots[id] = Slot::Mut(s);
        }
    }
}

/// Read-only state every part shares.
struct Shared<'a> {
    plan: &'a Plan,
    /// Per parameter: the weights packed for the AVX-512 kernels (the encoder's Conv2d for the
    /// direct kernel, the denoiser's Conv1d for the skinny GEMM), when the CPU runs them.
    packed: &'a [Option<Vec<f32>>],
}

pub struct CpuBackend {
    /// Per buffer its memory, empty for the feature maps placed in `arena`.
    bufs: Vec<Vec<f32>>,
    /// The encoder's intermediate feature maps, placed by lifetime ([`crate::cpu_arena`]).
    arena: Vec<f32>,
    placement: Placement,
    /// One scratch arena per denoising part (the first also serves the encoder).
    scratch: [Vec<f32>; 2],
    /// ε̂ of the first step, `[max_rows, 2, T]`.
    first_eps: Vec<f32>,
    packed: Vec<Option<Vec<f32>>>,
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

/// Runs one op of a part; `threads` is what the op itself may use.
fn run(sh: &Shared, op: &Op, bufs: &mut Bufs, scratch: &mut [f32], ctx: &Ctx, threads: usize) {
    let plan = sh.plan;
    let p = |id: usize| plan.params[id].data.as_slice();
    let out = op.output();
    let y = bufs.take(out);
    match op {
        Op::Conv2d(c) => {
            let res = c.residual.map(|r| bufs.get(r));
            conv2d::conv2d(c, bufs.get(c.input), p(c.weight), sh.packed[c.weight].as_deref(), p(c.bias), res, y, scratch, threads);
        }
        Op::ConvTranspose2d(c) => {
            let add = c.add.map(|r| bufs.get(r));
            conv_transpose::conv_transpose2d(c, bufs.get(c.input), p(c.weight), p(c.bias), add, y, scratch, threads);
        }
        Op::Linear(l) => linear::linear(l, bufs.get(l.input), p(l.weight), p(l.bias), y, scratch, threads),
        Op::Conv1d(c) => {
            let film = match (c.film, ctx.step, &plan.film) {
                (Some(_), Some(step), Some(f)) => Some(conv1d::Film {
                    t_row: &p(f.table_t)[step.t as usize * f.width..][..f.width],
                    cond: bufs.get(f.cond),
                    width: f.width,
                    samples_per_scene: ctx.samples_per_scene,
                    first_row: ctx.row0,
                }),
                _ => None,
            };
            let inputs = conv1d::Conv1dInputs {
                a: bufs.get(c.input),
                b: c.input_b.map(|b| bufs.get(b)),
                residual: c.residual.map(|r| bufs.get(r)),
                film,
            };
            let params = conv1d::Conv1dParams {
                weight: p(c.weight),
                weight_packed: sh.packed[c.weight].as_deref(),
                bias: p(c.bias),
                gn: c.gn_mish.as_ref().map(|g| (p(g.gamma), p(g.beta))),
            };
            conv1d::conv1d(c, ctx.rows, &inputs, &params, y, scratch);
        }
        Op::ConvTranspose1d(c) => {
            conv_transpose::conv_transpose1d(c, ctx.rows, bufs.get(c.input), p(c.weight), p(c.bias), y, scratch, threads)
        }
        Op::DdpmStep(d) => {
            let step = ctx.step.expect("DDPM op runs inside a step");
            trajectory::ddpm_step(step, ctx.noise, ctx.row0, ctx.rows, plan.waypoints, y, bufs.get(d.eps));
        }
        Op::Decode(d) => trajectory::decode(d, ctx.rows, plan.waypoints, bufs.get(d.sample), y),
    }
    bufs.put(out, y);
}

/// All N denoising steps of one part; ε̂ of the first step is copied to `first_eps`.
fn denoise(sh: &Shared, mut bufs: Bufs, scratch: &mut [f32], first_eps: &mut [f32], ctx: Ctx, coefs: &[StepCoefs]) {
    for (j, coefs) in coefs.iter().enumerate() {
        let ctx = Ctx { step: Some(coefs), ..ctx };
        for op in &sh.plan.step {
            if let (0, Op::DdpmStep(d)) = (j, op) {
                first_eps.copy_from_slice(&bufs.get(d.eps)[..first_eps.len()]);
            }
            run(sh, op, &mut bufs, scratch, &ctx, 1);
        }
    }
}

impl CpuBackend {
    /// Allocates every activation buffer and the scratch for up to `max_rows` denoiser rows.
    pub fn new(plan: &Plan, max_rows: usize) -> Self {
        let threads = rayon::current_num_threads().max(1);
        for op in &plan.step {
            // The row split hands each part only its rows of the per-row buffers.
            assert_eq!(plan.buffers[op.output()].extent, Extent::PerRow, "step op {} writes a fixed buffer", op.kind());
        }
        let placement = cpu_arena::place_encoder(plan);
        let bufs = (0..plan.buffers.len())
            .map(|i| if placement.offsets[i].is_some() { Vec::new() } else { vec![0f32; plan.buffer_len(i, max_rows)] })
            .collect();
        let arena = vec![0f32; placement.len];
        let all_ops = plan.encoder.iter().chain(&plan.step).chain(&plan.finish);
        let len = all_ops.map(|op| scratch_len(op, max_rows, threads)).max().unwrap_or(0);
        let step_len = plan.step.iter().map(|op| scratch_len(op, max_rows.div_ceil(2), 1)).max().unwrap_or(0);
        let mut packed = vec![None; plan.params.len()];
        if conv2d_direct::available() {
            for op in &plan.encoder {
                if let Op::Conv2d(c) = op {
                    packed[c.weight] = Some(conv2d_direct::pack(c, &plan.params[c.weight].data));
                }
            }
        }
        if skinny_gemm::available() {
            for op in &plan.step {
                if let Op::Conv1d(c) = op {
                    let kk = (c.cin_a + c.cin_b) * c.k;
                    packed[c.weight] = Some(skinny_gemm::pack(&plan.params[c.weight].data, c.cout, kk));
                }
            }
        }
        let first_eps = vec![0f32; max_rows * 2 * plan.waypoints];
        CpuBackend { bufs, arena, placement, scratch: [vec![0f32; len], vec![0f32; step_len]], first_eps, packed, max_rows, threads }
    }
}

/// Every buffer's slot for a pass that runs on all rows (the encoder and `finish`).
fn whole<'a>(plan: &Plan, bufs: &'a mut [Vec<f32>], placement: &Placement, arena: &'a mut [f32]) -> Bufs<'a> {
    let slots = (bufs.iter_mut().zip(&placement.offsets).enumerate())
        .map(|(id, (b, at))| match at {
            Some(at) => Slot::Arena(*at, plan.buffers[id].len),
            None => Slot::Mut(b.as_mut_slice()),
        })
        .collect();
    Bufs::new(slots, arena)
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
        let sh = Shared { plan, packed: &self.packed };
        let ctx = Ctx { rows, row0: 0, samples_per_scene: req.samples, step: None, noise: req.noise };
        self.bufs[plan.bev][..bev.len()].copy_from_slice(bev);
        {
            let mut bufs = whole(plan, &mut self.bufs, &self.placement, &mut self.arena);
            for op in &plan.encoder {
                run(&sh, op, &mut bufs, &mut self.scratch[0], &ctx, self.threads);
            }
        }
        let encoder_s = start.elapsed().as_secs_f64();

        let t = plan.waypoints;
        trajectory::init_sample(req.noise, rows, t, &mut self.bufs[plan.sample]);
        let per = 2 * t;
        if !req.coefs.is_empty() {
            // Two parts when there are two cores and two rows; part a gets the extra row.
            let rows_a = if self.threads >= 2 && rows >= 2 { rows.div_ceil(2) } else { rows };
            let (mut part_a, mut part_b) = (Vec::new(), Vec::new());
            for (desc, b) in plan.buffers.iter().zip(self.bufs.iter_mut()) {
                match desc.extent {
                    Extent::PerRow => {
                        let (a, rest) = b.split_at_mut(rows_a * desc.len);
                        part_a.push(Slot::Mut(a));
                        part_b.push(Slot::Mut(&mut rest[..(rows - rows_a) * desc.len]));
                    }
                    Extent::Fixed => {
                        let s: &[f32] = b;
                        part_a.push(Slot::Shared(s));
                        part_b.push(Slot::Shared(s));
                    }
                }
            }
            let (eps_a, eps_b) = self.first_eps[..rows * per].split_at_mut(rows_a * per);
            let [scratch_a, scratch_b] = &mut self.scratch;
            let ctx_a = Ctx { rows: rows_a, ..ctx };
            let ctx_b = Ctx { rows: rows - rows_a, row0: rows_a, ..ctx };
            let coefs = req.coefs;
            if rows_a == rows {
                denoise(&sh, Bufs::new(part_a, &mut []), scratch_a, eps_a, ctx_a, coefs);
            } else {
                rayon::join(
                    || denoise(&sh, Bufs::new(part_a, &mut []), scratch_a, eps_a, ctx_a, coefs),
                    || denoise(&sh, Bufs::new(part_b, &mut []), scratch_b, eps_b, ctx_b, coefs),
                );
            }
        }
        {
            let mut bufs = whole(plan, &mut self.bufs, &self.placement, &mut self.arena);
            for op in &plan.finish {
                run(&sh, op, &mut bufs, &mut self.scratch[0], &ctx, self.threads);
            }
        }
        let total_s = start.elapsed().as_secs_f64();
        Ok(RawPrediction {
            trajectories: self.bufs[plan.trajectories][..rows * t * 2].to_vec(),
            sample: self.bufs[plan.sample][..rows * per].to_vec(),
            first_eps: if req.coefs.is_empty() { Vec::new() } else { self.first_eps[..rows * per].to_vec() },
            road_map: self.bufs[plan.road_map].clone(),
            cond: self.bufs[plan.cond].clone(),
            mode_logits: plan.mtp.as_ref().map(|m| self.bufs[m.logits][..m.modes].to_vec()),
            times: StageTimes { encoder_s, denoise_s: total_s - encoder_s, total_s, gpu: None },
            dispatches: None,
        })
    }
}
