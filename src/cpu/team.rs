//! The denoising team: two threads that run the denoising loop on all rows together, for small
//! K, where a step is bound by streaming the weights (which the row split makes both threads read
//! in full). The U-Net's 128- and 256-channel convolutions split their output channels between
//! the members ([`shares_of`]), who meet at a [`Barrier`] around them (spinning, then asleep); every
//! other op runs on each member's own rows, as the row split runs it. The members run on two
//! workers of the executor's own pool ([`super::CpuBackend`]'s `pool`), which runs the whole
//! prediction: the members start on workers that have just run the encoder (usually on cores of
//! their own). Up to [`team_max_rows`] rows the executor denoises this way unless
//! [`super::CpuOptions::denoise_split`] pins it.

use std::ops::Range;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::OnceLock;
use std::thread::Thread;
use std::time::{Duration, Instant};

use super::{conv1d_args, keep_first_eps, packed, run, transposed_params, Bufs, Ctx, LoopBufs, Shared, Slot};
use crate::model::sampler::StepCoefs;
use crate::ops::conv1d::{self, Seq};
use crate::ops::skinny_gemm::Precision;
use crate::plan::{Conv1d, ConvTranspose1d, Extent, Op, Plan};

/// The denoising steps (`coefs`) of `ctx.rows` rows as a team on two of `pool`'s workers (the
/// executor's own pool, which the caller runs on), each op shared as `shares` says, until
/// `handover` gives the rest to the row split: returns the steps it ran. Member 0 takes the
/// first ⌈K/2⌉ rows of the ops shared by rows.
pub(super) fn denoise(
    pool: &rayon::ThreadPool,
    sh: &Shared,
    shares: &[Share],
    handover: Handover,
    work: &mut LoopBufs,
    ctx: Ctx,
    coefs: &[StepCoefs],
) -> usize {
    let LoopBufs { bufs, row_lens, scratch, first_eps, spare } = work;
    let (plan, rows) = (sh.plan, ctx.rows);
    let n_bufs = plan.buffers.len();
    let rows_a = rows.div_ceil(2);
    // Both members see every buffer whole (`team_*`) and their own rows of the per-row ones
    // (`rows_view_*`), through raw pointers taken once here. All four views borrow the buffers
    // until they are given back below.
    let team_a = raw_slots(spare.take(n_bufs), bufs);
    let mut team_b = spare.take(n_bufs);
    team_b.extend(team_a.iter().map(Slot::copy_raw));
    let rows_view_a = row_slots(spare.take(n_bufs), &team_a, plan, row_lens, 0..rows_a);
    let rows_view_b = row_slots(spare.take(n_bufs), &team_a, plan, row_lens, rows_a..rows);
    let (mut team_a, mut team_b) = (Bufs::new(team_a, &mut []), Bufs::new(team_b, &mut []));
    let (mut rows_view_a, mut rows_view_b) = (Bufs::new(rows_view_a, &mut []), Bufs::new(rows_view_b, &mut []));
    let [scratch_a, scratch_b] = scratch;
    let (first_a, first_b) = first_eps.split_at_mut(rows_a * 2 * plan.waypoints);
    let barrier = Barrier::new();
    let ctx_a = Ctx { rows: rows_a, ..ctx };
    let ctx_b = Ctx { rows: rows - rows_a, row0: rows_a, ..ctx };
    // The members run on the executor's own workers, which run nothing else (the pool is the
    // executor's alone, and it runs one prediction at a time): member 1's job waits in member
    // 0's worker's queue until another worker takes it, and on a pool shared with another
    // executor every other worker could be a member 0 waiting at its barrier. For the same
    // reason no step op may use rayon (they run with `threads = 1`): a member waiting inside a
    // rayon call could run member 1's job on its own stack.
    let barrier = &barrier;
    let (a, b) = ((&mut team_a, &mut rows_view_a), (&mut team_b, &mut rows_view_b));
    let (steps, steps_b) = pool.join(
        move || run_member(sh, a.0, a.1, scratch_a, first_a, ctx, ctx_a, coefs, shares, handover, 0, barrier),
        move || run_member(sh, b.0, b.1, scratch_b, first_b, ctx, ctx_b, coefs, shares, handover, 1, barrier),
    );
    debug_assert_eq!(steps, steps_b, "the team's members stopped at different steps");
    for bufs in [team_a, team_b, rows_view_a, rows_view_b] {
        spare.give(bufs.into_slots());
    }
    steps
}

