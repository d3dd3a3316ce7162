//! The denoiser's 1-D convolutions on the CPU: plain (with the ResBlock epilogue fused: bias →
//! GroupNorm + Mish → FiLM bias → residual) and transposed.
//!
//! The executor keeps the U-Net's activations channels-last (`[R, T + 2·pad, C]`, zero rows
//! padding each row's ends, [`SeqLayout::ChannelsLast`]): then output time `t` of a convolution
//! reads the input rows `t·s − pad ..`, one run of `k·C` consecutive floats, and that run is
//! column `t` of the convolution's GEMM as it lies, so [`skinny_gemm::gemm_columns`] reads it
//! in place (no im2col). A transposed convolution splits into its `s` output phases, each a
//! plain convolution over consecutive input rows with every `s`-th tap. Inputs or outputs in
//! the plan's channels-first layout (the sample, ε̂, and the GPU tests' reference calls) go
//! through a channels-last copy in the scratch.

use std::ops::Range;

use super::act::mish_fast;
use super::skinny_gemm::{self, Kernel, Packed, Runs, BLOCK};
use crate::plan::{Conv1d, ConvTranspose1d};

/// How the CPU stores a `[R, C, T]` activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SeqLayout {
    /// `[R, C, T]`, the plan's layout.
    ChannelsFirst,
    /// `[R, T + 2·pad, C]`: per row `pad` zero rows, the `T` time steps (channels contiguous),
    /// `pad` zero rows. The zero rows must stay zero: ops write only the `T` rows.
    ChannelsLast { pad: usize },
}

impl SeqLayout {
    /// Floats per denoiser row of a `[C, T]` activation.
    pub fn row_len(self, c: usize, t: usize) -> usize {
        match self {
            SeqLayout::ChannelsFirst => c * t,
            SeqLayout::ChannelsLast { pad } => (t + 2 * pad) * c,
        }
    }
}

/// An activation and its layout.
#[derive(Clone, Copy)]
pub struct Seq<'a> {
    pub data: &'a [f32],
    pub layout: SeqLayout,
}

/// A channels-last activation the kernel reads: `[rows, t + 2·pad, c]`.
#[derive(Clone, Copy)]
struct Last<'a> {
    data: &'a [f32],
    c: usize,
    t: usize,
    pad: usize,
}

impl Last<'_> {
    /// Offset of time `tau` (`−pad ≤ tau < t + pad`) of row `r`.
    fn at(&self, r: usize, tau: isize) -> usize {
        ((r * (self.t + 2 * self.pad)) as isize + self.pad as isize + tau) as usize * self.c
    }
}

/// `x` (`[rows, c, t]` in its layout) as a channels-last view with at least `pad` zero rows:
/// itself, or a copy in the front of `scratch` (the rest is returned).
fn channels_last<'s>(x: Seq<'s>, c: usize, t: usize, rows: usize, pad: usize, scratch: &'s mut [f32]) -> (Last<'s>, &'s mut [f32]) {
    if let SeqLayout::ChannelsLast { pad: have } = x.layout {
        if have >= pad {
            return (Last { data: &x.data[..rows * (t + 2 * have) * c], c, t, pad: have }, scratch);
        }
    }
    let (copy, rest) = scratch.split_at_mut(stage_len(rows, c, t, pad));
    copy.fill(0.0);
    for r in 0..rows {
        for tt in 0..t {
            let dst = &mut copy[(r * (t + 2 * pad) + pad + tt) * c..][..c];
            for (ci, d) in dst.iter_mut().enumerate() {
                *d = x.data[index(x.layout, c, t, r, ci, tt)];
            }
        }
    }
    (Last { data: copy, c, t, pad }, rest)
}

/// Offset of `(r, c, t)` of a `[R, channels, len]` activation in `layout`.
fn index(layout: SeqLayout, channels: usize, len: usize, r: usize, c: usize, t: usize) -> usize {
    match layout {
        SeqLayout::ChannelsFirst => (r * channels + c) * len + t,
        SeqLayout::ChannelsLast { pad } => (r * (len + 2 * pad) + pad + t) * channels + c,
    }
}

/// Scratch floats for copying `x` channels-last if it is not ([`channels_last`]).
fn stage_len(rows: usize, c: usize, t: usize, pad: usize) -> usize {
    rows * SeqLayout::ChannelsLast { pad }.row_len(c, t)
}

/// The FiLM bias of one step: `table_t[t]` plus the scene's condition terms.
#[derive(Clone, Copy)]
pub struct Film<'a> {
    /// `table_t` row of the current timestep, `[width]`.
    pub t_row: &'a [f32],
    /// `[scenes, width]`.
    pub cond: &'a [f32],
    pub width: usize,
    /// Denoiser rows per scene (K): global row `first_row + r` belongs to scene `(first_row + r) / K`.
    pub samples_per_scene: usize,
    /// Global index of the op's first row (the CPU executor runs parts of the rows).
    pub first_row: usize,
}

/// The op's inputs other than the weights.
pub struct Conv1dInputs<'a> {
    pub a: Seq<'a>,
    pub b: Option<Seq<'a>>,
    pub residual: Option<Seq<'a>>,
    pub film: Option<Film<'a>>,
}

