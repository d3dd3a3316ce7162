//! GEMM for the denoiser's skinny shapes, reading its columns in place:
//! `y[out(j) + i] = Σₚ W[i, p] · x_j[p]` for output channels `i`, columns `j < n` (`n = K·T`,
//! 2–40 at K = 5) and a reduction `p` over one or two contiguous input runs per column.
//!
//! A 1-D convolution over a channels-last sequence (`[T, C]` per row, zero rows padding both
//! ends) reads, for output time `t`, the input rows `t·s − pad ..` of every tap: `k·C`
//! consecutive floats. So every column of the convolution's GEMM is a run of its input as it
//! lies, and no im2col is needed ([`super::conv1d`]); the U-Net's concatenated skip input is a
//! second run (`b`), reduced after the first.
//!
//! The weights are the big operand (up to 1 MB per op, ≈ 9 MB per denoiser step) and the
//! columns few, so the weights are packed once at load in blocks of 32 output channels
//! (`[m/32][k][32]`, zero-padded), one contiguous stream per block. The AVX-512 kernel keeps 32
//! channels (2 registers) × up to 12 columns in accumulators over the whole reduction,
//! broadcasting one input float per column and reduction step, and re-reads a block
//! (≤ 200 KB, L2-resident) once per further pass of columns; a call on at most 6 columns takes
//! two blocks at once (64 channels, 4 registers per column: each broadcast feeds four FMAs and
//! two weight streams run side by side). Without AVX-512 a portable loop over the same layout
//! runs.
//!
//! A convolution's column whose taps fall partly on zero padding skips them ([`Taps`]), so at
//! the U-Net's T = 2 a k = 3 convolution does two thirds of its products. Columns that read the
//! same taps form a class (at T = 2: the first and the second time step of every row). When
//! there are two to eight classes and each has at least [`MIN_CLASS_COLS`] columns, each pass
//! holds one class and reduces its taps in one call per block (or pair of blocks); else a pass
//! holds columns in order, its reduction is cut at the tap boundaries and each part runs on
//! just the columns that read it, so each weight is read once per pass, but on fewer columns
//! per call. Either way a column's sum is one chain in the same order (its taps of `a`, then of
//! `b`), so the team, the row split and one core agree to the bit.
//!
//! The packed weights are f32, or, as an option ([`Precision::F16`]), IEEE half floats that the
//! kernel widens to f32 as it loads them: the products and sums stay f32, only the weights are
//! rounded (relative error ≤ 2⁻¹¹), and a step streams half the bytes.

use std::ops::Range;

pub use half::f16;

/// Whether this CPU runs the AVX-512 kernels (this GEMM's, and the encoder's direct convolution).
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Output channels per packed block.
pub const BLOCK: usize = 32;
/// Most columns one kernel call keeps in registers.
const MAX_COLS: usize = 12;

/// Floats of `[⌈m/block⌉][k][block]`.
pub fn blocked_len(m: usize, k: usize, block: usize) -> usize {
    m.div_ceil(block) * block * k
}

/// `W [m, k]` row-major → `[⌈m/block⌉][k][block]`, rows zero-padded to whole blocks: the layout
/// of the AVX-512 kernels that load or broadcast `block` output channels per reduction step
/// (this GEMM, and the encoder's direct convolution).
pub fn pack_blocked(w: &[f32], m: usize, k: usize, block: usize) -> Vec<f32> {
    let mut t = vec![0f32; blocked_len(m, k, block)];
    for i in 0..m {
        let (blk, lane) = (i / block, i % block);
        for p in 0..k {
            t[(blk * k + p) * block + lane] = w[i * k + p];
        }
    }
    t
}

/// How the packed weights are stored.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// As the weights file has them.
    #[default]
    F32,
    /// Rounded to IEEE half floats (nearest, ties to even), widened to f32 as the kernel loads them.
    F16,
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Precision::F32),
            "f16" => Ok(Precision::F16),
            other => Err(format!("expected f32 or f16, got `{other}`")),
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
        })
    }
}

/// Packed weights in their precision, owned.
#[derive(Clone, Debug)]
pub enum PackedBuf {
    F32(Vec<f32>),
    F16(Vec<f16>),
}

impl PackedBuf {
    /// `w` (packed, f32) stored in `precision`.
    pub fn new(w: Vec<f32>, precision: Precision) -> Self {
        match precision {
            Precision::F32 => PackedBuf::F32(w),
            Precision::F16 => PackedBuf::F16(w.iter().map(|&v| f16::from_f32(v)).collect()),
        }
    }

    pub fn as_packed(&self) -> Packed<'_> {
        match self {
            PackedBuf::F32(w) => Packed::F32(w),
            PackedBuf::F16(w) => Packed::F16(w),
        }
    }
}

/// Packed weights in their precision, borrowed; lengths and offsets count weights, not bytes.
#[derive(Clone, Copy, Debug)]
pub enum Packed<'a> {
    F32(&'a [f32]),
    F16(&'a [f16]),
}

impl<'a> Packed<'a> {
    pub fn len(&self) -> usize {
        match self {
            Packed::F32(w) => w.len(),
            Packed::F16(w) => w.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Weights `range` of these.
    pub fn slice(&self, range: Range<usize>) -> Packed<'a> {
        match *self {
            Packed::F32(w) => Packed::F32(&w[range]),
            Packed::F16(w) => Packed::F16(&w[range]),
        }
    }

    /// The bytes they occupy (for prefetching).
    pub fn bytes(&self) -> &'a [u8] {
        match *self {
            Packed::F32(w) => bytemuck::cast_slice(w),
            Packed::F16(w) => bytemuck::cast_slice(w),
        }
    }
}

/// A weight type the kernels read: f32 or f16.
trait Weight: Copy {
    const F16: bool;
    fn to_f32(self) -> f32;
}

impl Weight for f32 {
    const F16: bool = false;
    fn to_f32(self) -> f32 {
        self
    }
}

impl Weight for f16 {
    const F16: bool = true;
    fn to_f32(self) -> f32 {
        f16::to_f32(self)
    }
}

/// One input of [`gemm_columns`]: column `j` reads `x[at(j)..at(j) + len]`.
pub struct Runs<'a, F> {
    pub x: &'a [f32],
    pub len: usize,
    pub at: F,
}