/// Raw slots over every buffer, whole, into `v` (a spare, [`super::SpareSlots::take`]): a denoising
/// team's shared view ([`run_member`]). The slots borrow `bufs` for as long as they live, so
/// nothing else reaches the buffers while the members may.
fn raw_slots<'t>(mut v: Vec<Slot<'t>>, bufs: &'t mut [Vec<f32>]) -> Vec<Slot<'t>> {
    v.extend(bufs.iter_mut().map(|b| Slot::Raw(b.as_mut_ptr(), b.len())));
    v
}

/// The rows `rows` of `whole`'s per-row buffers (`row_lens` floats a row), and all of its fixed
/// ones, into `v`: a team member's view of its own rows. Every view comes from the one set of
/// pointers `raw_slots` took: taking `as_mut_ptr` again from a fresh `&mut` borrow would
/// invalidate those taken before.
fn row_slots<'t>(mut v: Vec<Slot<'t>>, whole: &[Slot<'t>], plan: &Plan, row_lens: &[usize], rows: Range<usize>) -> Vec<Slot<'t>> {
    v.extend(whole.iter().zip(&plan.buffers).zip(row_lens).map(|((slot, desc), &row)| match (slot.copy_raw(), desc.extent) {
        (Slot::Raw(ptr, _), Extent::PerRow) => Slot::Raw(ptr.wrapping_add(rows.start * row), rows.len() * row),
        (raw, _) => raw,
    }));
    v
}

impl<'a> Slot<'a> {
    /// A copy of a `Raw` slot: the team's views share one set of pointers ([`raw_slots`]).
    fn copy_raw(&self) -> Slot<'a> {
        match *self {
            Slot::Raw(ptr, len) => Slot::Raw(ptr, len),
            _ => unreachable!("team slots are raw"),
        }
    }
}