/// Parameters: the packed weight ([`pack`]), bias and, with GroupNorm, gamma and beta; and the
/// GEMM kernel to run ([`Kernel::best`] but in tests).
pub struct Conv1dParams<'a> {
    pub packed: Packed<'a>,
    pub bias: &'a [f32],
    pub gn: Option<(&'a [f32], &'a [f32])>,
    pub kernel: Kernel,
}

/// A transposed convolution's parameters: the packed weight ([`pack_transposed`]), bias, kernel.
pub struct TransposedParams<'a> {
    pub packed: Packed<'a>,
    pub bias: &'a [f32],
    pub kernel: Kernel,
}

/// Zero rows a channels-last input of `op` needs so that no tap falls outside it.
pub fn pad_needed(op: &Conv1d) -> usize {
    let last_tap = (op.t_out.saturating_sub(1) * op.stride + op.k) as isize - 1 - op.pad as isize;
    op.pad.max((last_tap - (op.t_in as isize - 1)).max(0) as usize)
}

/// `w [cout, cin_a + cin_b, k]` → `[⌈cout/32⌉][k·cin_a + k·cin_b][32]`, the reduction ordered
/// (input, tap, channel): the order of a channels-last run.
pub fn pack(op: &Conv1d, w: &[f32]) -> Vec<f32> {
    let cin = op.cin_a + op.cin_b;
    let kk = cin * op.k;
    let mut reordered = vec![0f32; op.cout * kk];
    for co in 0..op.cout {
        for ci in 0..cin {
            let (part, c, width) = if ci < op.cin_a { (0, ci, op.cin_a) } else { (op.cin_a * op.k, ci - op.cin_a, op.cin_b) };
            for j in 0..op.k {
                reordered[co * kk + part + j * width + c] = w[(co * cin + ci) * op.k + j];
            }
        }
    }
    skinny_gemm::pack_blocked(&reordered, op.cout, kk, BLOCK)
}

/// Scratch floats for [`conv1d`] with `rows` rows.
pub fn scratch_len(op: &Conv1d, rows: usize) -> usize {
    let pad = pad_needed(op);
    stage_len(rows, op.cin_a, op.t_in, pad) + stage_len(rows, op.cin_b, op.t_in, pad) + rows * op.t_out * op.cout + 4 * op.cout
}

/// Where output channels split between two threads that share an op ([`conv1d_channels`],
/// [`conv_transpose1d_channels`]): at a multiple of the GEMM's 32-channel block and of the
/// GroupNorm group (`per_group` channels, which the epilogue needs whole), or nowhere (`cout`).
pub fn channel_split(cout: usize, per_group: usize) -> usize {
    let mid = (cout / 2).next_multiple_of(BLOCK);
    if 0 < mid && mid < cout && mid.is_multiple_of(per_group.max(1)) {
        mid
    } else {
        cout
    }
}

/// The part of `packed` ([`pack`]) that output channels `ch` read.
pub fn packed_channels<'a>(op: &Conv1d, packed: Packed<'a>, ch: Range<usize>) -> Packed<'a> {
    if ch.is_empty() {
        return packed.slice(0..0);
    }
    let row = (op.cin_a + op.cin_b) * op.k * BLOCK;
    packed.slice(ch.start / BLOCK * row..ch.end.div_ceil(BLOCK) * row)
}

/// Whether `ch` is all of `0..cout`, or one side of `split`.
fn is_part(ch: &Range<usize>, cout: usize, split: usize) -> bool {
    (ch.start == 0 && (ch.end == split || ch.end == cout)) || (ch.start == split && ch.end == cout)
}

/// Channels per GroupNorm group of `op` (1 without GroupNorm).
pub fn per_group(op: &Conv1d) -> usize {
    op.gn_mish.as_ref().map_or(1, |gn| op.cout / gn.groups)
}

/// `y = epilogue(conv(x))` for all `rows`, `y` in `y_layout`.
pub fn conv1d(op: &Conv1d, rows: usize, inp: &Conv1dInputs, p: &Conv1dParams, y: &mut [f32], y_layout: SeqLayout, scratch: &mut [f32]) {
    // SAFETY: `y` is borrowed mutably for the call.
    unsafe { conv1d_channels(op, rows, inp, p, 0..op.cout, y.as_mut_ptr(), y.len(), y_layout, scratch) }
}