impl<F: Fn(usize) -> usize> Runs<'_, F> {
    fn start(&self, j: usize) -> usize {
        (self.at)(j)
    }
}

/// No second input.
pub fn no_runs() -> Runs<'static, fn(usize) -> usize> {
    Runs { x: &[], len: 0, at: |_| 0 }
}

/// Which parts of the columns' runs can be non-zero: each run (of `a` and of `b`) is `count`
/// equal parts, a convolution's taps, and column `j` reads only parts `valid(j)` (an interval):
/// the others fall on zero padding, so skipping them changes nothing but the work (at the
/// U-Net's T = 2, a third of a k = 3 convolution's products).
pub struct Taps<F> {
    pub count: usize,
    pub valid: F,
}

/// Most parts [`Taps`] may cut the runs into (the cuts of a call are a 128-bit set).
pub const MAX_TAPS: usize = 127;

/// Every part of every run read.
pub fn all_taps() -> Taps<fn(usize) -> Range<usize>> {
    Taps { count: 1, valid: |_| 0..1 }
}

/// Which implementation of the kernel runs (both read the same packed layout).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// AVX-512F registers; only where [`available`].
    Avx512,
    /// Plain loops, anywhere.
    Portable,
}

impl Kernel {
    /// The fastest this CPU runs.
    pub fn best() -> Self {
        if available() {
            Kernel::Avx512
        } else {
            Kernel::Portable
        }
    }
}

/// For the output-channel blocks `blocks` of the packed `w` (`[⌈m/32⌉][a.len + b.len][32]`) and
/// every column `j < n`: `y[out(j) + i] = Σₚ w[i, p] · run_j[p]` for the block's channels
/// `i < m`, where `run_j` is column j's run of `a` followed by its run of `b`, and the sum skips
/// the parts of the runs `taps` has as zeros.
///
/// # Panics
/// If `w` is too short, a column's run lies outside its input or its outputs outside `y`, the
/// runs do not split into `taps.count` parts or a column's valid parts are not among them, or
/// `kernel` is [`Kernel::Avx512`] on a CPU without it.
///
/// # Safety
/// `y` must be valid for reads and writes of `y_len` floats, and no other thread may access the
/// written floats (`out(j) + i` for the blocks' channels) while this runs. `a.at`, `b.at`,
/// `taps.valid` and `out` must give the same answer every time they are asked (they are checked
/// once, then asked again).
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm_columns<FA: Fn(usize) -> usize, FB: Fn(usize) -> usize, FT: Fn(usize) -> Range<usize>, FY: Fn(usize) -> usize>(
    kernel: Kernel,
    w: Packed,
    m: usize,
    blocks: Range<usize>,
    n: usize,
    a: &Runs<FA>,
    b: &Runs<FB>,
    taps: &Taps<FT>,
    y: *mut f32,
    y_len: usize,
    out: FY,
) {
    // SAFETY: passed on.
    unsafe {
        match w {
            Packed::F32(w) => gemm_typed(kernel, w, m, blocks, n, a, b, taps, y, y_len, out),
            Packed::F16(w) => gemm_typed(kernel, w, m, blocks, n, a, b, taps, y, y_len, out),
        }
    }
}

