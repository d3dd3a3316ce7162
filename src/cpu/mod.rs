//! The CPU executor: runs a [`Plan`] over an arena allocated once, for up to `max_rows` rows.
//!
//! Threads: a prediction runs whole on the executor's own rayon pool, as many workers as the
//! pool current at load had (the global one, unless inside another), started at load. The
//! encoder's ops split their own work (output pixels) over those workers. The denoising loop
//! runs on two threads (given two), split once per
//! prediction instead: its ops are row-independent (every denoiser row is its own sample), so
//! each of two pool threads runs all N steps on its half of the K rows, with no
//! synchronisation inside the loop. Per-op splitting through rayon was tried first and lost: the
//! denoiser's ops take 10–80 µs, comparable to waking a sleeping worker thread. With at most
//! [`team_max_rows`] rows (where a step is bound by streaming the weights, which the row split
//! makes both threads read in full) two threads instead run the loop as a team (`team.rs`): the
//! U-Net's 128- and 256-channel convolutions split their output channels, the members meeting at
//! a barrier around them (spinning, then asleep), and the rest runs by rows. A prediction runs
//! whole on the executor's own pool of workers, started at load and idle between predictions,
//! so a team starts on two workers that have just run the encoder; when a member keeps losing
//! its core, the team hands the prediction's remaining steps to the row split.
//! [`CpuOptions::denoise_split`] pins either way.
//!
//! Allocation: everything a prediction uses is allocated at load or, for its slot vectors
//! (`SpareSlots`) and the caller's [`RawPrediction`], by the first predictions; after those,
//! a prediction allocates only inside the `gemm` crate (its packing buffers, per call) and
//! rayon (a job-queue block per 63 jobs), as `tests/predictor_embedding.rs` counts.
//!
//! Layouts: the U-Net's activations are kept channels-last with zero rows at both ends
//! (`step_layouts`, [`SeqLayout::ChannelsLast`]), so that the denoiser's convolutions read
//! their GEMM columns in place ([`conv1d`]); the sample, ε̂ and the encoder's maps keep the plan's
//! layout, which the DDPM update, the caller and the GPU backend share.
//!
//! - [`arena`]: where the encoder's intermediate feature maps live (one arena, by lifetime).
//! - `team`: the denoising team (the loop on all rows at once, split by output channels).
//! - This file: [`CpuBackend`] (the buffers and their per-thread views, each op's call, the
//!   encoder, the row split and the final ops).

pub mod arena;
mod team;

pub use team::team_max_rows;

use std::sync::Arc;
use std::time::Instant;