/// Output channels `ch` (of every row) of [`conv1d`]: all of them, or one side of
/// [`channel_split`] (`0..split` or `split..cout`), so two threads can each run one part of an op.
///
/// # Panics
/// If `ch` is not one of those, or an operand is too short.
///
/// # Safety
/// `y` must be valid for `y_len` floats, and no other thread may access channels `ch` of any
/// row of it while this runs.
#[allow(clippy::too_many_arguments)]
pub unsafe fn conv1d_channels(
    op: &Conv1d,
    rows: usize,
    inp: &Conv1dInputs,
    p: &Conv1dParams,
    ch: Range<usize>,
    y: *mut f32,
    y_len: usize,
    y_layout: SeqLayout,
    scratch: &mut [f32],
) {
    assert!(is_part(&ch, op.cout, channel_split(op.cout, per_group(op))), "conv1d: channels {ch:?} are not a part of the split");
    if ch.is_empty() {
        return;
    }
    assert!(p.packed.len() >= skinny_gemm::blocked_len(op.cout, (op.cin_a + op.cin_b) * op.k, BLOCK), "conv1d: packed weight too small");
    let pad = pad_needed(op);
    let (a, scratch) = channels_last(inp.a, op.cin_a, op.t_in, rows, pad, scratch);
    let (b, scratch) = match inp.b {
        Some(b) => {
            let (v, s) = channels_last(b, op.cin_b, op.t_in, rows, pad, scratch);
            (Some(v), s)
        }
        None => (None, scratch),
    };
    let (t, s) = (op.t_out, op.stride);
    let first_tap = |x: &Last, j: usize| x.at(j / t, ((j % t) * s) as isize - op.pad as isize);
    let ra = Runs { x: a.data, len: op.k * op.cin_a, at: |j| first_tap(&a, j) };
    // Without a second input, a view of nothing: every column's run of it is empty, at 0.
    let b = b.unwrap_or(Last { data: &[], c: 0, t: 0, pad: 0 });
    let rb = Runs { x: b.data, len: op.k * op.cin_b, at: |j| first_tap(&b, j) };
    // Output time `tt` reads input times `tt·s − pad + q`; the taps `q` outside `0..t_in` fall on
    // zero rows (skipped; a kernel of more than `MAX_TAPS` taps is reduced whole).
    let skip = op.k <= skinny_gemm::MAX_TAPS;
    let taps = skinny_gemm::Taps {
        count: if skip { op.k } else { 1 },
        valid: |j: usize| {
            if !skip {
                return 0..1;
            }
            let first = ((j % t) * s) as isize - op.pad as isize;
            (-first).clamp(0, op.k as isize) as usize..(op.t_in as isize - first).clamp(0, op.k as isize) as usize
        },
    };
    let epi = Epilogue {
        bias: p.bias,
        gn: op.gn_mish.as_ref().zip(p.gn).map(|(gn, (gamma, beta))| (per_group(op), gn.eps, gamma, beta)),
        film: op.film.zip(inp.film),
        residual: inp.residual,
    };
    let blocks = ch.start / BLOCK..ch.end.div_ceil(BLOCK);
    // SAFETY: passed on from the caller (channels `ch` of `y` are this thread's).
    unsafe {
        with_output(rows, op.cout, t, ch, y, y_len, y_layout, scratch, &epi, |out, len, at| {
            skinny_gemm::gemm_columns(p.kernel, p.packed, op.cout, blocks, rows * t, &ra, &rb, &taps, out, len, |j| at.at(j / t, j % t));
        })
    }
}

/// Where time `tt` of row `r` of a channels-last output starts: `(r·(t + 2·pad) + pad + tt)·cout`.
#[derive(Clone, Copy)]
struct OutRows {
    t: usize,
    pad: usize,
    cout: usize,
}

impl OutRows {
    #[inline]
    fn at(self, r: usize, tt: usize) -> usize {
        (r * (self.t + 2 * self.pad) + self.pad + tt) * self.cout
    }
}

/// Runs `gemm(out, out_len, at)`, which writes the 32-channel blocks covering `ch` (exactly `ch`,
/// as [`is_part`] has it) of every row and time (`at.at(r, t)` is the offset of time `t` of row
/// `r`, channel 0) into a channels-last output, then the epilogue:
/// straight into `y` if it is channels-last, else into a copy in `scratch` that is then
/// transposed into `y`.
///
/// # Safety
/// As for [`conv1d_channels`].
#[allow(clippy::too_many_arguments)]
unsafe fn with_output(
    rows: usize,
    cout: usize,
    t: usize,
    ch: Range<usize>,
    y: *mut f32,
    y_len: usize,
    y_layout: SeqLayout,
    scratch: &mut [f32],
    epi: &Epilogue,
    gemm: impl FnOnce(*mut f32, usize, OutRows),
) {
    assert!(y_len >= rows * y_layout.row_len(cout, t), "conv1d: output too small");
    let (stage, tmp) = scratch.split_at_mut(rows * t * cout);
    match y_layout {
        SeqLayout::ChannelsLast { pad } => {
            gemm(y, y_len, OutRows { t, pad, cout });
            // SAFETY: rows of `t + 2·pad` steps of `cout` floats inside `y`; channels `ch` are ours.
            unsafe { epilogue(epi, rows, t, cout, ch, y.add(pad * cout), (t + 2 * pad) * cout, tmp) };
        }
        SeqLayout::ChannelsFirst => {
            gemm(stage.as_mut_ptr(), stage.len(), OutRows { t, pad: 0, cout });
            // SAFETY: `stage` is `[rows, t, cout]`, this thread's.
            unsafe { epilogue(epi, rows, t, cout, ch.clone(), stage.as_mut_ptr(), t * cout, tmp) };
            for r in 0..rows {
                for c in ch.clone() {
                    for tt in 0..t {
                        // SAFETY: inside `y` (asserted), channel `c` of row `r` is ours.
                        unsafe { *y.add((r * cout + c) * t + tt) = stage[(r * t + tt) * cout + c] };
                    }
                }
            }
        }
    }
}

/// What follows a convolution's GEMM.
struct Epilogue<'a> {
    bias: &'a [f32],
    /// `(channels per group, eps, gamma, beta)`: GroupNorm, then Mish.
    gn: Option<(usize, f32, &'a [f32], &'a [f32])>,
    /// The block's offset in the FiLM tables, and the step's FiLM bias.
    film: Option<(usize, Film<'a>)>,
    residual: Option<Seq<'a>>,
}