/// [`gemm_columns`] for one weight type.
///
/// # Safety
/// As for [`gemm_columns`].
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_typed<E: Weight, FA: Fn(usize) -> usize, FB: Fn(usize) -> usize, FT: Fn(usize) -> Range<usize>, FY: Fn(usize) -> usize>(
    kernel: Kernel,
    w: &[E],
    m: usize,
    blocks: Range<usize>,
    n: usize,
    a: &Runs<FA>,
    b: &Runs<FB>,
    taps: &Taps<FT>,
    y: *mut f32,
    y_len: usize,
    out: FY,
) {
    assert!(kernel == Kernel::Portable || available(), "skinny gemm: AVX-512F is not available");
    let kk = a.len + b.len;
    assert!(blocks.end <= m.div_ceil(BLOCK) && w.len() >= blocks.end * kk * BLOCK, "skinny gemm: packed weights too small");
    let ch_end = m.min(blocks.end * BLOCK);
    let within = |start: usize, len: usize, end: usize| start.checked_add(len).is_some_and(|e| e <= end);
    assert!(taps.count <= MAX_TAPS, "skinny gemm: {} parts per run (at most {MAX_TAPS})", taps.count);
    // Where the columns' valid intervals start and end (a pass whose columns read different
    // parts is cut there), and the columns' classes: the parts they read.
    let mut cuts = 0u128;
    let mut classes = Classes::default();
    for j in 0..n {
        assert!(
            within(a.start(j), a.len, a.x.len()) && within(b.start(j), b.len, b.x.len()),
            "skinny gemm: column {j} reads past its input"
        );
        assert!(within(out(j), ch_end, y_len), "skinny gemm: column {j} writes past the output");
        let v = (taps.valid)(j);
        assert!(v.start <= v.end && v.end <= taps.count, "skinny gemm: column {j}'s valid parts {v:?} are not among {}", taps.count);
        cuts |= (1 << v.start) | (1 << v.end);
        classes.add(v);
    }
    let segments = || {
        let mut rest = cuts & cuts.wrapping_sub(1);
        let mut q0 = cuts.trailing_zeros() as usize;
        std::iter::from_fn(move || {
            (rest != 0).then(|| {
                let q1 = rest.trailing_zeros() as usize;
                rest &= rest - 1;
                (std::mem::replace(&mut q0, q1), q1)
            })
        })
    };
    assert!(
        taps.count > 0 && a.len.is_multiple_of(taps.count) && b.len.is_multiple_of(taps.count),
        "skinny gemm: runs of {} and {} do not split into {} parts",
        a.len,
        b.len,
        taps.count
    );
    let (pa, pb) = (a.len / taps.count, b.len / taps.count);
    let by_class = classes.len > 1 && !classes.overflow && classes.counts[..classes.len].iter().all(|&c| c >= MIN_CLASS_COLS);
    let mut passes = Passes::new(n, a, b, taps, &out, by_class.then_some(&classes));
    // What a pass needs of its columns is the same for every block: looked up once per call
    // (the callers' offset functions divide by T) for the first `CACHED_PASSES` passes.
    let mut cached: [Pass; CACHED_PASSES] = [const { Pass::EMPTY }; CACHED_PASSES];
    let mut n_cached = 0;
    while n_cached < CACHED_PASSES {
        let Some(p) = passes.next() else { break };
        cached[n_cached] = p;
        n_cached += 1;
    }
    let mut blk = blocks.start;
    while blk < blocks.end {
        // Blocks go in twos: a call on few columns (at most `MAX_COLS_PAIR`) runs on both at
        // once, so that each broadcast input feeds four FMAs; a call on more runs on one block,
        // then on the other.
        let nb = if blk + 1 < blocks.end { 2 } else { 1 };
        let wb = &w[blk * kk * BLOCK..][..nb * kk * BLOCK];
        let lanes = (m - blk * BLOCK).min(nb * BLOCK);
        let call = |tile: &mut Tile<E>, cols: usize| {
            let calls = if kernel == Kernel::Avx512 && nb == 2 && cols <= MAX_COLS_PAIR {
                tile.second = Some(kk * BLOCK);
                1
            } else {
                tile.lanes = lanes.min(BLOCK);
                nb
            };
            for i in 0..calls {
                if i == 1 {
                    // The second block: its weights, `kk · 32` on, and its 32 channels.
                    tile.wa = tile.wa.wrapping_add(kk * BLOCK);
                    tile.wb = tile.wb.wrapping_add(kk * BLOCK);
                    tile.y = tile.y.map(|y| y.wrapping_add(BLOCK));
                    tile.lanes = lanes - BLOCK;
                }
                // SAFETY: the first `cols` pointers of each array are columns of the pass at
                // the parts the tile reduces: inside their runs and outputs, bounds-checked
                // above; the tile's weights are those parts of one of the `nb` blocks in `wb`
                // (or of both).
                unsafe {
                    match kernel {
                        #[cfg(target_arch = "x86_64")]
                        Kernel::Avx512 => avx512::tile(tile, cols),
                        _ => tile_portable(tile, cols),
                    }
                }
            }
        };
        let mut uncached = passes.clone();
        for i in 0.. {
            let owned;
            let p = match cached[..n_cached].get(i) {
                Some(p) => p,
                None => match uncached.next() {
                    Some(p) => {
                        owned = p;
                        &owned
                    }
                    None => break,
                },
            };
            let (cols, valid) = (p.cols, &p.valid);
            let ys: [*mut f32; MAX_COLS] = std::array::from_fn(|c| y.wrapping_add(p.out[c] + blk * BLOCK));
            let tile_at = |wa: *const E, ka: usize, wb: *const E, kb: usize, accumulate: bool| Tile {
                wa,
                wb,
                ka,
                kb,
                xa: [std::ptr::null(); MAX_COLS],
                xb: [std::ptr::null(); MAX_COLS],
                y: ys,
                lanes,
                accumulate,
                second: None,
            };
            if valid[1..cols].iter().all(|v| *v == valid[0]) {
                // Every column reads the same parts `q0..q1`: one call reduces them, of `a`,
                // then of `b`.
                let (q0, q1) = (valid[0].start, valid[0].end);
                let mut t = tile_at(
                    wb[q0 * pa * BLOCK..].as_ptr(),
                    (q1 - q0) * pa,
                    wb[(a.len + q0 * pb) * BLOCK..].as_ptr(),
                    (q1 - q0) * pb,
                    false,
                );
                (t.xa, t.xb) = (p.xa.map(|x| x.wrapping_add(q0 * pa)), p.xb.map(|x| x.wrapping_add(q0 * pb)));
                call(&mut t, cols);
                continue;
            }
            // Columns that read different parts: the outputs are zeroed, and each segment of
            // `a`, then of `b`, runs on the columns that read it, the sums going on from the
            // outputs, so that a column's sum comes in the same order as in a pass of its class.
            for &yc in &ys[..cols] {
                // SAFETY: the column's `lanes` outputs of these blocks, bounds-checked above.
                unsafe { std::ptr::write_bytes(yc, 0, lanes) };
            }
            for (part, first, x) in [(pa, 0, &p.xa), (pb, a.len, &p.xb)] {
                if part == 0 {
                    continue;
                }
                for (q0, q1) in segments() {
                    // The run (of `a` or of `b`) as the tile's first, with no second.
                    let mut t = tile_at(wb[(first + q0 * part) * BLOCK..].as_ptr(), (q1 - q0) * part, std::ptr::null(), 0, true);
                    let mut active = 0;
                    for c in (0..cols).filter(|&c| valid[c].start <= q0 && q1 <= valid[c].end) {
                        (t.xa[active], t.y[active]) = (x[c].wrapping_add(q0 * part), ys[c]);
                        active += 1;
                    }
                    if active > 0 {
                        call(&mut t, active);
                    }
                }
            }
        }
        blk += nb;
    }
}