use crate::backend::{refill, Backend, RawPrediction, Request, StageTimes};
use crate::error::{Error, Result};
use crate::model::sampler::StepCoefs;
use crate::noise::Noise;
use crate::ops::conv1d::{self, Seq, SeqLayout};
use crate::ops::conv2d::{self, ConvAlgorithm};
use crate::ops::skinny_gemm::{Kernel, Packed, PackedBuf, Precision};
use crate::ops::{conv_transpose, linear, trajectory};
use crate::plan::{Conv1d, ConvTranspose1d, Extent, Op, Plan};
use arena::Placement;
use team::{Handover, Share};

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
/// encoder's arena ([`arena`]).
enum Slot<'a> {
    Mut(&'a mut [f32]),
    Shared(&'a [f32]),
    Taken,
    /// `(offset, len)` in the encoder arena.
    Arena(usize, usize),
    /// A buffer the two members of a denoising team share ([`team`]).
    Raw(*mut f32, usize),
}

// SAFETY: the references are Send; a `Raw` pointer is shared by the two members of a denoising
// team, which write disjoint parts of it (their output channels, or their own rows) and whose
// reads of the other's part the team's barrier orders after its writes ([`team`]).
unsafe impl Send for Slot<'_> {}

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

    /// The slot vector, for [`SpareSlots::give`].
    fn into_slots(self) -> Vec<Slot<'a>> {
        self.slots
    }

    fn get(&self, id: usize) -> &[f32] {
        match &self.slots[id] {
            Slot::Mut(s) => s,
            Slot::Shared(s) => s,
            Slot::Taken => unreachable!("an op reads its own output buffer {id}"),
            // SAFETY: the placement keeps `offset..offset + len` inside the arena, and apart from
            // the output of the op now reading it (the op's inputs and output are alive together).
            &Slot::Arena(at, len) => unsafe { std::slice::from_raw_parts(self.arena.add(at), len) },
            // SAFETY: a team member reads the other member's part of a buffer only in an op
            // shared by channels, with a barrier between it and the ops that write that part;
            // in an op shared by rows its views hold only its own rows (and the fixed buffers,
            // which no step op writes: `CpuBackend::with_options` asserts it).
            &Slot::Raw(ptr, len) => unsafe { std::slice::from_raw_parts(ptr, len) },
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
            Slot::Raw(ptr, len) => {
                self.slots[id] = Slot::Raw(ptr, len);
                // SAFETY: only an op shared by rows takes its output, through the member's own
                // rows' view, which the other member does not touch. (An op that read its own
                // output would alias here: a unit test in `team.rs` checks that no step op does.)
                unsafe { std::slice::from_raw_parts_mut(ptr, len) }
            }
            _ => unreachable!("buffer {id} is not writable in this part (the plan writes a shared buffer)"),
        }
    }

    fn put(&mut self, id: usize, s: &'a mut [f32]) {
        if !matches!(self.slots[id], Slot::Arena(..) | Slot::Raw(..)) {
            self.slots[id] = Slot::Mut(s);
        }
    }
}

/// Slot vectors kept from one prediction to the next, so that a prediction allocates none: a
/// pass takes one ([`SpareSlots::take`]), fills it within its capacity (one slot per buffer) and
/// gives it back emptied ([`SpareSlots::give`]).
#[derive(Default)]
struct SpareSlots(Vec<Vec<Slot<'static>>>);

impl SpareSlots {
    /// An empty vector with room for a slot per buffer of the plan (`buffers`).
    fn take<'a>(&mut self, buffers: usize) -> Vec<Slot<'a>> {
        let mut v = relifetime(self.0.pop().unwrap_or_default());
        v.reserve(buffers);
        v
    }

    fn give(&mut self, v: Vec<Slot>) {
        self.0.push(relifetime(v));
    }
}

/// `v` emptied, as a vector of slots of another lifetime: only its allocation carries over.
fn relifetime<'a, 'b>(mut v: Vec<Slot<'a>>) -> Vec<Slot<'b>> {
    v.clear();
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: `Slot<'a>` and `Slot<'b>` differ only in a lifetime, so they have one layout, and
    // the vector is empty: no slot of either lifetime is in it.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast::<Slot<'b>>(), 0, v.capacity()) }
}

/// Read-only state every part shares.
struct Shared<'a> {
    plan: &'a Plan,
    /// Per parameter: the denoiser's Conv1d and ConvTranspose1d weights packed for the skinny
    /// GEMM, in [`CpuOptions::denoiser_weights`].
    packed: &'a [Option<PackedBuf>],
    /// Per parameter: the encoder's Conv2d weights packed for their AVX-512 kernel, where the
    /// CPU has one ([`conv2d::pack`]).
    packed_2d: &'a [Option<conv2d::Packed>],
    /// Per buffer, how the CPU lays it out ([`step_layouts`]).
    layouts: &'a [SeqLayout],
}

/// How the CPU executor is set up at load.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CpuOptions {
    /// How the denoiser's convolution weights are stored. [`Precision::F32`] (the default)
    /// computes what the model defines; [`Precision::F16`] rounds them to half floats (the
    /// products and sums stay f32), which halves the bytes a denoising step streams, at a
    /// deviation from f32 that `tests/cpu_f16_weights.rs` bounds. The encoder stays f32.
    pub denoiser_weights: Precision,
    /// How the encoder's 3×3 stride-1 convolutions run (with AVX-512): Winograd F(4×4, 3×3) (the
    /// default: a quarter of the multiply-adds, the sum changed by rounding) or the direct kernel
    /// (closer to the exact sum; a slower encoder, docs/PERFORMANCE.md).
    pub encoder_convs: ConvAlgorithm,
    /// How two cores share the denoising loop: as a team up to [`team_max_rows`] rows (handing
    /// the rest of a prediction to the row split when a member keeps losing its core) and by
    /// rows above (the default), or always one way. Every way computes the same numbers, to the
    /// bit (`tests/cpu_denoise_split.rs`); only the time differs.
    pub denoise_split: DenoiseSplit,
}