/// [`epilogue_body`], compiled for AVX-512 where the CPU has it.
///
/// # Safety
/// As for [`epilogue_body`].
#[allow(clippy::too_many_arguments)]
unsafe fn epilogue(e: &Epilogue, rows: usize, t: usize, cout: usize, ch: Range<usize>, base: *mut f32, row_stride: usize, tmp: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn fast(e: &Epilogue, rows: usize, t: usize, cout: usize, ch: Range<usize>, base: *mut f32, row_stride: usize, tmp: &mut [f32]) {
        // SAFETY: passed on.
        unsafe { epilogue_body(e, rows, t, cout, ch, base, row_stride, tmp) }
    }
    #[cfg(target_arch = "x86_64")]
    if skinny_gemm::available() {
        // SAFETY: AVX-512F is present; the rest is passed on.
        return unsafe { fast(e, rows, t, cout, ch, base, row_stride, tmp) };
    }
    // SAFETY: passed on.
    unsafe { epilogue_body(e, rows, t, cout, ch, base, row_stride, tmp) }
}

/// Channels `ch` of `rows` rows of `[t, cout]` floats (row `r`, time `tt` at
/// `base + r·row_stride + tt·cout`): bias; then GroupNorm (per channel over time, then per group;
/// the centred variance in a second pass; group sums in f64) and Mish; then FiLM bias and
/// residual. Each pass runs over the contiguous channels of one time step, so it vectorises;
/// with GroupNorm there are three (bias and sums, variance, the rest), without it one.
///
/// # Safety
/// The rows must be valid for reads and writes, and channels `ch` of them this thread's alone.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn epilogue_body(
    e: &Epilogue,
    rows: usize,
    t: usize,
    cout: usize,
    ch: Range<usize>,
    base: *mut f32,
    row_stride: usize,
    tmp: &mut [f32],
) {
    let m = ch.len();
    let (sum, rest) = tmp.split_at_mut(m);
    let (scale, rest) = rest.split_at_mut(m);
    let (mean, rest) = rest.split_at_mut(m);
    // What is added after GroupNorm + Mish (FiLM), or with the bias when there is no GroupNorm.
    let add = &mut rest[..m];
    let bias = &e.bias[ch.clone()];
    for r in 0..rows {
        // SAFETY: time `tt` of row `r`, channels `ch`: inside the rows, ours (the contract).
        let step = |tt: usize| unsafe { std::slice::from_raw_parts_mut(base.add(r * row_stride + tt * cout + ch.start), m) };
        match e.film {
            Some((off, f)) => {
                let scene = &f.cond[((f.first_row + r) / f.samples_per_scene) * f.width + off + ch.start..][..m];
                add.iter_mut().zip(&f.t_row[off + ch.start..][..m]).zip(scene).for_each(|((a, x), y)| *a = x + y);
            }
            None => add.fill(0.0),
        }
        // Time `tt`'s residual: none, a run of channels (channels-last) or scattered (channels-first).
        let residual = |tt: usize| match e.residual {
            None => Residual::None,
            Some(res @ Seq { layout: SeqLayout::ChannelsLast { .. }, .. }) => {
                Residual::Run(&res.data[index(res.layout, cout, t, r, ch.start, tt)..][..m])
            }
            Some(res) => Residual::Scattered(move |c| res.data[index(res.layout, cout, t, r, c, tt)]),
        };
        let Some((per_group, eps, gamma, beta)) = e.gn else {
            add.iter_mut().zip(bias).for_each(|(a, b)| *a += b);
            for tt in 0..t {
                let v = step(tt).iter_mut().zip(add.iter());
                match residual(tt) {
                    Residual::None => v.for_each(|(v, a)| *v += a),
                    Residual::Run(res) => v.zip(res).for_each(|((v, a), x)| *v += a + x),
                    Residual::Scattered(at) => v.zip(ch.clone()).for_each(|((v, a), c)| *v += a + at(c)),
                }
            }
            continue;
        };
        sum.fill(0.0);
        for tt in 0..t {
            for ((v, b), s) in step(tt).iter_mut().zip(bias).zip(sum.iter_mut()) {
                *v += b;
                *s += *v;
            }
        }
        let len = (per_group * t) as f64;
        for (g, c) in sum.chunks(per_group).zip(mean.chunks_mut(per_group)) {
            c.fill((sum_f64(g) / len) as f32);
        }
        sum.fill(0.0);
        for tt in 0..t {
            for ((v, c), s) in step(tt).iter().zip(mean.iter()).zip(sum.iter_mut()) {
                *s += (v - c) * (v - c);
            }
        }
        for ((g, sc), i) in sum.chunks(per_group).zip(scale.chunks_mut(per_group)).zip((ch.start..).step_by(per_group)) {
            let inv = 1.0 / (sum_f64(g) / len + eps as f64).sqrt();
            sc.iter_mut().zip(&gamma[i..]).for_each(|(sc, &gm)| *sc = (inv * gm as f64) as f32);
        }
        // `(v − mean)·(γ / σ) + β` (not `v·s + (β − mean·s)`, which cancels when |mean| ≫ σ).
        let beta = &beta[ch.clone()];
        for tt in 0..t {
            let v = step(tt).iter_mut().zip(mean.iter()).zip(scale.iter()).zip(beta).zip(add.iter());
            let norm = |v: f32, c: f32, sc: f32, bt: f32| mish_fast((v - c) * sc + bt);
            match residual(tt) {
                Residual::None => v.for_each(|((((v, &c), &sc), &bt), a)| *v = norm(*v, c, sc, bt) + a),
                Residual::Run(res) => v.zip(res).for_each(|(((((v, &c), &sc), &bt), a), x)| *v = norm(*v, c, sc, bt) + a + x),
                Residual::Scattered(at) => {
                    v.zip(ch.clone()).for_each(|(((((v, &c), &sc), &bt), a), i)| *v = norm(*v, c, sc, bt) + a + at(i))
                }
            }
        }
    }
}