/// Most columns of a call on two blocks (4 accumulators each).
const MAX_COLS_PAIR: usize = 6;

/// The fewest columns every class must have for [`gemm_columns`] to pass the columns class by
/// class. A pass of one class reads the taps it shares with another class again (from L2),
/// but runs each call on all its columns: at T = 2 and K = 5 (two classes of 5) a call on 5
/// columns and two blocks instead of calls on 5, 10 and 5 columns of one block each. Measured
/// in session 9 on a host at half its FMA peak (compact, 100 steps, ms per step, medians, the
/// old and new binaries alternating, f32): the team at K = 5 0.57–0.64 → 0.56–0.59 (5–10 %
/// faster in each pair of runs), the row split at K = 20 1.74–1.88 → 1.58–1.69; with classes of
/// 1–3 columns passed by class too, the team at K = 1 went 0.28–0.34 → 0.32–0.43 and the row
/// split at K = 5 (halves of 3 and 2 rows) 0.61–0.65 → 0.64–0.69.
pub const MIN_CLASS_COLS: usize = 4;

/// Passes whose columns [`gemm_columns`] looks up once per call rather than once per block.
const CACHED_PASSES: usize = 8;

/// Most classes [`gemm_columns`] tells apart.
const MAX_CLASSES: usize = 8;

/// The distinct parts the columns of a call read (their classes), in order of first column,
/// and how many columns read each.
#[derive(Default)]
struct Classes {
    parts: [Range<usize>; MAX_CLASSES],
    counts: [usize; MAX_CLASSES],
    len: usize,
    /// More than [`MAX_CLASSES`]: the columns are then passed in order.
    overflow: bool,
}

impl Classes {
    fn add(&mut self, v: Range<usize>) {
        match self.parts[..self.len].iter().position(|p| *p == v) {
            Some(i) => self.counts[i] += 1,
            None if self.len < MAX_CLASSES => {
                (self.parts[self.len], self.counts[self.len]) = (v, 1);
                self.len += 1;
            }
            None => self.overflow = true,
        }
    }
}

/// The passes of a [`gemm_columns`] call, in order: with `classes`, class by class (each class's
/// columns in order, at most [`MAX_COLS_PAIR`] at a time if they fit, else balanced passes of
/// at most [`MAX_COLS`]), so that every pass's columns read the same parts; without, in column
/// order, balanced passes of at most [`MAX_COLS`] (10 = one pass of 10 rather than 6 + 4).
struct Passes<'r, FA, FB, FT, FY> {
    n: usize,
    a: &'r Runs<'r, FA>,
    b: &'r Runs<'r, FB>,
    taps: &'r Taps<FT>,
    out: &'r FY,
    classes: Option<&'r Classes>,
    /// The class being passed (with `classes`).
    class: usize,
    /// Its columns (or, without classes, all columns) not yet passed, and the pass width.
    left: usize,
    width: usize,
    /// The next column to look at.
    j: usize,
}

impl<FA, FB, FT, FY> Clone for Passes<'_, FA, FB, FT, FY> {
    fn clone(&self) -> Self {
        Passes { ..*self }
    }
}

/// `count` columns in passes of at most `most`, as equal as they come (1 for none).
fn balanced(count: usize, most: usize) -> usize {
    count.div_ceil(count.div_ceil(most).max(1)).max(1)
}

impl<'r, FA: Fn(usize) -> usize, FB: Fn(usize) -> usize, FT: Fn(usize) -> Range<usize>, FY: Fn(usize) -> usize> Passes<'r, FA, FB, FT, FY> {
    fn new(n: usize, a: &'r Runs<'r, FA>, b: &'r Runs<'r, FB>, taps: &'r Taps<FT>, out: &'r FY, classes: Option<&'r Classes>) -> Self {
        let mut passes = Passes { n, a, b, taps, out, classes, class: 0, left: 0, width: 0, j: 0 };
        passes.start(0);
        passes
    }

    /// Passes class `class` next (without classes: all columns).
    fn start(&mut self, class: usize) {
        let (count, most) = match self.classes {
            None => (self.n, MAX_COLS),
            Some(c) if c.counts[class] <= MAX_COLS_PAIR => (c.counts[class], MAX_COLS_PAIR),
            Some(c) => (c.counts[class], MAX_COLS),
        };
        (self.class, self.left, self.width, self.j) = (class, count, balanced(count, most), 0);
    }
}