/// Up to this many rows the denoising loop runs as a team (`run_member`: the U-Net's heavy
/// convolutions split by output channels, everything else by rows); above it, rows split between
/// the cores (each part runs every op on its rows, no synchronisation). The team halves the
/// weight bytes each core streams through the 128- and 256-channel levels at the cost of meeting
/// 21 times a step, and of reading half of each of their inputs from the other core; with
/// more rows the arithmetic outweighs the stream, and f16 weights halve the stream already.
/// Measured in ms per step (paper and compact share the U-Net; 100 steps, row split vs team,
/// alternating prediction by prediction on one predictor, medians). Session 7, the host at its
/// full FMA peak (490 GFLOP/s): f32 K = 4 0.340 vs 0.290, K = 5 0.373 vs 0.320, K = 8 0.515 vs
/// 0.471; f16 K = 3 0.197 vs 0.193. Session 8, the same kind of host at half its peak (261
/// GFLOP/s measured, 2–7 % steal): f32 K = 3 0.459–0.480 vs 0.387–0.465, K = 4 0.485–0.521 vs
/// 0.485–0.629, K = 5 0.504–0.580 vs 0.533–0.729 with up to twice the p90, K = 6 0.567–0.568 vs
/// 0.653–0.830; f16 K = 2 0.260–0.289 vs 0.271–0.278, K = 3 0.350–0.356 vs 0.372–0.384.
/// Session 9, a host at half its peak again (256 GFLOP/s, up to 10 % steal), after the skinny
/// GEMM passed its columns by class ([`crate::ops::skinny_gemm::MIN_CLASS_COLS`], which the
/// team's calls on all K rows reach from K = 4): f32 K = 4 0.519–0.536 vs 0.471–0.503, K = 5
/// 0.537–0.624 vs 0.553–0.557 (five runs, the team ahead in three and the steadier), K = 6
/// 0.602–0.629 vs 0.609–0.629, K = 8 0.721–0.749 vs 0.790–0.819; f16 K = 2, 3 and 5 even; the
/// paper preset (its encoder between the loops), 30 predictions a run, p50 and p90: K = 5
/// 0.614–0.618 and 0.659–0.754 vs 0.602–0.612 and 0.653–0.680: even. With another process
/// busy on both cores (a `cargo` build), 10 steps, ms: the team at K = 1 11–50 and at K = 5
/// 49–97 against the row split's 5–6 and 15–16 (19–28 at K = 5 once the barrier sleeps, see
/// `SPIN_BEFORE_SLEEP`, still behind the row split's 11–20): a team waits for a member that
/// lost its core, the row split does not. So the threshold stays where the team wins clearly on
/// a host to itself (K ≤ 3, at K = 1 by 1.35–2×); [`super::CpuOptions::denoise_split`] takes the team
/// further on a host whose cores are the engine's (session 7: K = 5 0.373 → 0.320 ms). Since
/// session 14 a team under `auto` also hands over to the row split when a member keeps losing
/// its core (`SLEEPY_STEPS`), which took the contended K = 1 case to the row split's time; on
/// this session's host the team and the row split were even at K = 5 (compact, 100 steps,
/// denoising ms, three runs: 63.5 / 64.6 / 64.6 vs 65.9 / 66.1 / 67.8), so the threshold stays.
pub fn team_max_rows(weights: Precision) -> usize {
    match weights {
        Precision::F32 => 3,
        Precision::F16 => 2,
    }
}

/// How a denoising team shares an op ([`run_member`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Share {
    /// Each member computes its part of the convolution's output channels for all rows.
    Channels,
    /// Each member runs the op on its own rows, as the row split does.
    Rows,
}

/// Convolutions with at least this many weights are heavy: those of the U-Net's 128- and
/// 256-channel levels (a 128→128 k3 conv has 128 · 128 · 3) and the up path's 256→64 conv that
/// leaves them (64 · 256 · 3, as many): 19 convolutions with 92 % of the weights a step streams.
/// Measured at K = 1, 2 and 5 against spans from the 64-channel level on (slower: their inputs
/// cross cores for little weight) and from the 256-channel level only (slower at K = 1–2, the
/// same at K = 5).
const HEAVY_WEIGHTS: usize = 128 * 128 * 3;

/// Per op of the step, how the team shares it: by channels, every convolution from the first to
/// the last heavy one (one stretch, so the members switch between the two ways twice a step);
/// by rows, everything else.
pub(super) fn shares_of(plan: &Plan) -> Vec<Share> {
    let weights = |op: &Op| match op {
        Op::Conv1d(c) => Some(c.weight),
        Op::ConvTranspose1d(c) => Some(c.weight),
        _ => None,
    };
    let heavy = |op: &Op| weights(op).is_some_and(|w| plan.params[w].data.len() >= HEAVY_WEIGHTS);
    let span = plan.step.iter().position(heavy).zip(plan.step.iter().rposition(heavy));
    (plan.step.iter().enumerate())
        .map(|(i, op)| match span {
            Some((a, b)) if (a..=b).contains(&i) && weights(op).is_some() => Share::Channels,
            _ => Share::Rows,
        })
        .collect()
}

/// How long a team member spins at the barrier before it sleeps until the other arrives. The
/// members' waits are a few µs; a longer one means the other member lost its core (to another
/// process, or to the hypervisor), and spinning on would hold this core from whatever took that
/// one, and from the other member itself.
const SPIN_BEFORE_SLEEP: Duration = Duration::from_micros(50);