/// `Σ v` in f64: eight lanes (so that it vectorises), then across them.
#[inline(always)]
fn sum_f64(v: &[f32]) -> f64 {
    let mut lanes = [0f64; 8];
    let mut chunks = v.chunks_exact(8);
    for c in &mut chunks {
        lanes.iter_mut().zip(c).for_each(|(l, &x)| *l += x as f64);
    }
    lanes.iter().sum::<f64>() + chunks.remainder().iter().map(|&x| x as f64).sum::<f64>()
}

/// One time step's residual in [`epilogue_body`].
enum Residual<'a, F> {
    None,
    Run(&'a [f32]),
    Scattered(F),
}

/// One output phase `φ < s` of a transposed convolution: outputs `o = s·q + φ`, each the sum
/// over `taps` consecutive inputs `i = q + shift ..` with kernel taps `j_max, j_max − s, …`.
#[derive(Clone, Copy, Debug)]
struct Phase {
    phase: usize,
    outputs: usize,
    taps: usize,
    j_max: usize,
    shift: isize,
}

fn phases(op: &ConvTranspose1d) -> impl Iterator<Item = Phase> + '_ {
    let s = op.stride;
    (0..s.min(op.t_out)).map(move |phase| {
        // Output o = i·s − pad + j: for o = s·q + φ, j ≡ φ + pad (mod s) and i = q + (φ + pad − j)/s.
        let j0 = (phase + op.pad) % s;
        let taps = if j0 < op.k { (op.k - 1 - j0) / s + 1 } else { 0 };
        let j_max = j0 + taps.saturating_sub(1) * s;
        let shift = (phase as isize + op.pad as isize - j_max as isize) / s as isize;
        Phase { phase, outputs: (op.t_out - phase).div_ceil(s), taps, j_max, shift }
    })
}

/// Zero rows a channels-last input of `op` needs ([`pad_needed`] for the transposed convolution).
pub fn pad_needed_transposed(op: &ConvTranspose1d) -> usize {
    phases(op)
        .filter(|ph| ph.taps > 0 && ph.outputs > 0)
        .map(|ph| {
            let first = ph.shift;
            let last = (ph.outputs - 1) as isize + ph.shift + ph.taps as isize - 1;
            (-first).max(last - (op.t_in as isize - 1)).max(0) as usize
        })
        .max()
        .unwrap_or(0)
}

/// `w [cin, cout, k]` → per phase `[⌈cout/32⌉][taps·cin][32]`, the reduction ordered (tap by
/// rising input position, channel); phases one after the other.
pub fn pack_transposed(op: &ConvTranspose1d, w: &[f32]) -> Vec<f32> {
    let mut packed = Vec::new();
    for ph in phases(op) {
        let kk = ph.taps * op.cin;
        let mut reordered = vec![0f32; op.cout * kk];
        for co in 0..op.cout {
            for q in 0..ph.taps {
                for ci in 0..op.cin {
                    reordered[co * kk + q * op.cin + ci] = w[(ci * op.cout + co) * op.k + ph.j_max - q * op.stride];
                }
            }
        }
        packed.extend(skinny_gemm::pack_blocked(&reordered, op.cout, kk, BLOCK));
    }
    packed
}

/// Scratch floats for [`conv_transpose1d`] with `rows` rows.
pub fn scratch_len_transposed(op: &ConvTranspose1d, rows: usize) -> usize {
    stage_len(rows, op.cin, op.t_in, pad_needed_transposed(op)) + rows * op.t_out * op.cout + 4 * op.cout
}

/// `y = conv_transpose(x, w) + b` for all `rows`, `y` in `y_layout`.
pub fn conv_transpose1d(
    op: &ConvTranspose1d,
    rows: usize,
    x: Seq,
    p: &TransposedParams,
    y: &mut [f32],
    y_layout: SeqLayout,
    scratch: &mut [f32],
) {
    // SAFETY: `y` is borrowed mutably for the call.
    unsafe { conv_transpose1d_channels(op, rows, x, p, 0..op.cout, y.as_mut_ptr(), y.len(), y_layout, scratch) }
}