/// How the CPU executor's two cores share the denoising loop ([`CpuOptions::denoise_split`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DenoiseSplit {
    /// A team up to [`team_max_rows`] rows, by rows above. A team hands the rest of the
    /// prediction to the row split after three steps in a row in which a member slept at a
    /// meeting, waiting for the other (which had lost its core to another process).
    #[default]
    Auto,
    /// Always a team, every step: the heavy convolutions split by output channels, the members
    /// meeting at a barrier around them (`cpu/team.rs`).
    Team,
    /// Always by rows: each core runs every step on its share of the rows, without meeting.
    Rows,
}

impl std::str::FromStr for DenoiseSplit {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(DenoiseSplit::Auto),
            "team" => Ok(DenoiseSplit::Team),
            "rows" => Ok(DenoiseSplit::Rows),
            other => Err(format!("expected auto, team or rows, got `{other}`")),
        }
    }
}

impl std::fmt::Display for DenoiseSplit {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(match self {
            DenoiseSplit::Auto => "auto",
            DenoiseSplit::Team => "team",
            DenoiseSplit::Rows => "rows",
        })
    }
}

impl CpuOptions {
    /// The most rows a prediction of `max_rows` denoises as a team.
    fn team_rows(&self, max_rows: usize) -> usize {
        match self.denoise_split {
            DenoiseSplit::Auto => max_rows.min(team_max_rows(self.denoiser_weights)),
            DenoiseSplit::Team => max_rows,
            DenoiseSplit::Rows => 0,
        }
    }
}

pub struct CpuBackend {
    /// Per buffer its memory, empty for the feature maps placed in `arena`.
    bufs: Vec<Vec<f32>>,
    /// The encoder's intermediate feature maps, placed by lifetime ([`arena`]).
    arena: Vec<f32>,
    placement: Placement,
    /// One scratch arena per denoising part (the first also serves the encoder).
    scratch: [Vec<f32>; 2],
    /// ε̂ of the first step, `[max_rows, 2, T]`.
    first_eps: Vec<f32>,
    packed: Vec<Option<PackedBuf>>,
    /// Per parameter: the encoder's Conv2d weights packed for their AVX-512 kernel.
    packed_2d: Vec<Option<conv2d::Packed>>,
    /// How a denoising team shares each op of the step (`team::shares_of`).
    team_shares: Vec<Share>,
    /// When a denoising team hands the rest of a prediction to the row split.
    handover: Handover,
    /// The steps the last prediction ran as a team (the tests check that a handover happened).
    team_steps: usize,
    options: CpuOptions,
    layouts: Vec<SeqLayout>,
    /// Per buffer, floats per denoiser row (per-row buffers; in their CPU layout) or in all (fixed).
    row_lens: Vec<usize>,
    max_rows: usize,
    threads: usize,
    /// This executor's own `threads` workers (two or more threads), started at load and idle
    /// between predictions; a prediction runs on them whole, from the encoder to the final ops,
    /// so that a denoising team ([`team`]) starts on two workers that are awake (usually on
    /// cores of their own). Private to this executor, which runs one prediction at a time
    /// (`&mut self`): the team needs its second member's worker free, and a pool shared with
    /// another executor could hold it. `None` with one thread, or if the workers could not be
    /// started: the prediction then runs on the caller's rayon pool, its loop by rows (the same
    /// numbers). An `Arc` so that a prediction holds it without borrowing `self`.
    pool: Option<Arc<rayon::ThreadPool>>,
    /// Slot vectors kept for the next prediction ([`SpareSlots`]).
    spare_slots: SpareSlots,
}

