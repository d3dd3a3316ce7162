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
//! channels (2 registers) × up to 12 columns in accumulators over the whole reduction (at
//! K = 5 the 256-channel ops' 10 columns in one pass, so each weight is read once from L3),
//! broadcasting one input float per column and reduction step, and re-reads a block
//! (≤ 200 KB, L2-resident) once per further 12 columns. Without AVX-512 a portable loop over
//! the same layout runs.

use std::ops::Range;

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
/// `i < m`, where `run_j` is column j's run of `a` followed by its run of `b`.
///
/// # Panics
/// If `w` is too short, a column's run lies outside its input or its outputs outside `y`, or
/// `kernel` is [`Kernel::Avx512`] on a CPU without it.
///
/// # Safety
/// `y` must be valid for writes of `y_len` floats, and no other thread may access the written
/// floats (`out(j) + i` for the blocks' channels) while this runs.
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm_columns<FA: Fn(usize) -> usize, FB: Fn(usize) -> usize, FY: Fn(usize) -> usize>(
    kernel: Kernel,
    w: &[f32],
    m: usize,
    blocks: Range<usize>,
    n: usize,
    a: &Runs<FA>,
    b: &Runs<FB>,
    y: *mut f32,
    y_len: usize,
    out: FY,
) {
    assert!(kernel == Kernel::Portable || available(), "skinny gemm: AVX-512F is not available");
    let kk = a.len + b.len;
    assert!(blocks.end <= m.div_ceil(BLOCK) && w.len() >= blocks.end * kk * BLOCK, "skinny gemm: packed weights too small");
    let ch_end = m.min(blocks.end * BLOCK);
    let within = |start: usize, len: usize, end: usize| start.checked_add(len).is_some_and(|e| e <= end);
    for j in 0..n {
        assert!(
            within(a.start(j), a.len, a.x.len()) && within(b.start(j), b.len, b.x.len()),
            "skinny gemm: column {j} reads past its input"
        );
        assert!(within(out(j), ch_end, y_len), "skinny gemm: column {j} writes past the output");
    }
    // Columns per pass, balanced: 10 = one pass of 10 rather than 6 + 4.
    let step = if n == 0 { 1 } else { n.div_ceil(n.div_ceil(MAX_COLS)) };
    for blk in blocks {
        let wb = &w[blk * kk * BLOCK..][..kk * BLOCK];
        let lanes = (m - blk * BLOCK).min(BLOCK);
        let mut j0 = 0;
        while j0 < n {
            let cols = step.min(n - j0);
            let xa: [*const f32; MAX_COLS] = std::array::from_fn(|c| a.x.as_ptr().wrapping_add(a.start(j0 + c.min(cols - 1))));
            let xb: [*const f32; MAX_COLS] = std::array::from_fn(|c| b.x.as_ptr().wrapping_add(b.start(j0 + c.min(cols - 1))));
            let ys: [*mut f32; MAX_COLS] = std::array::from_fn(|c| y.wrapping_add(out(j0 + c.min(cols - 1)) + blk * BLOCK));
            let tile = Tile { w: wb.as_ptr(), ka: a.len, kb: b.len, xa, xb, y: ys, lanes };
            // SAFETY: the first `cols` pointers of each array are columns `j0..j0 + cols`, whose
            // runs and outputs were bounds-checked above; the block holds `kk · 32` floats.
            unsafe {
                match kernel {
                    #[cfg(target_arch = "x86_64")]
                    Kernel::Avx512 => avx512::tile(&tile, cols),
                    _ => tile_portable(&tile, cols),
                }
            }
            j0 += cols;
        }
    }
}

/// One kernel call: a block's weights, and per column its input runs and output.
struct Tile {
    w: *const f32,
    ka: usize,
    kb: usize,
    xa: [*const f32; MAX_COLS],
    xb: [*const f32; MAX_COLS],
    y: [*mut f32; MAX_COLS],
    /// Channels of the block that exist (≤ 32); the rest are computed on zero weights, not stored.
    lanes: usize,
}