/// Output channels `ch` of [`conv_transpose1d`]: all, or one side of `channel_split(cout, 1)`.
///
/// # Panics
/// If `ch` is not one of those, or an operand is too short.
///
/// # Safety
/// As for [`conv1d_channels`].
#[allow(clippy::too_many_arguments)]
pub unsafe fn conv_transpose1d_channels(
    op: &ConvTranspose1d,
    rows: usize,
    x: Seq,
    p: &TransposedParams,
    ch: Range<usize>,
    y: *mut f32,
    y_len: usize,
    y_layout: SeqLayout,
    scratch: &mut [f32],
) {
    assert!(is_part(&ch, op.cout, channel_split(op.cout, 1)), "conv_transpose1d: channels {ch:?} are not a part of the split");
    if ch.is_empty() {
        return;
    }
    let (x, scratch) = channels_last(x, op.cin, op.t_in, rows, pad_needed_transposed(op), scratch);
    let epi = Epilogue { bias: p.bias, gn: None, film: None, residual: None };
    let blocks = ch.start / BLOCK..ch.end.div_ceil(BLOCK);
    // SAFETY: passed on from the caller.
    unsafe {
        with_output(rows, op.cout, op.t_out, ch, y, y_len, y_layout, scratch, &epi, |out, len, at| {
            let mut w0 = 0;
            for ph in phases(op) {
                let kk = ph.taps * op.cin;
                let phase_len = skinny_gemm::blocked_len(op.cout, kk, BLOCK);
                let w = p.packed.slice(w0..w0 + phase_len);
                w0 += phase_len;
                let q = ph.outputs;
                let runs = Runs { x: x.data, len: kk, at: |j| if kk == 0 { 0 } else { x.at(j / q, (j % q) as isize + ph.shift) } };
                let output = |j: usize| at.at(j / q, (j % q) * op.stride + ph.phase);
                let (no_b, all) = (skinny_gemm::no_runs(), skinny_gemm::all_taps());
                skinny_gemm::gemm_columns(p.kernel, w, op.cout, blocks.clone(), rows * q, &runs, &no_b, &all, out, len, output);
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::GroupNormMish;

    /// Direct convolution + epilogue in f64 over `[R, C, T]`, the definition the fast path must match.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        op: &Conv1d,
        rows: usize,
        a: &[f32],
        b: &[f32],
        w: &[f32],
        p: &Conv1dParams,
        film: Option<&Film>,
        res: Option<&[f32]>,
    ) -> Vec<f64> {
        let cin = op.cin_a + op.cin_b;
        let t = op.t_out;
        let mut y = vec![0f64; rows * op.cout * t];
        for r in 0..rows {
            for co in 0..op.cout {
                for to in 0..t {
                    let mut acc = p.bias[co] as f64;
                    for ci in 0..cin {
                        for j in 0..op.k {
                            let ti = (to * op.stride + j) as isize - op.pad as isize;
                            if ti >= 0 && (ti as usize) < op.t_in {
                                let x = if ci < op.cin_a {
                                    a[(r * op.cin_a + ci) * op.t_in + ti as usize]
                                } else {
                                    b[(r * op.cin_b + ci - op.cin_a) * op.t_in + ti as usize]
                                };
                                acc += w[(co * cin + ci) * op.k + j] as f64 * x as f64;
                            }
                        }
                    }
                    y[(r * op.cout + co) * t + to] = acc;
                }
            }
            let block = &mut y[r * op.cout * t..(r + 1) * op.cout * t];
            if let (Some(gn), Some((gamma, beta))) = (&op.gn_mish, p.gn) {
                let per = op.cout / gn.groups * t;
                for (g, vals) in block.chunks_mut(per).enumerate() {
                    let mean = vals.iter().sum::<f64>() / per as f64;
                    let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / per as f64;
                    for (i, v) in vals.iter_mut().enumerate() {
                        let c = g * (op.cout / gn.groups) + i / t;
                        let z = (*v - mean) / (var + gn.eps as f64).sqrt() * gamma[c] as f64 + beta[c] as f64;
                        *v = z * (z.exp().ln_1p()).tanh();
                    }
                }
            }
            for co in 0..op.cout {
                for to in 0..t {
                    let i = (r * op.cout + co) * t + to;
                    if let (Some(off), Some(f)) = (op.film, film) {
                        y[i] += (f.t_row[off + co] + f.cond[((f.first_row + r) / f.samples_per_scene) * f.width + off + co]) as f64;
                    }
                    if let Some(res) = res {
                        y[i] += res[i] as f64;
                    }
                }
            }
        }
        y
    }

    fn values(n: usize, salt: usize) -> Vec<f32> {
        (0..n).map(|i| (((i * 7919 + salt * 104_729) % 2003) as f32 / 1001.0 - 1.0) * 0.5).collect()
    }

    /// `[R, C, T]` → `layout`, zero rows zero.
    fn to_layout(x: &[f32], rows: usize, c: usize, t: usize, layout: SeqLayout) -> Vec<f32> {
        let mut y = vec![0f32; rows * layout.row_len(c, t)];
        for r in 0..rows {
            for ci in 0..c {
                for tt in 0..t {
                    y[index(layout, c, t, r, ci, tt)] = x[(r * c + ci) * t + tt];
                }
            }
        }
        y
    }

    /// Every layout combination the executor and the GPU tests use: channels-first in and out,
    /// channels-last with just enough and with more zero rows, and mixed.
    fn layouts(pad: usize) -> [(SeqLayout, SeqLayout); 4] {
        let last = |p| SeqLayout::ChannelsLast { pad: p };
        [
            (SeqLayout::ChannelsFirst, SeqLayout::ChannelsFirst),
            (last(pad), last(pad)),
            (last(pad + 2), last(0)),
            (SeqLayout::ChannelsFirst, last(1)),
        ]
    }

    #[test]
    fn conv1d_matches_the_direct_definition_in_every_layout_and_split() {
        // (cin_a, cin_b, cout, t_in, k, stride, pad, groups, groupnorm+film+residual)
        let cases = [
            (6, 0, 40, 8, 3, 1, 1, 8, true),
            (5, 3, 16, 8, 5, 1, 2, 8, true),
            (7, 0, 33, 9, 3, 2, 1, 1, false),
            (4, 0, 8, 3, 1, 1, 0, 1, false),
            (5, 0, 16, 2, 3, 1, 1, 8, true),
            (3, 2, 8, 4, 1, 1, 0, 1, false),
            (3, 2, 11, 5, 4, 1, 2, 1, false),
            (13, 0, 600, 3, 3, 1, 1, 2, true),
            // Wide enough to split between two threads (at 32, 64 and 128 channels).
            (6, 2, 64, 8, 3, 1, 1, 8, true),
            (6, 2, 128, 4, 3, 1, 1, 8, true),
            (3, 0, 256, 2, 3, 1, 1, 8, true),
            // Groups of 24 channels, split at 96.
            (6, 2, 192, 4, 3, 1, 1, 8, true),
            // More taps than the GEMM cuts the reduction at (reduced whole).
            (2, 1, 8, 3, 129, 1, 64, 1, false),
        ];
        for &(cin_a, cin_b, cout, t_in, k, stride, pad, groups, full) in &cases {
            let t_out = (t_in + 2 * pad - k) / stride + 1;
            let op = Conv1d {
                input: 0,
                input_b: (cin_b > 0).then_some(1),
                cin_a,
                cin_b,
                output: 2,
                weight: 0,
                bias: 1,
                cout,
                t_in,
                t_out,
                k,
                stride,
                pad,
                gn_mish: full.then_some(GroupNormMish { gamma: 2, beta: 3, groups, eps: 1e-5 }),
                film: full.then_some(3),
                residual: full.then_some(3),
            };
            for rows in [1, 5] {
                let (a, b) = (values(rows * cin_a * t_in, 1), values(rows * cin_b * t_in, 2));
                let (w, bias) = (values(cout * (cin_a + cin_b) * k, 3), values(cout, 4));
                let (gamma, beta) = (values(cout, 5).iter().map(|g| 1.0 + g).collect::<Vec<_>>(), values(cout, 6));
                let (t_row, cond, res) = (values(cout + 3, 7), values(2 * (cout + 3), 8), values(rows * cout * t_out, 9));
                let film = Film { t_row: &t_row, cond: &cond, width: cout + 3, samples_per_scene: 3, first_row: 1 };
                let packed = pack(&op, &w);
                let gn = full.then_some((gamma.as_slice(), beta.as_slice()));
                let p = Conv1dParams { packed: Packed::F32(&packed), bias: &bias, gn, kernel: Kernel::Portable };
                let want = reference(&op, rows, &a, &b, &w, &p, full.then_some(&film), full.then_some(res.as_slice()));
                for ((li, lo), kernel) in layouts(pad_needed(&op)).into_iter().flat_map(|l| kernels().map(move |k| (l, k))) {
                    let p = Conv1dParams { kernel, ..p };
                    let (ax, bx, rx) = (
                        to_layout(&a, rows, cin_a, t_in, li),
                        to_layout(&b, rows, cin_b, t_in, li),
                        to_layout(&res, rows, cout, t_out, lo),
                    );
                    let inp = Conv1dInputs {
                        a: Seq { data: &ax, layout: li },
                        b: (cin_b > 0).then_some(Seq { data: &bx, layout: li }),
                        residual: full.then_some(Seq { data: &rx, layout: lo }),
                        film: full.then_some(film),
                    };
                    let mut y = vec![0f32; rows * lo.row_len(cout, t_out)];
                    let mut scratch = vec![0f32; scratch_len(&op, rows)];
                    conv1d(&op, rows, &inp, &p, &mut y, lo, &mut scratch);
                    let case = format!("{cin_a}+{cin_b}->{cout} k{k} s{stride} rows {rows} {li:?}->{lo:?} {kernel:?}");
                    for r in 0..rows {
                        for c in 0..cout {
                            for tt in 0..t_out {
                                let (got, w) = (y[index(lo, cout, t_out, r, c, tt)] as f64, want[(r * cout + c) * t_out + tt]);
                                assert!((got - w).abs() <= 1e-5 * w.abs().max(1.0), "{case} ({r},{c},{tt}): {got} vs {w}");
                            }
                        }
                    }
                    let fresh = to_layout(&vec![0f32; rows * cout * t_out], rows, cout, t_out, lo);
                    let pads_zero = y.iter().zip(&fresh).enumerate().all(|(i, (v, z))| interior(i, cout, t_out, lo) || v == z);
                    assert!(pads_zero, "{case}: a zero row was written");
                    // The two parts of a split op, run one after the other, give the same floats.
                    let mid = channel_split(cout, per_group(&op));
                    assert!(mid < cout || ![64, 128, 192, 256].contains(&cout), "case ->{cout}: not split");
                    let mut halves = vec![0f32; y.len()];
                    for ch in [0..mid, mid..cout] {
                        // SAFETY: `halves` holds every row, and nothing else touches it.
                        unsafe { conv1d_channels(&op, rows, &inp, &p, ch, halves.as_mut_ptr(), halves.len(), lo, &mut scratch) };
                    }
                    assert_eq!(halves, y, "{case}: split at {mid}");
                }
            }
        }
    }

    #[test]
    #[should_panic(expected = "not a part of the split")]
    fn a_channel_range_off_the_split_is_refused() {
        // 64 channels split at 32: 0..40 would have the GEMM write all of block 1.
        let op = Conv1d {
            input: 0,
            input_b: None,
            cin_a: 3,
            cin_b: 0,
            output: 1,
            weight: 0,
            bias: 1,
            cout: 64,
            t_in: 4,
            t_out: 4,
            k: 3,
            stride: 1,
            pad: 1,
            gn_mish: None,
            film: None,
            residual: None,
        };
        let (x, w, bias) = (values(3 * 4, 1), values(64 * 3 * 3, 2), values(64, 3));
        let packed = pack(&op, &w);
        let p = Conv1dParams { packed: Packed::F32(&packed), bias: &bias, gn: None, kernel: Kernel::Portable };
        let inp = Conv1dInputs { a: Seq { data: &x, layout: SeqLayout::ChannelsFirst }, b: None, residual: None, film: None };
        let (mut y, mut scratch) = (vec![0f32; 64 * 4], vec![0f32; scratch_len(&op, 1)]);
        // SAFETY: `y` holds the row, and nothing else touches it.
        unsafe { conv1d_channels(&op, 1, &inp, &p, 0..40, y.as_mut_ptr(), y.len(), SeqLayout::ChannelsFirst, &mut scratch) };
    }

    /// The GEMM kernels this CPU runs.
    fn kernels() -> impl Iterator<Item = Kernel> {
        let avx512 = crate::ops::avx512_testable("the 1-D convolutions' AVX-512 kernel is");
        [Kernel::Portable, Kernel::Avx512].into_iter().filter(move |&k| k == Kernel::Portable || avx512)
    }

    /// Whether float `i` of a `layout` buffer is one of the activation's (not a zero row).
    fn interior(i: usize, c: usize, t: usize, layout: SeqLayout) -> bool {
        match layout {
            SeqLayout::ChannelsFirst => true,
            SeqLayout::ChannelsLast { pad } => (pad..pad + t).contains(&(i / c % (t + 2 * pad))),
        }
    }

    #[test]
    fn conv_transpose1d_matches_the_scatter_definition_in_every_layout() {
        for &(cin, cout, t_in, k, s, pad) in
            &[(5, 3, 4, 4, 2, 1), (128, 128, 2, 4, 2, 1), (64, 64, 4, 4, 2, 1), (7, 9, 5, 3, 2, 1), (3, 4, 3, 5, 3, 2), (4, 40, 3, 1, 2, 0)]
        {
            let t_out = (t_in - 1) * s + k - 2 * pad;
            let op = ConvTranspose1d { input: 0, output: 1, weight: 0, bias: 1, cin, cout, t_in, t_out, k, stride: s, pad };
            let rows = 3;
            let (x, w, b) = (values(rows * cin * t_in, 1), values(cin * cout * k, 2), values(cout, 3));
            let mut want: Vec<f64> = (0..rows * cout * t_out).map(|i| b[i / t_out % cout] as f64).collect();
            for r in 0..rows {
                for ci in 0..cin {
                    for ti in 0..t_in {
                        for co in 0..cout {
                            for j in 0..k {
                                let to = (ti * s + j) as isize - pad as isize;
                                if (0..t_out as isize).contains(&to) {
                                    want[(r * cout + co) * t_out + to as usize] +=
                                        w[(ci * cout + co) * k + j] as f64 * x[(r * cin + ci) * t_in + ti] as f64;
                                }
                            }
                        }
                    }
                }
            }
            let packed = pack_transposed(&op, &w);
            for ((li, lo), kernel) in layouts(pad_needed_transposed(&op)).into_iter().flat_map(|l| kernels().map(move |k| (l, k))) {
                let p = TransposedParams { packed: Packed::F32(&packed), bias: &b, kernel };
                let case = format!("{cin}->{cout} k{k} s{s} {li:?}->{lo:?} {kernel:?}");
                let xl = to_layout(&x, rows, cin, t_in, li);
                let mut y = vec![0f32; rows * lo.row_len(cout, t_out)];
                let mut scratch = vec![0f32; scratch_len_transposed(&op, rows)];
                conv_transpose1d(&op, rows, Seq { data: &xl, layout: li }, &p, &mut y, lo, &mut scratch);
                let mid = channel_split(cout, 1);
                let mut halves = vec![0f32; y.len()];
                for ch in [0..mid, mid..cout] {
                    let (x, out) = (Seq { data: &xl, layout: li }, halves.as_mut_ptr());
                    // SAFETY: `halves` holds every row, and nothing else touches it.
                    unsafe { conv_transpose1d_channels(&op, rows, x, &p, ch, out, halves.len(), lo, &mut scratch) };
                }
                assert_eq!(halves, y, "{case}: split at {mid}");
                for r in 0..rows {
                    for c in 0..cout {
                        for tt in 0..t_out {
                            let (got, w) = (y[index(lo, cout, t_out, r, c, tt)] as f64, want[(r * cout + c) * t_out + tt]);
                            assert!((got - w).abs() <= 1e-5 * w.abs().max(1.0), "{case} ({r},{c},{tt}): {got} vs {w}");
                        }
                    }
                }
                assert!(y.iter().enumerate().all(|(i, &v)| interior(i, cout, t_out, lo) || v == 0.0), "{case}: a zero row was written");
            }
        }
    }
}