/// Per buffer, its CPU layout: the U-Net's activations (every buffer that only the step's
/// Conv1d and ConvTranspose1d ops write and read, and that is none of the plan's named buffers)
/// channels-last with the zero rows the widest tap needs; everything else (the sample, ε̂, the
/// encoder's maps, what the caller reads) as the plan lays it out.
///
/// # Panics
/// If a convolution reads a channels-last buffer with another `[C, T]` than it was written with
/// (a reshape, which the channels-last layout cannot express; the U-Net builder emits none).
fn step_layouts(plan: &Plan) -> Vec<SeqLayout> {
    let is_conv = |op: &Op| conv_output(op).is_some();
    let pad = plan
        .step
        .iter()
        .map(|op| match op {
            Op::Conv1d(c) => conv1d::pad_needed(c),
            Op::ConvTranspose1d(c) => conv1d::pad_needed_transposed(c),
            _ => 0,
        })
        .max()
        .unwrap_or(0);
    let mut last = vec![false; plan.buffers.len()];
    for op in plan.step.iter().filter(|op| is_conv(op)) {
        last[op.output()] = true;
    }
    let all_ops = plan.encoder.iter().chain(&plan.step).chain(&plan.finish);
    for op in all_ops.filter(|op| !is_conv(op)) {
        for id in plan.reads(op).into_iter().chain([op.output()]) {
            last[id] = false;
        }
    }
    // What the caller reads stays as the plan lays it out.
    for id in
        [Some(plan.sample), plan.eps, Some(plan.trajectories), Some(plan.road_map), Some(plan.cond), Some(plan.bev)].into_iter().flatten()
    {
        last[id] = false;
    }
    // A channels-last buffer is read with the shape it was written with (a reshape would not be).
    let shape = |id: usize| plan.step.iter().filter_map(conv_output).find(|o| o.0 == id).map(|(_, c, t)| (c, t));
    for op in &plan.step {
        let reads: Vec<(usize, usize, usize)> = match op {
            Op::Conv1d(c) => {
                [Some((c.input, c.cin_a, c.t_in)), c.input_b.map(|b| (b, c.cin_b, c.t_in)), c.residual.map(|r| (r, c.cout, c.t_out))]
                    .into_iter()
                    .flatten()
                    .collect()
            }
            Op::ConvTranspose1d(c) => vec![(c.input, c.cin, c.t_in)],
            _ => Vec::new(),
        };
        for (id, c, t) in reads {
            if last[id] {
                assert_eq!(shape(id), Some((c, t)), "step buffer {id} is read as [{c}, {t}] but written with another shape");
            }
        }
    }
    last.iter().map(|&l| if l { SeqLayout::ChannelsLast { pad } } else { SeqLayout::ChannelsFirst }).collect()
}

/// A 1-D convolution's output: `(buffer, channels, time steps)`; `None` for other ops.
fn conv_output(op: &Op) -> Option<(usize, usize, usize)> {
    match op {
        Op::Conv1d(c) => Some((c.output, c.cout, c.t_out)),
        Op::ConvTranspose1d(c) => Some((c.output, c.cout, c.t_out)),
        _ => None,
    }
}