impl<FA: Fn(usize) -> usize, FB: Fn(usize) -> usize, FT: Fn(usize) -> Range<usize>, FY: Fn(usize) -> usize> Iterator
    for Passes<'_, FA, FB, FT, FY>
{
    type Item = Pass;

    fn next(&mut self) -> Option<Pass> {
        if self.left == 0 {
            let next = self.class + 1;
            if self.classes.is_none_or(|c| next >= c.len) {
                return None;
            }
            self.start(next);
        }
        // The parts every column of the pass reads, when it passes a class.
        let class = self.classes.map(|c| &c.parts[self.class]);
        let mut pass = Pass { cols: self.width.min(self.left), ..Pass::EMPTY };
        let mut c = 0;
        while c < pass.cols {
            let j = self.j;
            assert!(j < self.n, "skinny gemm: a class has fewer columns than counted");
            self.j += 1;
            let v = (self.taps.valid)(j);
            if class.is_none_or(|class| *class == v) {
                pass.xa[c] = self.a.x.as_ptr().wrapping_add(self.a.start(j));
                pass.xb[c] = self.b.x.as_ptr().wrapping_add(self.b.start(j));
                (pass.out[c], pass.valid[c]) = ((self.out)(j), v);
                c += 1;
            }
        }
        for c in pass.cols..MAX_COLS {
            (pass.xa[c], pass.xb[c], pass.out[c], pass.valid[c]) =
                (pass.xa[c - 1], pass.xb[c - 1], pass.out[c - 1], pass.valid[c - 1].clone());
        }
        self.left -= pass.cols;
        Some(pass)
    }
}

/// One column pass: up to [`MAX_COLS`] columns' input runs, output offsets (of block 0) and
/// valid parts; entries past `cols` repeat the last column (the kernel does not read them).
struct Pass {
    cols: usize,
    xa: [*const f32; MAX_COLS],
    xb: [*const f32; MAX_COLS],
    out: [usize; MAX_COLS],
    valid: [Range<usize>; MAX_COLS],
}

impl Pass {
    const EMPTY: Pass = Pass {
        cols: 0,
        xa: [std::ptr::null(); MAX_COLS],
        xb: [std::ptr::null(); MAX_COLS],
        out: [0; MAX_COLS],
        valid: [const { 0..0 }; MAX_COLS],
    };
}

/// One kernel call: a block's weights for the parts of `a` and `b` it reduces, and per column
/// its input runs and output.
struct Tile<E> {
    wa: *const E,
    wb: *const E,
    ka: usize,
    kb: usize,
    xa: [*const f32; MAX_COLS],
    xb: [*const f32; MAX_COLS],
    y: [*mut f32; MAX_COLS],
    /// Channels of the block that exist (≤ 32, or ≤ 64 with `second`); the rest are computed on
    /// zero weights, not stored.
    lanes: usize,
    /// Whether the sums go on from the outputs (a column's sum so far) rather than from zero.
    accumulate: bool,
    /// A second block (channels 32–63 of `lanes`), this many weights after the first (its
    /// `wa` and `wb` as far after theirs); only the AVX-512 kernel takes one.
    second: Option<usize>,
}