/// The steps in a row in which a member slept at a meeting after a channel-split op (the other
/// member came later than `SPIN_BEFORE_SLEEP`) that make a team hand over to the row split
/// ([`Handover::WhenSlept`]). Those meetings follow equal halves of work, so a sleep there means
/// the other member lost its core for a while (to another process, or to the hypervisor); the
/// meeting before the first of them follows the rows' ops, where the members' rows differ by
/// one (at K = 1 member 1 has none), and is not counted. Measured (session 14, compact, 100
/// steps, every member's steps recorded): with two busy loops of another process on the two
/// cores a member slept in nearly every step; with the host to itself (a busy host, other
/// tenants outside this VM) in 4.5 % of 13,200 member-steps, three steps in a row 16 times.
/// Denoising ms at K = 1, two runs each, this rule vs one sleepy step vs six in a row vs
/// `team` (never) vs `rows`: host to itself 38.8 / 40.3 vs 48.9 / 47.6 vs 40.1 / 41.6 vs
/// 42.3 / 41.7 vs 66.8 / 63.1; with the two busy loops 122 / 71 vs 121 / 119 vs 135 / 117 vs
/// 145 / 149 vs 124 / 92.
const SLEEPY_STEPS: usize = 3;

/// When a denoising team hands the rest of a prediction's steps to the row split. The two compute
/// the same numbers to the bit, so a prediction may change from one to the other between steps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Handover {
    /// Never: the team runs every step ([`super::DenoiseSplit::Team`]).
    Never,
    /// After [`SLEEPY_STEPS`] steps in a row in which a member slept at a meeting after a
    /// channel-split op: the other member keeps losing its core. The team then waits for it at
    /// every meeting, 21 times a step; the row split does not ([`super::DenoiseSplit::Auto`]).
    WhenSlept,
    /// After this many steps, whatever the waits (the tests: a handover changes no number).
    #[cfg(test)]
    After(usize),
}

/// The two-member barrier of a denoising team: it spins, then sleeps (`SPIN_BEFORE_SLEEP`).
struct Barrier {
    arrived: AtomicUsize,
    generation: AtomicUsize,
    /// Set when a member panics, so that the other stops waiting for it.
    poisoned: AtomicBool,
    /// Per member: its thread, and whether it is going to sleep (so that the other wakes it).
    threads: [OnceLock<Thread>; 2],
    sleeping: [AtomicBool; 2],
    /// The first step after which a member asked to hand the loop to the row split
    /// ([`Barrier::ask_for_rows`]); `usize::MAX` while neither has.
    rows_after: AtomicUsize,
}

impl Barrier {
    fn new() -> Self {
        Barrier {
            arrived: AtomicUsize::new(0),
            generation: AtomicUsize::new(0),
            poisoned: AtomicBool::new(false),
            threads: [OnceLock::new(), OnceLock::new()],
            sleeping: [AtomicBool::new(false), AtomicBool::new(false)],
            rows_after: AtomicUsize::new(usize::MAX),
        }
    }

    /// Asks that the team hand the loop to the row split after step `step`; called before the
    /// meeting that decides `step` ([`Barrier::hands_over`]).
    fn ask_for_rows(&self, step: usize) {
        self.rows_after.fetch_min(step, Ordering::Relaxed);
    }

    /// After the meeting that decides `step`: whether a member asked to hand over by then. Both
    /// members get the same answer: an ask made before the meeting is visible after it, and one
    /// made after it is for a later step (a member asks only about the step it is in), which
    /// leaves this answer as it was.
    fn hands_over(&self, step: usize) -> bool {
        self.rows_after.load(Ordering::Relaxed) <= step
    }

    /// Registers the calling thread as `member` (before its first wait).
    fn join(&self, member: usize) {
        self.threads[member].set(std::thread::current()).expect("a denoising team member joined twice");
    }