fn scratch_len(op: &Op, rows: usize, threads: usize) -> usize {
    match op {
        Op::Conv2d(c) => conv2d::scratch_len(c, threads),
        Op::ConvTranspose2d(c) => conv_transpose::scratch_len_2d(c),
        Op::Linear(l) => linear::scratch_len(l),
        Op::Conv1d(c) => conv1d::scratch_len(c, rows),
        Op::ConvTranspose1d(c) => conv1d::scratch_len_transposed(c, rows),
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
            let packed = sh.packed_2d[c.weight].as_ref();
            conv2d::conv2d(c, bufs.get(c.input), p(c.weight), packed, p(c.bias), res, y, scratch, threads);
        }
        Op::ConvTranspose2d(c) => {
            let add = c.add.map(|r| bufs.get(r));
            conv_transpose::conv_transpose2d(c, bufs.get(c.input), p(c.weight), p(c.bias), add, y, scratch, threads);
        }
        Op::Linear(l) => linear::linear(l, bufs.get(l.input), p(l.weight), p(l.bias), y, scratch, threads),
        Op::Conv1d(c) => {
            let (inputs, params) = conv1d_args(sh, c, bufs, ctx);
            conv1d::conv1d(c, ctx.rows, &inputs, &params, y, sh.layouts[out], scratch);
        }
        Op::ConvTranspose1d(c) => {
            let x = Seq { data: bufs.get(c.input), layout: sh.layouts[c.input] };
            conv1d::conv_transpose1d(c, ctx.rows, x, &transposed_params(sh, c), y, sh.layouts[out], scratch)
        }
        Op::DdpmStep(d) => {
            let step = ctx.step.expect("DDPM op runs inside a step");
            trajectory::ddpm_step(step, ctx.noise, ctx.row0, ctx.rows, plan.waypoints, y, bufs.get(d.eps));
        }
        Op::Decode(d) => trajectory::decode(d, ctx.rows, plan.waypoints, bufs.get(d.sample), y),
    }
    bufs.put(out, y);
}

/// The packed weight of a denoiser op.
fn packed<'b>(sh: &Shared<'b>, weight: usize) -> Packed<'b> {
    sh.packed[weight].as_ref().expect("the denoiser's weights are packed at load").as_packed()
}

/// A ConvTranspose1d's parameters.
fn transposed_params<'b>(sh: &Shared<'b>, c: &ConvTranspose1d) -> conv1d::TransposedParams<'b> {
    conv1d::TransposedParams { packed: packed(sh, c.weight), bias: &sh.plan.params[c.bias].data, kernel: Kernel::best() }
}

/// A Conv1d's inputs and parameters in this part.
fn conv1d_args<'b>(sh: &Shared<'b>, c: &Conv1d, bufs: &'b Bufs, ctx: &Ctx<'b>) -> (conv1d::Conv1dInputs<'b>, conv1d::Conv1dParams<'b>) {
    let p = |id: usize| sh.plan.params[id].data.as_slice();
    let film = match (c.film, ctx.step, &sh.plan.film) {
        (Some(_), Some(step), Some(f)) => Some(conv1d::Film {
            t_row: &p(f.table_t)[step.t as usize * f.width..][..f.width],
            cond: bufs.get(f.cond),
            width: f.width,
            samples_per_scene: ctx.samples_per_scene,
            first_row: ctx.row0,
        }),
        _ => None,
    };
    let seq = |id: usize| Seq { data: bufs.get(id), layout: sh.layouts[id] };
    let inputs = conv1d::Conv1dInputs { a: seq(c.input), b: c.input_b.map(seq), residual: c.residual.map(seq), film };
    let params = conv1d::Conv1dParams {
        packed: packed(sh, c.weight),
        bias: p(c.bias),
        gn: c.gn_mish.as_ref().map(|g| (p(g.gamma), p(g.beta))),
        kernel: Kernel::best(),
    };
    (inputs, params)
}

/// Before the first step's DDPM update: copies its ε̂ to `first`.
fn keep_first_eps(op: &Op, bufs: &Bufs, first: &mut [f32]) {
    if let Op::DdpmStep(d) = op {
        first.copy_from_slice(&bufs.get(d.eps)[..first.len()]);
    }
}

/// The denoising steps `from..` of one part; ε̂ of the first step (`coefs[0]`) is copied to
/// `first_eps`.
fn denoise_part(sh: &Shared, bufs: &mut Bufs, scratch: &mut [f32], first_eps: &mut [f32], ctx: Ctx, coefs: &[StepCoefs], from: usize) {
    for (j, coefs) in coefs.iter().enumerate().skip(from) {
        let ctx = Ctx { step: Some(coefs), ..ctx };
        for op in &sh.plan.step {
            if j == 0 {
                keep_first_eps(op, bufs, first_eps);
            }
            run(sh, op, bufs, scratch, &ctx, 1);
        }
    }
}