/// The kernel without AVX-512, column by column.
///
/// # Safety
/// As for [`avx512::tile`].
unsafe fn tile_portable<E: Weight>(t: &Tile<E>, cols: usize) {
    assert!(t.second.is_none(), "skinny gemm: the portable kernel runs one block");
    for c in 0..cols {
        // SAFETY: the column's outputs are in bounds for the block's `lanes` channels.
        let y = unsafe { std::slice::from_raw_parts_mut(t.y[c], t.lanes) };
        let mut acc = [0f32; BLOCK];
        if t.accumulate {
            acc[..t.lanes].copy_from_slice(y);
        }
        for (x, len, w) in [(t.xa[c], t.ka, t.wa), (t.xb[c], t.kb, t.wb)] {
            for p in 0..len {
                // SAFETY: p < the run's length (the caller's bounds), and row p of its weights.
                let (v, row) = unsafe { (*x.add(p), std::slice::from_raw_parts(w.add(p * BLOCK), BLOCK)) };
                acc.iter_mut().zip(row).for_each(|(a, &w)| *a += w.to_f32() * v);
            }
        }
        y.copy_from_slice(&acc[..t.lanes]);
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{Tile, Weight, BLOCK};

    /// Channels per register.
    const L: usize = 16;
    /// How far ahead (in bytes of the block's stream) the weights are prefetched: 12 reduction
    /// steps of f32; measured at K = 5, 100 steps, one core, in steps of 128 bytes: none 83–85 ms,
    /// 4: 68, 8–16: 67–68, 32: 75 (docs/PERFORMANCE.md); for f16 the same distance in bytes.
    const PREFETCH_BYTES: usize = 12 * 128;

    /// # Safety
    /// AVX-512F must be present; for `c < cols`, `xa[c]` and `xb[c]` must be readable for `ka`
    /// and `kb` floats and `y[c]` readable and writable for `lanes` floats; `wa` readable for
    /// `ka · 32` weights and `wb` for `kb · 32`; with a second block, `cols` ≤ 6 and the same
    /// `stride` weights further on as well (`lanes` then up to 64).
    #[target_feature(enable = "avx512f")]
    pub unsafe fn tile<E: Weight>(t: &Tile<E>, cols: usize) {
        // SAFETY: the contract above, passed on.
        unsafe {
            if let Some(stride) = t.second {
                debug_assert!(cols <= super::MAX_COLS_PAIR, "skinny gemm: {cols} columns on two blocks");
                return match cols {
                    1 => cols_n::<1, 4, E>(t, stride),
                    2 => cols_n::<2, 4, E>(t, stride),
                    3 => cols_n::<3, 4, E>(t, stride),
                    4 => cols_n::<4, 4, E>(t, stride),
                    5 => cols_n::<5, 4, E>(t, stride),
                    _ => cols_n::<6, 4, E>(t, stride),
                };
            }
            match cols {
                1 => cols_n::<1, 2, E>(t, 0),
                2 => cols_n::<2, 2, E>(t, 0),
                3 => cols_n::<3, 2, E>(t, 0),
                4 => cols_n::<4, 2, E>(t, 0),
                5 => cols_n::<5, 2, E>(t, 0),
                6 => cols_n::<6, 2, E>(t, 0),
                7 => cols_n::<7, 2, E>(t, 0),
                8 => cols_n::<8, 2, E>(t, 0),
                9 => cols_n::<9, 2, E>(t, 0),
                10 => cols_n::<10, 2, E>(t, 0),
                11 => cols_n::<11, 2, E>(t, 0),
                _ => cols_n::<12, 2, E>(t, 0),
            }
        }
    }

    /// One reduction step's 32 weights as f32, in two registers.
    ///
    /// # Safety
    /// AVX-512F must be present and `row` readable for 32 weights.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn load_row<E: Weight>(row: *const E) -> (__m512, __m512) {
        // SAFETY: the contract above (32 weights of `E`: two halves of 16 f32 or 16 f16).
        unsafe {
            if E::F16 {
                let h = row as *const __m256i;
                (_mm512_cvtph_ps(_mm256_loadu_si256(h)), _mm512_cvtph_ps(_mm256_loadu_si256(h.add(1))))
            } else {
                let f = row as *const f32;
                (_mm512_loadu_ps(f), _mm512_loadu_ps(f.add(L)))
            }
        }
    }

    /// `NJ` columns × `R / 2` blocks of 32 channels (the tile's block, and with `R = 4` the
    /// second one `stride` weights after it) in `R · NJ` accumulators.
    #[target_feature(enable = "avx512f")]
    unsafe fn cols_n<const NJ: usize, const R: usize, E: Weight>(t: &Tile<E>, stride: usize) {
        // SAFETY: the column's `lanes` outputs are readable (the contract).
        let mut acc = if t.accumulate { unsafe { load::<NJ, R>(t) } } else { [[_mm512_setzero_ps(); R]; NJ] };
        let xa: [*const f32; NJ] = std::array::from_fn(|c| t.xa[c]);
        let xb: [*const f32; NJ] = std::array::from_fn(|c| t.xb[c]);
        for (x, len, w) in [(&xa, t.ka, t.wa), (&xb, t.kb, t.wb)] {
            for p in 0..len {
                // SAFETY: row p of this run's part of each block, and float p of each column's run.
                unsafe {
                    let mut wv = [_mm512_setzero_ps(); R];
                    for (b, pair) in wv.chunks_exact_mut(2).enumerate() {
                        // The weights stream from L3 once per step: ask for them a few rows
                        // ahead (the hardware prefetchers stop at each 4 KB page).
                        let row = w.add(b * stride + p * BLOCK);
                        let ahead = (row as *const i8).wrapping_add(PREFETCH_BYTES);
                        for line in 0..size_of::<E>() / 2 {
                            _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(64 * line));
                        }
                        (pair[0], pair[1]) = load_row(row);
                    }
                    for (a, xc) in acc.iter_mut().zip(x) {
                        let v = _mm512_set1_ps(*xc.add(p));
                        for (a, &w) in a.iter_mut().zip(&wv) {
                            *a = _mm512_fmadd_ps(w, v, *a);
                        }
                    }
                }
            }
        }
        // SAFETY: the column's `lanes` (≤ 16 · R) outputs are readable and writable.
        unsafe { store::<NJ, R>(t, acc) };
    }

    /// The masks of a column's `R` registers: its first `lanes` outputs.
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn masks<const R: usize>(lanes: usize) -> [__mmask16; R] {
        std::array::from_fn(|i| match lanes.saturating_sub(i * L) {
            n if n >= L => 0xFFFF,
            n => ((1u32 << n) - 1) as __mmask16,
        })
    }

    /// The `NJ` columns' outputs as sums to go on from (zero past `t.lanes`).
    ///
    /// # Safety
    /// AVX-512F must be present and each column's `lanes` outputs readable.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn load<const NJ: usize, const R: usize>(t: &Tile<impl Weight>) -> [[__m512; R]; NJ] {
        let masks = masks::<R>(t.lanes);
        // SAFETY: the lanes each mask selects are among the column's `lanes` outputs (past them
        // the address may lie past the output: `wrapping_add`, and masked lanes are not read).
        std::array::from_fn(|c| std::array::from_fn(|i| unsafe { _mm512_maskz_loadu_ps(masks[i], t.y[c].wrapping_add(i * L)) }))
    }

    /// Stores the `NJ` columns' `R` registers of sums to their first `t.lanes` outputs.
    ///
    /// # Safety
    /// AVX-512F must be present and each column's `lanes` outputs writable.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn store<const NJ: usize, const R: usize>(t: &Tile<impl Weight>, acc: [[__m512; R]; NJ]) {
        let masks = masks::<R>(t.lanes);
        for (a, &y) in acc.iter().zip(&t.y) {
            for (&a, (i, &m)) in a.iter().zip(masks.iter().enumerate()) {
                // SAFETY: the lanes `m` selects are among the column's `lanes` outputs (past them
                // the address may lie past the output: `wrapping_add`, and masked lanes are not
                // touched).
                unsafe { _mm512_mask_storeu_ps(y.wrapping_add(i * L), m, a) };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kernels() -> impl Iterator<Item = Kernel> {
        let avx512 = crate::ops::avx512_testable("the skinny GEMM's AVX-512 kernel is");
        [Kernel::Portable, Kernel::Avx512].into_iter().filter(move |&k| k == Kernel::Portable || avx512)
    }

    /// Skipped parts of the runs are never read (they hold NaN here) and the sum over the valid
    /// parts is exact to f32 (against f64); with f16 weights it is the f32 kernel's on the
    /// f16-rounded weights, bit for bit; columns with no valid part are zero. (≤ 6 columns of
    /// 40 and 96 channels: blocks in pairs, one with an 8-channel second block.)
    #[test]
    fn skips_the_zero_taps_and_widens_f16_weights_exactly() {
        // (channels, columns, run parts, floats per part of `a` and of `b`)
        for &(m, n, count, pa, pb) in &[
            (64, 12, 3, 16, 0),
            (40, 7, 3, 5, 4),
            (256, 10, 3, 32, 32),
            (32, 5, 5, 3, 0),
            (33, 13, 2, 1, 2),
            (96, 6, 3, 8, 8),
            (40, 6, 3, 5, 4),
        ] {
            let (ka, kb) = (count * pa, count * pb);
            let k = ka + kb;
            // Column j reads parts lo(j)..hi(j): every interval, the empty one included.
            let valid = |j: usize| {
                let lo = (j * 7 % (count + 1)).min(count);
                lo..(lo + j % (count + 1)).min(count)
            };
            let w: Vec<f32> = (0..m * k).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0 + 1e-3).collect();
            // Disjoint runs, NaN where a column must not read.
            let fill = |len: usize, part: usize, seed: usize| -> Vec<f32> {
                (0..n * len)
                    .map(|i| {
                        let (j, p) = (i / len, i % len);
                        if valid(j).contains(&(p / part.max(1))) {
                            ((i * seed % 97) as f32 - 48.0) / 48.0
                        } else {
                            f32::NAN
                        }
                    })
                    .collect()
            };
            let (a, b) = (fill(ka, pa, 53), fill(kb, pb, 29));
            let (ra, rb) = (Runs { x: &a, len: ka, at: |j| j * ka }, Runs { x: &b, len: kb, at: |j| j * kb });
            let taps = Taps { count, valid };
            let packed = pack_blocked(&w, m, k, BLOCK);
            let rounded: Vec<f32> = packed.iter().map(|&v| f16::from_f32(v).to_f32()).collect();
            let halves = PackedBuf::new(packed.clone(), Precision::F16);
            for kernel in kernels() {
                let run = |w: Packed| {
                    let mut y = vec![f32::NAN; n * m];
                    // SAFETY: `y` is this thread's, `n · m` floats long.
                    unsafe { gemm_columns(kernel, w, m, 0..m.div_ceil(BLOCK), n, &ra, &rb, &taps, y.as_mut_ptr(), y.len(), |j| j * m) };
                    y
                };
                let y = run(Packed::F32(&packed));
                for j in 0..n {
                    let parts = valid(j);
                    for i in 0..m {
                        let want: f64 =
                            (0..ka).filter(|p| parts.contains(&(p / pa))).map(|p| w[i * k + p] as f64 * a[j * ka + p] as f64).sum::<f64>()
                                + (0..kb)
                                    .filter(|p| parts.contains(&(p / pb)))
                                    .map(|p| w[i * k + ka + p] as f64 * b[j * kb + p] as f64)
                                    .sum::<f64>();
                        let got = y[j * m + i] as f64;
                        assert!(
                            (got - want).abs() <= 1e-5 * (k as f64).sqrt() * want.abs().max(1.0),
                            "{kernel:?} m {m} n {n} parts {parts:?} ({i},{j}): {got} vs {want}"
                        );
                    }
                }
                let (y16, want16) = (run(halves.as_packed()), run(Packed::F32(&rounded)));
                assert!(
                    y16.iter().zip(&want16).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{kernel:?} m {m} n {n}: f16 weights differ from f32 on the rounded weights"
                );
            }
        }
    }

    /// A column's sum is the same to the bit whichever columns share its calls: passed by class
    /// (all 14 columns, three classes of at least `MIN_CLASS_COLS`), in order with the reduction
    /// cut at the taps (the first 5, of all three classes, each part on two blocks at once; the
    /// first 8, more than a call on two blocks takes), alone, or on blocks from the second on
    /// (as a team member runs its channels); for both kernels and both weight types, with a
    /// second run and a last block of 16 channels.
    #[test]
    fn a_columns_sum_is_the_same_whichever_columns_share_its_calls() {
        let (m, count, pa, pb) = (80, 3, 8, 4);
        let (ka, kb) = (count * pa, count * pb);
        let n = 14;
        // Classes as a k = 3 convolution's at T = 2 and 3: the first time step, inner ones, the last.
        let valid = |j: usize| match j % 3 {
            0 => 1..3,
            1 => 0..3,
            _ => 0..2,
        };
        assert!((0..3).all(|c| (0..n).filter(|j| j % 3 == c).count() >= MIN_CLASS_COLS));
        let w: Vec<f32> = (0..m * (ka + kb)).map(|i| ((i * 37 % 101) as f32 - 50.0) / 47.0).collect();
        let a: Vec<f32> = (0..n * ka).map(|i| ((i * 53 % 97) as f32 - 48.0) / 41.0).collect();
        let b: Vec<f32> = (0..n * kb).map(|i| ((i * 29 % 89) as f32 - 44.0) / 43.0).collect();
        let packed = PackedBuf::new(pack_blocked(&w, m, ka + kb, BLOCK), Precision::F32);
        let halves = PackedBuf::new(pack_blocked(&w, m, ka + kb, BLOCK), Precision::F16);
        let all_blocks = 0..m.div_ceil(BLOCK);
        for (kernel, (w, name)) in kernels().flat_map(|k| [(k, (packed.as_packed(), "f32")), (k, (halves.as_packed(), "f16"))]) {
            // Columns `cols` in one call on `blocks`: their outputs (NaN in the other blocks).
            let run = |cols: Range<usize>, blocks: Range<usize>| {
                let j0 = cols.start;
                let (ra, rb) = (Runs { x: &a, len: ka, at: |j| (j0 + j) * ka }, Runs { x: &b, len: kb, at: |j| (j0 + j) * kb });
                let taps = Taps { count, valid: |j| valid(j0 + j) };
                let mut y = vec![f32::NAN; cols.len() * m];
                // SAFETY: `y` is this thread's, `cols.len() · m` floats long.
                unsafe { gemm_columns(kernel, w, m, blocks, cols.len(), &ra, &rb, &taps, y.as_mut_ptr(), y.len(), |j| j * m) };
                y
            };
            let by_class = run(0..n, all_blocks.clone());
            assert!(by_class.iter().all(|v| v.is_finite() && *v != 0.0));
            let alone: Vec<f32> = (0..n).flat_map(|j| run(j..j + 1, all_blocks.clone())).collect();
            let differ = |x: &[f32], y: &[f32]| x.iter().zip(y).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
            assert_eq!(differ(&by_class, &alone), 0, "{kernel:?} {name}: outputs differ, by class vs alone");
            for cols in [5, 8] {
                let in_order = run(0..cols, all_blocks.clone());
                assert_eq!(differ(&in_order, &alone[..cols * m]), 0, "{kernel:?} {name}: outputs differ, {cols} in order vs alone");
            }
            let later = run(0..n, 1..all_blocks.end);
            for (j, (l, y)) in later.chunks(m).zip(by_class.chunks(m)).enumerate() {
                assert!(l[..BLOCK].iter().all(|v| v.is_nan()), "{kernel:?} {name}: column {j} written outside its blocks");
                assert_eq!(differ(&l[BLOCK..], &y[BLOCK..]), 0, "{kernel:?} {name}: column {j} differs on blocks 1.. alone");
            }
        }
    }

    /// Both kernels, on columns scattered over two inputs, against the f64 sum (121 columns:
    /// more passes than are looked up once per call; 6 columns of 130 channels: two pairs of
    /// blocks and a 2-channel tail).
    #[test]
    fn matches_the_f64_reference_on_every_column_count_and_block_tail() {
        for &(m, n, ka, kb) in &[
            (64, 40, 192, 0),
            (256, 10, 768, 0),
            (2, 40, 64, 0),
            (33, 7, 5, 4),
            (130, 13, 9, 9),
            (16, 1, 3, 0),
            (200, 25, 17, 3),
            (48, 121, 7, 2),
            (130, 6, 9, 9),
            // No columns (a denoising team member with no rows of its own).
            (40, 0, 9, 9),
        ] {
            let k = ka + kb;
            let w: Vec<f32> = (0..m * k).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0).collect();
            // Column j's runs start at 3j + 1 in `a` and 2j in `b` (overlapping, as a conv's do).
            let a: Vec<f32> = (0..3 * n + ka + 1).map(|i| ((i * 53 % 97) as f32 - 48.0) / 48.0).collect();
            let b: Vec<f32> = (0..2 * n + kb).map(|i| ((i * 29 % 89) as f32 - 44.0) / 44.0).collect();
            let wt = pack_blocked(&w, m, k, BLOCK);
            // Column j writes channels at j·(m + 3) (a gap between columns that must stay NaN).
            let stride = m + 3;
            // Without taps, and (where the runs split in three) with three parts of which column
            // j reads an interval that varies with j (empty for some): the zero-filled outputs
            // must stay inside the columns too.
            let splits = ka % 3 == 0 && kb % 3 == 0;
            for (kernel, parts) in kernels().flat_map(|kernel| [(kernel, 1), (kernel, 3)]).filter(|&(_, parts)| parts == 1 || splits) {
                let valid = |j: usize| if parts == 1 { 0..1 } else { (j % 3)..(3 - j % 2).max(j % 3) };
                let taps = Taps { count: parts, valid };
                let reads = |p: usize, len: usize, j: usize| valid(j).contains(&(p / (len / parts)));
                let mut y = vec![f32::NAN; n * stride];
                let (ra, rb) = (Runs { x: &a, len: ka, at: |j| 3 * j + 1 }, Runs { x: &b, len: kb, at: |j| 2 * j });
                let blocks = 0..m.div_ceil(BLOCK);
                // SAFETY: `y` is this thread's, `n · stride` floats long.
                unsafe { gemm_columns(kernel, Packed::F32(&wt), m, blocks, n, &ra, &rb, &taps, y.as_mut_ptr(), y.len(), |j| j * stride) };
                for j in 0..n {
                    for i in 0..m {
                        let want: f64 =
                            (0..ka).filter(|&p| reads(p, ka, j)).map(|p| w[i * k + p] as f64 * a[3 * j + 1 + p] as f64).sum::<f64>()
                                + (0..kb).filter(|&p| reads(p, kb, j)).map(|p| w[i * k + ka + p] as f64 * b[2 * j + p] as f64).sum::<f64>();
                        let got = y[j * stride + i] as f64;
                        assert!(
                            (got - want).abs() <= 1e-5 * (k as f64).sqrt() * want.abs().max(1.0),
                            "{kernel:?} {parts} parts m {m} n {n} k {k} ({i},{j}): {got} vs {want}"
                        );
                    }
                    assert!(
                        y[j * stride + m..][..3].iter().all(|v| v.is_nan()),
                        "{kernel:?} {parts} parts m {m} n {n}: wrote past column {j}'s channels"
                    );
                }
            }
        }
    }
}