    /// Returns once both members have called it; what either wrote before is visible after.
    /// While it waits, it asks for `ahead` (the weights its thread reads next) line by line, into
    /// L2: the waiting is otherwise lost, and the weights come from L3 once per step. Returns
    /// whether this member slept: the other came later than `SPIN_BEFORE_SLEEP`.
    fn wait(&self, member: usize, ahead: &[u8]) -> bool {
        let generation = self.generation.load(Ordering::Acquire);
        if self.arrived.fetch_add(1, Ordering::AcqRel) == 1 {
            self.arrived.store(0, Ordering::Relaxed);
            self.generation.store(generation + 1, Ordering::SeqCst);
            if self.sleeping[1 - member].swap(false, Ordering::SeqCst) {
                self.threads[1 - member].get().expect("both members joined").unpark();
            }
            return false;
        }
        let passed = || {
            assert!(!self.poisoned.load(Ordering::Relaxed), "the other denoising team member panicked");
            self.generation.load(Ordering::Acquire) != generation
        };
        let mut lines = ahead.chunks(64);
        // The clock is read only from the 64th spin on (most waits end before).
        let mut start = None;
        for spins in 1u32.. {
            if passed() {
                return false;
            }
            match lines.next() {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: a prefetch has no architectural effect; the address is inside `ahead`.
                Some(line) => unsafe { std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T1 }>(line.as_ptr().cast()) },
                _ => std::hint::spin_loop(),
            }
            if spins % 64 == 0 && start.get_or_insert_with(Instant::now).elapsed() > SPIN_BEFORE_SLEEP {
                break;
            }
        }
        // Asleep until the other member arrives: it sees the flag (both orders are sequentially
        // consistent, so either it sees the flag or this member sees the new generation) and
        // unparks this thread. The flag is raised again before each sleep, since any unpark
        // (one the other member meant for an earlier meeting, or a spurious one) lowers it; the
        // timeout only bounds how late a panic of the other is noticed.
        loop {
            self.sleeping[member].store(true, Ordering::SeqCst);
            if self.generation.load(Ordering::SeqCst) != generation {
                break;
            }
            assert!(!self.poisoned.load(Ordering::Relaxed), "the other denoising team member panicked");
            std::thread::park_timeout(Duration::from_millis(1));
        }
        self.sleeping[member].store(false, Ordering::Relaxed);
        true
    }
}

/// Poisons the barrier if its member unwinds.
struct PoisonOnPanic<'a>(&'a Barrier);

impl Drop for PoisonOnPanic<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.poisoned.store(true, Ordering::Relaxed);
        }
    }
}