/// What a denoising loop works on: the executor's buffers (whole; each part views its rows of the
/// per-row ones), the floats a row takes in each (`row_lens`), the two parts' scratch, ε̂ of the
/// first step for the prediction's rows, and the slot vectors to make the views with.
struct LoopBufs<'x> {
    bufs: &'x mut [Vec<f32>],
    row_lens: &'x [usize],
    scratch: &'x mut [Vec<f32>; 2],
    first_eps: &'x mut [f32],
    spare: &'x mut SpareSlots,
}

/// The denoising steps `from..` of `coefs` on `ctx.rows` rows split by rows: with two threads and
/// two rows, each runs every step on its part of them (the first part gets the extra row), with
/// no synchronisation inside the loop.
fn denoise_by_rows(sh: &Shared, threads: usize, work: &mut LoopBufs, ctx: Ctx, coefs: &[StepCoefs], from: usize) {
    let LoopBufs { bufs, row_lens, scratch, first_eps, spare } = work;
    let (plan, rows) = (sh.plan, ctx.rows);
    let n_bufs = plan.buffers.len();
    let rows_a = if threads >= 2 && rows >= 2 { rows.div_ceil(2) } else { rows };
    let (mut part_a, mut part_b) = (spare.take(n_bufs), spare.take(n_bufs));
    for ((desc, b), &len) in plan.buffers.iter().zip(bufs.iter_mut()).zip(row_lens.iter()) {
        match desc.extent {
            Extent::PerRow => {
                let (a, rest) = b.split_at_mut(rows_a * len);
                part_a.push(Slot::Mut(a));
                part_b.push(Slot::Mut(&mut rest[..(rows - rows_a) * len]));
            }
            Extent::Fixed => {
                let s: &[f32] = b;
                part_a.push(Slot::Shared(s));
                part_b.push(Slot::Shared(s));
            }
        }
    }
    let (mut part_a, mut part_b) = (Bufs::new(part_a, &mut []), Bufs::new(part_b, &mut []));
    let (eps_a, eps_b) = first_eps.split_at_mut(rows_a * 2 * plan.waypoints);
    let [scratch_a, scratch_b] = scratch;
    let ctx_a = Ctx { rows: rows_a, ..ctx };
    let ctx_b = Ctx { rows: rows - rows_a, row0: rows_a, ..ctx };
    if rows_a == rows {
        denoise_part(sh, &mut part_a, scratch_a, eps_a, ctx_a, coefs, from);
    } else {
        rayon::join(
            || denoise_part(sh, &mut part_a, scratch_a, eps_a, ctx_a, coefs, from),
            || denoise_part(sh, &mut part_b, scratch_b, eps_b, ctx_b, coefs, from),
        );
    }
    spare.give(part_a.into_slots());
    spare.give(part_b.into_slots());
}

impl CpuBackend {
    /// Allocates every activation buffer and the scratch for up to `max_rows` denoiser rows, and
    /// packs the weights; the default [`CpuOptions`].
    pub fn new(plan: &Plan, max_rows: usize) -> Self {
        Self::with_options(plan, max_rows, CpuOptions::default())
    }