/// The kernel without AVX-512, column by column.
///
/// # Safety
/// As for [`avx512::tile`].
unsafe fn tile_portable(t: &Tile, cols: usize) {
    for c in 0..cols {
        let mut acc = [0f32; BLOCK];
        for (x, len, w0) in [(t.xa[c], t.ka, 0), (t.xb[c], t.kb, t.ka)] {
            for p in 0..len {
                // SAFETY: p < the run's length (the caller's bounds), and row w0 + p of the block.
                let (v, row) = unsafe { (*x.add(p), std::slice::from_raw_parts(t.w.add((w0 + p) * BLOCK), BLOCK)) };
                acc.iter_mut().zip(row).for_each(|(a, &w)| *a += w * v);
            }
        }
        // SAFETY: the column's outputs are in bounds for the block's `lanes` channels.
        unsafe { std::ptr::copy_nonoverlapping(acc.as_ptr(), t.y[c], t.lanes) };
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{Tile, BLOCK};

    /// Channels per register.
    const L: usize = 16;
    /// How far ahead (in reduction steps of 128 bytes) the weights are prefetched; measured at
    /// K = 5, 100 steps, one core: none 83–85 ms, 4: 68, 8–16: 67–68, 32: 75 (docs/PERFORMANCE.md).
    const PREFETCH_ROWS: usize = 12;

    /// # Safety
    /// AVX-512F must be present; for `c < cols`, `xa[c]` and `xb[c]` must be readable for `ka`
    /// and `kb` floats and `y[c]` writable for `lanes` floats; `w` readable for `(ka + kb) · 32`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn tile(t: &Tile, cols: usize) {
        // SAFETY: the contract above, passed on.
        unsafe {
            match cols {
                1 => cols_n::<1>(t),
                2 => cols_n::<2>(t),
                3 => cols_n::<3>(t),
                4 => cols_n::<4>(t),
                5 => cols_n::<5>(t),
                6 => cols_n::<6>(t),
                7 => cols_n::<7>(t),
                8 => cols_n::<8>(t),
                9 => cols_n::<9>(t),
                10 => cols_n::<10>(t),
                11 => cols_n::<11>(t),
                _ => cols_n::<12>(t),
            }
        }
    }

    /// `NJ` columns × 32 channels in `2·NJ` accumulators.
    #[target_feature(enable = "avx512f")]
    unsafe fn cols_n<const NJ: usize>(t: &Tile) {
        let mut acc = [[_mm512_setzero_ps(); 2]; NJ];
        let xa: [*const f32; NJ] = std::array::from_fn(|c| t.xa[c]);
        let xb: [*const f32; NJ] = std::array::from_fn(|c| t.xb[c]);
        for (x, len, w) in [(&xa, t.ka, t.w), (&xb, t.kb, t.w.wrapping_add(t.ka * BLOCK))] {
            for p in 0..len {
                // SAFETY: row p of this run's part of the block, and float p of each column's run.
                unsafe {
                    // The weights stream from L3 once per step: ask for them a few rows ahead
                    // (the hardware prefetchers stop at each 4 KB page).
                    let ahead = w.wrapping_add((p + PREFETCH_ROWS) * BLOCK) as *const i8;
                    _mm_prefetch::<_MM_HINT_T0>(ahead);
                    _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(64));
                    let w0 = _mm512_loadu_ps(w.add(p * BLOCK));
                    let w1 = _mm512_loadu_ps(w.add(p * BLOCK + L));
                    for (a, xc) in acc.iter_mut().zip(x) {
                        let v = _mm512_set1_ps(*xc.add(p));
                        a[0] = _mm512_fmadd_ps(w0, v, a[0]);
                        a[1] = _mm512_fmadd_ps(w1, v, a[1]);
                    }
                }
            }
        }
        let lo = t.lanes.min(L);
        let mask = |n: usize| if n >= L { 0xFFFF } else { ((1u32 << n) - 1) as __mmask16 };
        let (m0, m1) = (mask(lo), mask(t.lanes - lo));
        for (a, &y) in acc.iter().zip(&t.y) {
            // SAFETY: the column's `lanes` outputs are writable; masked lanes are not touched.
            unsafe {
                _mm512_mask_storeu_ps(y, m0, a[0]);
                // (`wrapping_add`: with `lanes ≤ 16` this address may lie past the output.)
                _mm512_mask_storeu_ps(y.wrapping_add(L), m1, a[1]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both kernels, on columns scattered over two inputs, against the f64 sum.
    #[test]
    fn matches_the_f64_reference_on_every_column_count_and_block_tail() {
        for &(m, n, ka, kb) in
            &[(64, 40, 192, 0), (256, 10, 768, 0), (2, 40, 64, 0), (33, 7, 5, 4), (130, 13, 9, 9), (16, 1, 3, 0), (200, 25, 17, 3)]
        {
            let k = ka + kb;
            let w: Vec<f32> = (0..m * k).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0).collect();
            // Column j's runs start at 3j + 1 in `a` and 2j in `b` (overlapping, as a conv's do).
            let a: Vec<f32> = (0..3 * n + ka + 1).map(|i| ((i * 53 % 97) as f32 - 48.0) / 48.0).collect();
            let b: Vec<f32> = (0..2 * n + kb).map(|i| ((i * 29 % 89) as f32 - 44.0) / 44.0).collect();
            let wt = pack_blocked(&w, m, k, BLOCK);
            // Column j writes channels at j·(m + 3) (a gap between columns that must stay NaN).
            let stride = m + 3;
            for kernel in [Kernel::Portable, Kernel::Avx512] {
                if kernel == Kernel::Avx512 && !available() {
                    continue;
                }
                let mut y = vec![f32::NAN; n * stride];
                let (ra, rb) = (Runs { x: &a, len: ka, at: |j| 3 * j + 1 }, Runs { x: &b, len: kb, at: |j| 2 * j });
                let blocks = 0..m.div_ceil(BLOCK);
                // SAFETY: `y` is this thread's, `n · stride` floats long.
                unsafe { gemm_columns(kernel, &wt, m, blocks, n, &ra, &rb, y.as_mut_ptr(), y.len(), |j| j * stride) };
                for j in 0..n {
                    for i in 0..m {
                        let want: f64 = (0..ka).map(|p| w[i * k + p] as f64 * a[3 * j + 1 + p] as f64).sum::<f64>()
                            + (0..kb).map(|p| w[i * k + ka + p] as f64 * b[2 * j + p] as f64).sum::<f64>();
                        let got = y[j * stride + i] as f64;
                        assert!(
                            (got - want).abs() <= 1e-5 * (k as f64).sqrt() * want.abs().max(1.0),
                            "{kernel:?} m {m} n {n} k {k} ({i},{j}): {got} vs {want}"
                        );
                    }
                    assert!(
                        y[j * stride + m..][..3].iter().all(|v| v.is_nan()),
                        "{kernel:?} m {m} n {n}: wrote past column {j}'s channels"
                    );
                }
            }
        }
    }
}