/// One member of a two-thread team that runs the denoising steps on all rows together, until
/// `handover` hands the rest to the row split (it returns the steps it ran). The
/// convolutions [`shares_of`] shares by channels (the U-Net's 128- and 256-channel levels)
/// split their output channels between the two ([`conv1d::channel_split`]), so each core streams
/// half of their weights per step instead of all of them (the row split's cost at small K, where
/// a step is bound by reading the weights); every other op runs on each member's own rows
/// (`row_bufs`, `row_ctx`: member 0 takes the first ⌈K/2⌉), as the row split runs it. The
/// members meet at `barrier` after each channel-split op and before the first of them, each
/// prefetching its part of the next op's weights while it waits (session 5: K = 1 0.261–0.276 →
/// 0.247–0.251 ms per step). `first_eps` holds this member's rows of the first step's ε̂.
#[allow(clippy::too_many_arguments)]
fn run_member(
    sh: &Shared,
    bufs: &Bufs,
    row_bufs: &mut Bufs,
    scratch: &mut [f32],
    first_eps: &mut [f32],
    ctx: Ctx,
    row_ctx: Ctx,
    coefs: &[StepCoefs],
    shares: &[Share],
    handover: Handover,
    member: usize,
    barrier: &Barrier,
) -> usize {
    let _poison = PoisonOnPanic(barrier);
    barrier.join(member);
    let ops = &sh.plan.step;
    // The meeting after this op decides whether the team hands over after the step.
    let decides = shares.iter().rposition(|&s| s == Share::Channels);
    // Whether this member slept at a meeting after a channel-split op since the last decision,
    // and in how many steps in a row it has.
    let (mut slept, mut sleepy_steps) = (false, 0);
    // This member's output channels of a convolution shared by channels.
    let part = |cout: usize, mid: usize| if member == 0 { 0..mid } else { mid..cout };
    let conv_part = |c: &Conv1d| part(c.cout, conv1d::channel_split(c.cout, conv1d::per_group(c)));
    let transposed_part = |c: &ConvTranspose1d| part(c.cout, conv1d::channel_split(c.cout, 1));
    // The packed weights this member reads for op `i` (prefetched while it waits for the op
    // before): its part of a convolution shared by channels (all of a transposed one's, whose
    // phases interleave the two parts); all of one it runs on its rows.
    let mine = |i: usize| -> &[u8] {
        match (&ops[i], shares[i]) {
            (Op::Conv1d(c), Share::Channels) => conv1d::packed_channels(c, packed(sh, c.weight), conv_part(c)).bytes(),
            (Op::Conv1d(c), Share::Rows) => packed(sh, c.weight).bytes(),
            (Op::ConvTranspose1d(c), _) => packed(sh, c.weight).bytes(),
            _ => &[],
        }
    };
    for (j, coefs) in coefs.iter().enumerate() {
        let ctx = Ctx { step: Some(coefs), ..ctx };
        let row_ctx = Ctx { step: Some(coefs), ..row_ctx };
        let mut hand_over = false;
        for (i, op) in ops.iter().enumerate() {
            let next = (i + 1) % ops.len();
            if shares[i] == Share::Rows {
                if j == 0 {
                    keep_first_eps(op, row_bufs, first_eps);
                }
                // Only this member's rows: the other member's are its own until they meet.
                run(sh, op, row_bufs, scratch, &row_ctx, 1);
                if shares[next] == Share::Channels {
                    // Not a sign of a lost core when it sleeps: the members' rows differ by one
                    // (at K = 1 member 1 has none), and the first meeting also waits for member
                    // 1's worker to wake up.
                    barrier.wait(member, mine(next));
                }
                continue;
            }
            let out = op.output();
            let (y, len) = match bufs.slots[out] {
                Slot::Raw(y, len) => (y, len),
                _ => unreachable!("team buffers are raw"),
            };
            match op {
                Op::Conv1d(c) => {
                    let ch = conv_part(c);
                    if !ch.is_empty() {
                        let (inputs, params) = conv1d_args(sh, c, bufs, &ctx);
                        // SAFETY: the members read and write only their own channels of the
                        // output, and only read the inputs; the barrier below orders the writes
                        // before the next op's reads.
                        unsafe { conv1d::conv1d_channels(c, ctx.rows, &inputs, &params, ch, y, len, sh.layouts[out], scratch) };
                    }
                }
                Op::ConvTranspose1d(c) => {
                    let ch = transposed_part(c);
                    if !ch.is_empty() {
                        let x = Seq { data: bufs.get(c.input), layout: sh.layouts[c.input] };
                        // SAFETY: as for the Conv1d above.
                        unsafe {
                            conv1d::conv_transpose1d_channels(
                                c,
                                ctx.rows,
                                x,
                                &transposed_params(sh, c),
                                ch,
                                y,
                                len,
                                sh.layouts[out],
                                scratch,
                            )
                        };
                    }
                }
                _ => unreachable!("shares_of shares only convolutions by channels"),
            }
            if Some(i) != decides {
                slept |= barrier.wait(member, mine(next));
                continue;
            }
            sleepy_steps = if slept { sleepy_steps + 1 } else { 0 };
            let ask = match handover {
                Handover::Never => false,
                Handover::WhenSlept => sleepy_steps >= SLEEPY_STEPS,
                #[cfg(test)]
                Handover::After(steps) => j + 1 >= steps,
            };
            if ask {
                barrier.ask_for_rows(j);
            }
            slept = barrier.wait(member, mine(next));
            hand_over = barrier.hands_over(j);
        }
        // Both members finished the step's ops on their rows: the row split takes it from here.
        if hand_over {
            return j + 1;
        }
    }
    coefs.len()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{Backend, RawPrediction, Request};
    use crate::cpu::{CpuBackend, CpuOptions, DenoiseSplit};
    use crate::model::sampler::Schedule;
    use crate::noise::Noise;
    use crate::weights::WeightSource;
    use crate::{model, ModelConfig};

    /// A team that hands over to the row split part way computes what the row split computes
    /// from the first step, to the bit, at every step the handover can come after (the first,
    /// one in the middle, the last but one, and at K = 1, 2 and 3: the team's members hold a
    /// row each, or one holds none). `tests/cpu_denoise_split.rs` holds a whole team run, the
    /// row split and one core to each other.
    #[test]
    fn a_team_that_hands_over_part_way_computes_what_the_row_split_does() {
        let cfg = ModelConfig::preset("compact").unwrap();
        let plan = model::build(&cfg, &WeightSource::init(3)).unwrap();
        let bev = crate::bev::synthetic(1, cfg.bev.height, cfg.bev.width);
        let coefs = Schedule::new(&cfg.schedule).coefs(5).unwrap();
        let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let run = |k: usize, split: DenoiseSplit, handover: Option<Handover>| {
            two.install(|| {
                let mut cpu = CpuBackend::with_options(&plan, k, CpuOptions { denoise_split: split, ..Default::default() });
                if let Some(h) = handover {
                    cpu.handover = h;
                }
                let mut out = RawPrediction::default();
                let req = Request { samples: k, coefs: &coefs, noise: &Noise::Seeded(7) };
                cpu.predict(&plan, &bev, &req, &mut out).unwrap();
                (out, cpu.team_steps)
            })
        };
        for k in [1, 2, 3] {
            let (rows, team_steps) = run(k, DenoiseSplit::Rows, None);
            assert_eq!(team_steps, 0, "the row split ran {team_steps} steps as a team");
            for after in [1, 3, coefs.len() - 1] {
                let (handed, team_steps) = run(k, DenoiseSplit::Team, Some(Handover::After(after)));
                assert_eq!(team_steps, after, "K = {k}: the team was to hand over after {after} steps");
                for (what, a, b) in [
                    ("sample", &handed.sample, &rows.sample),
                    ("first ε̂", &handed.first_eps, &rows.first_eps),
                    ("trajectories", &handed.trajectories, &rows.trajectories),
                ] {
                    assert_eq!(a.len(), b.len(), "K = {k}, after {after}: {what}");
                    let differ = a.iter().zip(b).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
                    assert_eq!(
                        differ, 0,
                        "K = {k}, handover after {after} steps: {differ} values of the {what} differ from the row split's"
                    );
                }
            }
            // Not vacuous: the steps moved the sample, and the whole team run is a team run.
            assert!(rows.sample.iter().any(|v| v.abs() > 0.1), "K = {k}: the sample is near zero");
            assert_eq!(run(k, DenoiseSplit::Team, None).1, coefs.len());
        }
    }

    /// The team's barrier orders the members' work whether the waiter spins or sleeps (a member
    /// that comes late by more than `SPIN_BEFORE_SLEEP`), and a member that panics while the
    /// other sleeps does not leave it waiting.
    #[test]
    fn the_barrier_holds_a_member_until_the_other_arrives_even_asleep() {
        let barrier = Barrier::new();
        let done = AtomicUsize::new(0);
        std::thread::scope(|scope| {
            scope.spawn(|| {
                barrier.join(1);
                for i in 0..12 {
                    // Every third round, late enough that member 0 goes to sleep.
                    if i % 3 == 0 {
                        std::thread::sleep(SPIN_BEFORE_SLEEP * 40);
                    }
                    done.fetch_add(1, Ordering::SeqCst);
                    barrier.wait(1, &[]);
                }
            });
            barrier.join(0);
            for i in 0..12 {
                barrier.wait(0, &[]);
                // Member 1 has finished round i, and at most started round i + 1.
                let d = done.load(Ordering::SeqCst);
                assert!(d == i + 1 || d == i + 2, "round {i}: member 1 has done {d} rounds");
            }
        });
        let barrier = Barrier::new();
        std::thread::scope(|scope| {
            let late = scope.spawn(|| {
                let _poison = PoisonOnPanic(&barrier);
                barrier.join(1);
                std::thread::sleep(SPIN_BEFORE_SLEEP * 40);
                panic!("member 1 fails before it arrives");
            });
            barrier.join(0);
            let waited = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| barrier.wait(0, &[])));
            assert!(late.join().is_err());
            let message = waited.expect_err("member 0 passed a barrier member 1 never reached");
            let text = message.downcast_ref::<&str>().map(|m| m.to_string()).or_else(|| message.downcast_ref::<String>().cloned());
            assert!(text.is_some_and(|m| m.contains("the other denoising team member panicked")), "member 0 stopped for another reason");
        });
    }

    /// The team shares by channels one stretch of the step that starts and ends at a heavy
    /// convolution and holds every heavy one; nothing outside it. (The split test compares the
    /// team's numbers with one core's, which would hold as well for a team sharing nothing.)
    #[test]
    fn the_team_shares_the_heavy_convolutions_by_channels() {
        let plan = model::build(&ModelConfig::preset("compact").unwrap(), &WeightSource::init(0)).unwrap();
        let shares = shares_of(&plan);
        let weights = |op: &Op| match op {
            Op::Conv1d(c) => Some(plan.params[c.weight].data.len()),
            Op::ConvTranspose1d(c) => Some(plan.params[c.weight].data.len()),
            _ => None,
        };
        let heavy: Vec<usize> = (0..plan.step.len()).filter(|&i| weights(&plan.step[i]).is_some_and(|w| w >= HEAVY_WEIGHTS)).collect();
        let channels: Vec<usize> = (0..plan.step.len()).filter(|&i| shares[i] == Share::Channels).collect();
        assert!(heavy.len() >= 8, "only {} heavy convolutions", heavy.len());
        let (first, last) = (heavy[0], *heavy.last().unwrap());
        assert_eq!(channels, (first..=last).filter(|&i| weights(&plan.step[i]).is_some()).collect::<Vec<_>>());
        let bytes = |ids: &[usize]| ids.iter().map(|&i| weights(&plan.step[i]).unwrap()).sum::<usize>();
        let all: Vec<usize> = (0..plan.step.len()).filter(|&i| weights(&plan.step[i]).is_some()).collect();
        let share = bytes(&channels) as f64 / bytes(&all) as f64;
        println!("{} of {} step ops shared by channels, {:.0} % of the weights", channels.len(), plan.step.len(), share * 100.0);
        assert!(share > 0.9, "the channel split covers only {:.0} % of the weights (the docs say 93 %)", share * 100.0);
        // A team member's output view is the buffer itself (`Bufs::take` on `Slot::Raw`): no step
        // op may read its own output through another view. (The DDPM update works on the sample
        // in place, through the output view alone.)
        for op in &plan.step {
            let reads = match op {
                Op::DdpmStep(d) => vec![d.eps],
                _ => plan.reads(op),
            };
            assert!(!reads.contains(&op.output()), "{} reads its own output", op.kind());
        }
    }
}