    /// [`CpuBackend::new`] with `options`.
    pub fn with_options(plan: &Plan, max_rows: usize, options: CpuOptions) -> Self {
        let threads = rayon::current_num_threads().max(1);
        for op in &plan.step {
            // The row split hands each part only its rows of the per-row buffers.
            assert_eq!(plan.buffers[op.output()].extent, Extent::PerRow, "step op {} writes a fixed buffer", op.kind());
        }
        let placement = arena::place_encoder(plan);
        let layouts = step_layouts(plan);
        let mut row_lens: Vec<usize> = plan.buffers.iter().map(|b| b.len).collect();
        for (id, c, t) in plan.step.iter().filter_map(conv_output) {
            assert_eq!(plan.buffers[id].len, c * t, "step buffer {id}: length is not channels × time");
            row_lens[id] = layouts[id].row_len(c, t);
        }
        let bufs = (0..plan.buffers.len())
            .map(|i| match (placement.offsets[i], plan.buffers[i].extent) {
                (Some(_), _) => Vec::new(),
                (None, Extent::PerRow) => vec![0f32; row_lens[i] * max_rows],
                (None, Extent::Fixed) => vec![0f32; row_lens[i]],
            })
            .collect();
        let arena = vec![0f32; placement.len];
        let all_ops = plan.encoder.iter().chain(&plan.step).chain(&plan.finish);
        let len = all_ops.map(|op| scratch_len(op, max_rows, threads)).max().unwrap_or(0);
        // The second scratch serves half the rows of a row split, or all of a team's.
        let second_rows = max_rows.div_ceil(2).max(options.team_rows(max_rows));
        let step_len = plan.step.iter().map(|op| scratch_len(op, second_rows, 1)).max().unwrap_or(0);
        let mut packed_2d = vec![None; plan.params.len()];
        for op in &plan.encoder {
            if let Op::Conv2d(c) = op {
                packed_2d[c.weight] = conv2d::pack(c, &plan.params[c.weight].data, options.encoder_convs);
            }
        }
        let mut packed = vec![None; plan.params.len()];
        for op in &plan.step {
            let w = match op {
                Op::Conv1d(c) => (c.weight, conv1d::pack(c, &plan.params[c.weight].data)),
                Op::ConvTranspose1d(c) => (c.weight, conv1d::pack_transposed(c, &plan.params[c.weight].data)),
                _ => continue,
            };
            packed[w.0] = Some(PackedBuf::new(w.1, options.denoiser_weights));
        }
        let first_eps = vec![0f32; max_rows * 2 * plan.waypoints];
        let scratch = [vec![0f32; len], vec![0f32; step_len]];
        let team_shares = team::shares_of(plan);
        let pool = (threads >= 2)
            .then(|| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("topodiffuser-cpu-{i}"))
                    .build()
                    .ok()
                    .map(Arc::new)
            })
            .flatten();
        CpuBackend {
            bufs,
            arena,
            placement,
            scratch,
            first_eps,
            packed,
            packed_2d,
            team_shares,
            handover: match options.denoise_split {
                DenoiseSplit::Team => Handover::Never,
                DenoiseSplit::Auto | DenoiseSplit::Rows => Handover::WhenSlept,
            },
            team_steps: 0,
            options,
            layouts,
            row_lens,
            max_rows,
            threads,
            pool,
            spare_slots: SpareSlots::default(),
        }
    }
}

/// Every buffer's slot for a pass that runs on all rows (the encoder and `finish`), in `slots`
/// (empty, from [`SpareSlots::take`]).
fn whole<'a>(plan: &Plan, bufs: &'a mut [Vec<f32>], placement: &Placement, arena: &'a mut [f32], mut slots: Vec<Slot<'a>>) -> Bufs<'a> {
    slots.extend((bufs.iter_mut().zip(&placement.offsets).enumerate()).map(|(id, (b, at))| match at {
        Some(at) => Slot::Arena(*at, plan.buffers[id].len),
        None => Slot::Mut(b.as_mut_slice()),
    }));
    Bufs::new(slots, arena)
}

impl Backend for CpuBackend {
    fn name(&self) -> String {
        let mut name = format!("cpu ({} thread{}", self.threads, if self.threads == 1 { "" } else { "s" });
        if self.options.denoiser_weights == Precision::F16 {
            name += ", f16 denoiser weights";
        }
        match self.options.denoise_split {
            DenoiseSplit::Auto => {}
            DenoiseSplit::Team if self.threads >= 2 => name += ", denoising as a team",
            DenoiseSplit::Rows if self.threads >= 2 => name += ", denoising by rows",
            // One core: neither way of sharing applies.
            _ => {}
        }
        if self.options.encoder_convs == ConvAlgorithm::Direct && conv2d::has_packed_kernels() {
            name += ", direct encoder convs";
        }
        name + ")"
    }

    fn max_rows(&self) -> usize {
        self.max_rows
    }

    fn predict(&mut self, plan: &Plan, bev: &[f32], req: &Request, out: &mut RawPrediction) -> Result<()> {
        // On this executor's own workers. Where the encoder ran on the caller's pool and the team on
        // two workers of its own, asleep since the last prediction, waking them cost ≈ 0.25 ms, and
        // in about a third of the predictions both members started on one core while the other
        // still ran one of the caller's workers spinning down after the encoder: the members then
        // took turns, asleep at nearly every meeting, until three such steps handed the loop to
        // the row split (docs/PERFORMANCE.md, session 17: paper, K = 1, 10 steps, 1.85–7.30 →
        // 1.43–2.17 ms of denoising).
        match self.pool.clone() {
            Some(pool) => pool.install(|| self.predict_here(plan, bev, req, out)),
            None => self.predict_here(plan, bev, req, out),
        }
    }
}

impl CpuBackend {
    /// [`Backend::predict`] on the current rayon pool: this executor's own, which the caller
    /// installed, where it has one (and then a denoising team may run on it).
    fn predict_here(&mut self, plan: &Plan, bev: &[f32], req: &Request, out: &mut RawPrediction) -> Result<()> {
        let rows = req.samples;
        if rows > self.max_rows {
            return Err(Error::arg("samples", format!("this predictor was built for at most {} samples, got {rows}", self.max_rows)));
        }
        let start = Instant::now();
        let sh = Shared { plan, packed: &self.packed, packed_2d: &self.packed_2d, layouts: &self.layouts };
        let ctx = Ctx { rows, row0: 0, samples_per_scene: req.samples, step: None, noise: req.noise };
        let spare = &mut self.spare_slots;
        let n_bufs = plan.buffers.len();
        self.bufs[plan.bev][..bev.len()].copy_from_slice(bev);
        {
            let mut bufs = whole(plan, &mut self.bufs, &self.placement, &mut self.arena, spare.take(n_bufs));
            for op in &plan.encoder {
                run(&sh, op, &mut bufs, &mut self.scratch[0], &ctx, self.threads);
            }
            spare.give(bufs.into_slots());
        }
        let encoder_s = start.elapsed().as_secs_f64();

        let t = plan.waypoints;
        trajectory::init_sample(req.noise, rows, t, &mut self.bufs[plan.sample]);
        let per = 2 * t;
        if !req.coefs.is_empty() {
            let mut work = LoopBufs {
                bufs: &mut self.bufs,
                row_lens: &self.row_lens,
                scratch: &mut self.scratch,
                first_eps: &mut self.first_eps[..rows * per],
                spare,
            };
            let as_team = self.pool.as_deref().filter(|_| rows > 0 && rows <= self.options.team_rows(self.max_rows));
            let done = match as_team {
                Some(pool) => team::denoise(pool, &sh, &self.team_shares, self.handover, &mut work, ctx, req.coefs),
                None => 0,
            };
            self.team_steps = done;
            if done < req.coefs.len() {
                denoise_by_rows(&sh, self.threads, &mut work, ctx, req.coefs, done);
            }
        }
        {
            let mut bufs = whole(plan, &mut self.bufs, &self.placement, &mut self.arena, spare.take(n_bufs));
            for op in &plan.finish {
                run(&sh, op, &mut bufs, &mut self.scratch[0], &ctx, self.threads);
            }
            spare.give(bufs.into_slots());
        }
        let total_s = start.elapsed().as_secs_f64();
        refill(&mut out.trajectories, &self.bufs[plan.trajectories][..rows * t * 2]);
        refill(&mut out.sample, &self.bufs[plan.sample][..rows * per]);
        refill(&mut out.first_eps, if req.coefs.is_empty() { &[] } else { &self.first_eps[..rows * per] });
        refill(&mut out.road_map, &self.bufs[plan.road_map]);
        refill(&mut out.cond, &self.bufs[plan.cond]);
        match &plan.mtp {
            Some(m) => refill(out.mode_logits.get_or_insert_with(Vec::new), &self.bufs[m.logits][..m.modes]),
            None => out.mode_logits = None,
        }
        out.times = StageTimes { encoder_s, denoise_s: total_s - encoder_s, total_s, gpu: None, host_s: None };
        out.dispatches = None;
        Ok(())
    }
}
