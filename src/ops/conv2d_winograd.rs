//! 3×3 stride-1 "same" convolutions by Winograd's minimal filtering F(4×4, 3×3).
//!
//! Each 4×4 block of output pixels (a *tile*) is computed from the 6×6 input patch around it as
//! `Y = Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A` (Lavin & Gray, "Fast Algorithms for Convolutional Neural
//! Networks", 2016, with their interpolation points 0, ±1, ±2, ∞): 36 products per input channel
//! for 16 outputs instead of 144, so the reduction over input channels becomes 36 independent
//! GEMMs, `M_ξ [cout, tiles] = U_ξ [cout, cin] · V_ξ [cin, tiles]` for the 36 positions ξ of the
//! transformed patch, with 4× fewer multiply-adds than the direct convolution. The result differs
//! from the direct sum by rounding: up to ≈ 2e-5 of the outputs' typical magnitude in the test
//! below, 2–10× F(2×2, 3×3)'s (this module's first version, which took 1.2–1.5× the time).
//!
//! Each worker takes a contiguous range of tiles (rows of tiles, flattened; on a small map also a
//! group of output channels, `split`) in chunks small enough that a chunk's transformed input
//! `V [36][cin][n]` and products `M [36][MR][n]` stay in L2: it transforms the chunk's input,
//! then for each block of [`MR`] output channels runs the 36 GEMMs with the direct convolution's
//! register kernel (a 1×1 convolution over `V_ξ`) into `M` and transforms that back into the
//! output, adding bias and residual and applying the ReLU on the way. The transforms run on 16
//! tiles of a row at a time, one per lane.
//!
//! Weights are packed once at load: `U = G g Gᵀ` per (output, input) channel pair, laid out per
//! ξ as the direct kernel's `[⌈cout/MR⌉][cin][MR]` blocks.

use super::conv2d::OutPtr;
use super::conv2d_direct::{self, MR};
use crate::plan::{Act, Conv2d};

/// Positions of a transformed patch.
const P: usize = 36;
/// Tiles per GEMM column block (the direct kernel's 32 lanes).
const NR: usize = 32;
/// Floats of one chunk's transformed input, 384 KiB (192 KiB measured the same, 768 KiB 0–10 %
/// slower, 1.5 MiB up to 27 % slower: docs/PERFORMANCE.md).
const V_FLOATS: usize = 96 * 1024;
/// Most tiles per chunk.
const MAX_TILES: usize = 512;

/// Whether `op` runs here: a 3×3 stride-1 "same" convolution with at most a ReLU after its bias
/// and residual. Every such convolution of the model runs faster this way, the 5-channel stem
/// included (docs/PERFORMANCE.md); the road head (a sigmoid) stays on the direct kernel.
pub fn eligible(op: &Conv2d) -> bool {
    op.cin > 0 && op.k == 3 && op.stride == 1 && op.pad == 1 && op.oh == op.h && op.ow == op.w && matches!(op.act, Act::None | Act::Relu)
}

/// Tiles across and down the output.
fn grid(op: &Conv2d) -> (usize, usize) {
    (op.oh.div_ceil(4), op.ow.div_ceil(4))
}

/// Tiles per chunk: whole column blocks, with `V` within [`V_FLOATS`] but at least one block (so
/// `V` is larger for cin > 85), and at most [`MAX_TILES`] (for small cin, where `M`, 36 · 12
/// floats a tile, outgrows `V`).
fn chunk_tiles(op: &Conv2d) -> usize {
    (V_FLOATS / (P * op.cin) / NR * NR).clamp(NR, MAX_TILES)
}

/// Floats of the packed weights of `op`.
pub fn packed_len(op: &Conv2d) -> usize {
    P * super::skinny_gemm::blocked_len(op.cout, op.cin, MR)
}

/// `w [cout, cin, 3, 3]` → `U_ξ = (G g Gᵀ)_ξ` for the 36 positions ξ, each in the direct kernel's
/// `[⌈cout/MR⌉][cin][MR]` layout.
pub fn pack(op: &Conv2d, w: &[f32]) -> Vec<f32> {
    const G: [[f64; 3]; 6] = [
        [0.25, 0.0, 0.0],
        [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
        [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
        [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
        [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
        [0.0, 0.0, 1.0],
    ];
    let (cout, cin) = (op.cout, op.cin);
    assert!(w.len() >= cout * cin * 9, "winograd pack: {} weights for {cout}×{cin}×3×3", w.len());
    let mut u = vec![vec![0f32; cout * cin]; P];
    for (pair, g) in w.chunks_exact(9).take(cout * cin).enumerate() {
        for a in 0..6 {
            for b in 0..6 {
                let mut s = 0f64;
                for i in 0..3 {
                    for j in 0..3 {
                        s += G[a][i] * g[3 * i + j] as f64 * G[b][j];
                    }
                }
                u[6 * a + b][pair] = s as f32;
            }
        }
    }
    u.iter().flat_map(|u| super::skinny_gemm::pack_blocked(u, cout, cin, MR)).collect()
}

/// Floats between the ξ planes of `rows` rows of `n` tiles in the scratch: one cache line more
/// than they hold. A plane is often a multiple of 4 KiB, and without the line the 36 planes'
/// stores and loads for one tile would then fall in the same L1 set.
fn v_stride(rows: usize, n: usize) -> usize {
    rows * n + 16
}

/// Scratch floats one thread needs: a chunk's `V` and one channel block's `M`.
fn per_thread(op: &Conv2d) -> usize {
    P * (v_stride(op.cin, chunk_tiles(op)) + v_stride(MR, chunk_tiles(op)))
}

/// Scratch floats [`conv2d`] needs with `threads` workers.
pub fn scratch_len(op: &Conv2d, threads: usize) -> usize {
    threads.max(1) * per_thread(op)
}

/// `y = act(conv(x, w) + b + residual)` with `packed = pack(op, w)`, for an [`eligible`] `op`;
/// same contract as [`super::conv2d::conv2d`].
///
/// # Panics
/// If a slice is too short, `op` is not eligible, or AVX-512F is missing.
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    op: &Conv2d,
    x: &[f32],
    packed: &[f32],
    b: &[f32],
    residual: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [f32],
    threads: usize,
) {
    assert!(conv2d_direct::available() && eligible(op), "winograd conv2d: not for this op or CPU");
    let threads = threads.max(1);
    let plane = op.oh * op.ow;
    assert!(x.len() >= op.cin * op.h * op.w && packed.len() >= packed_len(op) && b.len() >= op.cout, "conv2d: operand too small");
    assert!(y.len() >= op.cout * plane && residual.is_none_or(|r| r.len() >= op.cout * plane), "conv2d: output too small");
    assert!(scratch.len() >= scratch_len(op, threads), "conv2d: scratch too small");
    let (th, tw) = grid(op);
    let tiles = th * tw;
    let (parts, groups) = split(op, threads);
    let per = tiles.div_ceil(NR).div_ceil(parts) * NR;
    let blocks_per_group = op.cout.div_ceil(MR).div_ceil(groups);
    let nt = chunk_tiles(op);
    let out = OutPtr(y.as_mut_ptr());
    // Worker `id` takes tile range `id / groups` and output-channel group `id % groups`.
    let work = |id: usize, s: &mut [f32]| {
        let (v, m) = s.split_at_mut(P * v_stride(op.cin, nt));
        let (part, group) = (id / groups, id % groups);
        let channels = (group * blocks_per_group * MR).min(op.cout)..((group + 1) * blocks_per_group * MR).min(op.cout);
        let end = ((part + 1) * per).min(tiles);
        for t0 in (part * per..end).step_by(nt) {
            let t1 = (t0 + nt).min(end);
            // SAFETY: AVX-512F is present (asserted); the slices were checked above, and this
            // worker alone writes these channels' outputs of tiles t0..t1.
            unsafe { chunk(op, x, packed, b, residual, out, t0, t1, channels.clone(), v, m) };
        }
    };
    let workers = parts * groups;
    if workers == 1 {
        work(0, scratch);
    } else {
        use rayon::prelude::*;
        scratch[..workers * per_thread(op)].par_chunks_mut(per_thread(op)).enumerate().for_each(|(id, s)| work(id, s));
    }
}

/// How `threads` workers share the op: `(tile ranges, output-channel groups per range)`. Tiles
/// go in whole 32-tile GEMM blocks (a partial block costs a kernel call like a whole one), so a
/// small map can have fewer blocks than there are threads (35 tiles at 19×25, 2 blocks); the
/// spare workers then split the output channels, each transforming its tiles' input itself.
fn split(op: &Conv2d, threads: usize) -> (usize, usize) {
    let (th, tw) = grid(op);
    let parts = threads.min((th * tw).div_ceil(NR)).max(1);
    (parts, (threads / parts).clamp(1, op.cout.div_ceil(MR)))
}

/// Each row of tiles that `t0..t1` meets, as `(tile row, first column, last column + 1,
/// position in the chunk of the first column)`.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn segments(tw: usize, t0: usize, t1: usize) -> impl Iterator<Item = (usize, usize, usize, usize)> {
    (t0 / tw..t1.div_ceil(tw)).map(move |i| {
        let (j0, j1) = (t0.saturating_sub(i * tw).min(tw), (t1 - i * tw).min(tw));
        (i, j0, j1, i * tw + j0 - t0)
    })
}

/// Lanes `lo..hi` of 32 (clamped), as a mask.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn lanes(lo: isize, hi: isize) -> u32 {
    let (lo, hi) = (lo.clamp(0, 32) as u32, hi.clamp(0, 32) as u32);
    let upto = |n: u32| if n >= 32 { u32::MAX } else { (1u32 << n) - 1 };
    upto(hi) & !upto(lo)
}

/// Tiles `t0..t1`: input transform into `v`, then per block of output channels the 36 GEMMs into
/// `m` and the output transform into `out`.
///
/// # Safety
/// AVX-512F must be present; the operands are as [`conv2d`] checked them, and no other thread
/// writes the outputs of these tiles.
#[allow(clippy::too_many_arguments)]
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn chunk(
    op: &Conv2d,
    x: &[f32],
    packed: &[f32],
    b: &[f32],
    residual: Option<&[f32]>,
    out: OutPtr,
    t0: usize,
    t1: usize,
    channels: std::ops::Range<usize>,
    v: &mut [f32],
    m: &mut [f32],
) {
    use std::arch::x86_64::*;
    let (h, w, cin, cout) = (op.h, op.w, op.cin, op.cout);
    let (_, tw) = grid(op);
    let n = t1 - t0;
    let (vs, ms) = (v_stride(cin, n), v_stride(MR, n));
    let vp = v.as_mut_ptr();
    // Lane l of `stride4[b]` picks element b + 4·(l mod 8) of a two-register pair.
    let stride4: [__m512i; 4] = std::array::from_fn(|b| {
        let b = b as i32;
        _mm512_setr_epi32(b, b + 4, b + 8, b + 12, b + 16, b + 20, b + 24, b + 28, b, b + 4, b + 8, b + 12, b + 16, b + 20, b + 24, b + 28)
    });

    // Input transform: V_ξ[ci][p] = (Bᵀ d B)_ξ of tile p's patch, rows 4i − 1 .. 4i + 4 and
    // columns 4j − 1 .. 4j + 4, zero outside the input; 16 tiles of a row at a time.
    for ci in 0..cin {
        let xc = x.as_ptr().wrapping_add(ci * h * w);
        for (i, j0, j1, p0) in segments(tw, t0, t1) {
            for j in (j0..j1).step_by(16) {
                let count = (j1 - j).min(16);
                let mut e = [[_mm512_setzero_ps(); 6]; 6];
                for (a, e) in e.iter_mut().enumerate() {
                    let row = (4 * i + a) as isize - 1;
                    if row < 0 || row >= h as isize {
                        continue;
                    }
                    let c0 = 4 * j as isize - 1;
                    let rp = xc.wrapping_offset(row * w as isize + c0);
                    // Columns c0 .. c0 + 64 (d0..d3) and c0 + 4 .. c0 + 68 (d4, d5), the lanes
                    // inside the row.
                    let load = |at: isize| -> [__m512; 4] {
                        std::array::from_fn(|k| {
                            let s = at + 16 * k as isize;
                            let m = lanes(-c0 - s, w as isize - c0 - s) as u16;
                            // SAFETY: the mask enables only lanes inside row `row` of channel `ci`.
                            unsafe { _mm512_maskz_loadu_ps(m, rp.wrapping_offset(s)) }
                        })
                    };
                    let (wa, wb) = (load(0), load(4));
                    let pick = |v: &[__m512; 4], b: usize| {
                        _mm512_mask_blend_ps(
                            0xFF00,
                            _mm512_permutex2var_ps(v[0], stride4[b], v[1]),
                            _mm512_permutex2var_ps(v[2], stride4[b], v[3]),
                        )
                    };
                    *e = bt6([pick(&wa, 0), pick(&wa, 1), pick(&wa, 2), pick(&wa, 3), pick(&wb, 0), pick(&wb, 1)]);
                }
                let keep = ((1u32 << count) - 1) as u16;
                let p = p0 + (j - j0);
                let cols: [[__m512; 6]; 6] = std::array::from_fn(|c| bt6(std::array::from_fn(|a| e[a][c])));
                for (c, col) in cols.iter().enumerate() {
                    for (a, &val) in col.iter().enumerate() {
                        // SAFETY: position p + lane < n of row ci of plane 6a + c of `v`.
                        unsafe { _mm512_mask_storeu_ps(vp.add((6 * a + c) * vs + ci * n + p), keep, val) };
                    }
                }
            }
        }
    }

    let blocked = super::skinny_gemm::blocked_len(cout, cin, MR);
    let plane = op.oh * op.ow;
    let mp = m.as_mut_ptr();
    let relu = op.act == Act::Relu;
    let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    let (pair_lo, pair_hi) = (_mm512_setr_epi64(0, 8, 1, 9, 2, 10, 3, 11), _mm512_setr_epi64(4, 12, 5, 13, 6, 14, 7, 15));
    for co0 in channels.step_by(MR) {
        let (blk, rows) = (co0 / MR, (cout - co0).min(MR));
        for xi in 0..P {
            let u = packed[xi * blocked + blk * cin * MR..].as_ptr();
            for q in (0..n).step_by(NR) {
                // SAFETY: V_ξ is `cin` rows of `n` floats; M_ξ is `MR` rows of `n`; the tail mask
                // keeps the block inside both.
                unsafe {
                    conv2d_direct::gemm_block(vp.add(xi * vs), n, cin, q, n - q, u, rows, mp.add(xi * ms), n);
                }
            }
        }
        // Output transform: Y = Aᵀ M A per tile, plus bias and residual, into rows 4i .. 4i + 4.
        for r in 0..rows {
            let co = co0 + r;
            let bias = _mm512_set1_ps(b[co]);
            for (i, j0, j1, p0) in segments(tw, t0, t1) {
                for j in (j0..j1).step_by(16) {
                    let p = p0 + (j - j0);
                    let count = (j1 - j).min(16);
                    let keep = ((1u32 << count) - 1) as u16;
                    // SAFETY: positions p + lane < n of row r of each plane of `m`.
                    let mv: [__m512; P] = std::array::from_fn(|xi| unsafe { _mm512_maskz_loadu_ps(keep, mp.add(xi * ms + r * n + p)) });
                    // Down the columns of M, then along the rows: t[c] = Aᵀ M[·][c], y[dy] = Aᵀ t[·][dy].
                    let t: [[__m512; 4]; 6] = std::array::from_fn(|c| at6(std::array::from_fn(|k| mv[6 * k + c])));
                    let out_rows: [[__m512; 4]; 4] = std::array::from_fn(|dy| at6(std::array::from_fn(|c| t[c][dy])));
                    for (dy, yr) in out_rows.iter().enumerate() {
                        let oy = 4 * i + dy;
                        if oy >= op.oh {
                            continue;
                        }
                        let yr = yr.map(|v| _mm512_add_ps(v, bias));
                        // Columns 4j, 4j + 1, …: each tile's four outputs side by side.
                        let (a01, b01) = (_mm512_permutex2var_ps(yr[0], lo, yr[1]), _mm512_permutex2var_ps(yr[0], hi, yr[1]));
                        let (a23, b23) = (_mm512_permutex2var_ps(yr[2], lo, yr[3]), _mm512_permutex2var_ps(yr[2], hi, yr[3]));
                        let pairs = |u: __m512, v: __m512, idx: __m512i| {
                            _mm512_castpd_ps(_mm512_permutex2var_pd(_mm512_castps_pd(u), idx, _mm512_castps_pd(v)))
                        };
                        let mut z =
                            [pairs(a01, a23, pair_lo), pairs(a01, a23, pair_hi), pairs(b01, b23, pair_lo), pairs(b01, b23, pair_hi)];
                        let at = co * plane + oy * op.ow + 4 * j;
                        let cols = (4 * count).min(op.ow - 4 * j);
                        let km: [u16; 4] = std::array::from_fn(|k| lanes(0, cols as isize - 16 * k as isize) as u16);
                        if let Some(res) = residual {
                            let rp = res.as_ptr().wrapping_add(at);
                            for (k, z) in z.iter_mut().enumerate() {
                                // SAFETY: the masks keep the lanes inside row oy of channel co.
                                *z = _mm512_add_ps(*z, unsafe { _mm512_maskz_loadu_ps(km[k], rp.wrapping_add(16 * k)) });
                            }
                        }
                        let yp = out.0.wrapping_add(at);
                        for (k, mut z) in z.into_iter().enumerate() {
                            if relu {
                                z = _mm512_max_ps(z, _mm512_setzero_ps());
                            }
                            // SAFETY: as above; these tiles' outputs belong to this thread.
                            unsafe { _mm512_mask_storeu_ps(yp.wrapping_add(16 * k), km[k], z) };
                        }
                    }
                }
            }
        }
    }
}

/// `Bᵀ d` for one column (or row) of a 6 × 6 patch.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn bt6(d: [std::arch::x86_64::__m512; 6]) -> [std::arch::x86_64::__m512; 6] {
    use std::arch::x86_64::*;
    let (four, five, two) = (_mm512_set1_ps(4.0), _mm512_set1_ps(5.0), _mm512_set1_ps(2.0));
    let (s12, d12) = (_mm512_add_ps(d[1], d[2]), _mm512_sub_ps(d[1], d[2]));
    let (s34, d31, d42) = (_mm512_add_ps(d[3], d[4]), _mm512_sub_ps(d[3], d[1]), _mm512_sub_ps(d[4], d[2]));
    [
        _mm512_fmadd_ps(four, d[0], _mm512_fnmadd_ps(five, d[2], d[4])),
        _mm512_fnmadd_ps(four, s12, s34),
        _mm512_fmadd_ps(four, d12, _mm512_sub_ps(d[4], d[3])),
        _mm512_fmadd_ps(two, d31, d42),
        _mm512_fnmadd_ps(two, d31, d42),
        _mm512_fmadd_ps(four, d[1], _mm512_fnmadd_ps(five, d[3], d[5])),
    ]
}

/// `Aᵀ m` for one column (or row) of a 6 × 6 product.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn at6(m: [std::arch::x86_64::__m512; 6]) -> [std::arch::x86_64::__m512; 4] {
    use std::arch::x86_64::*;
    let (s12, d12, s34, d34) = (_mm512_add_ps(m[1], m[2]), _mm512_sub_ps(m[1], m[2]), _mm512_add_ps(m[3], m[4]), _mm512_sub_ps(m[3], m[4]));
    [
        _mm512_add_ps(_mm512_add_ps(m[0], s12), s34),
        _mm512_fmadd_ps(_mm512_set1_ps(2.0), d34, d12),
        _mm512_fmadd_ps(_mm512_set1_ps(4.0), s34, s12),
        _mm512_add_ps(_mm512_fmadd_ps(_mm512_set1_ps(8.0), d34, d12), m[5]),
    ]
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn chunk(
    _: &Conv2d,
    _: &[f32],
    _: &[f32],
    _: &[f32],
    _: Option<&[f32]>,
    _: OutPtr,
    _: usize,
    _: usize,
    _: std::ops::Range<usize>,
    _: &mut [f32],
    _: &mut [f32],
) {
    unreachable!("winograd conv2d is x86-64 only")
}

/// The largest |error| the tests allow against the f64 direct sum, for unit-variance inputs and
/// weights: sums of 9·cin terms of size ≈ 1, so |y| ≈ 3√cin, and F(4×4, 3×3)'s rounding measured
/// up to 2.2e-5 of that over the cases below (about 3× margin).
#[cfg(test)]
pub(crate) fn tolerance(cin: usize) -> f32 {
    6e-5 * (9.0 * cin as f32).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::conv2d;
    use crate::rng::init_normals;

    fn case(cin: usize, cout: usize, h: usize, w: usize, act: Act, with_res: bool) {
        let op =
            Conv2d { input: 0, output: 1, weight: 0, bias: 1, residual: None, cin, cout, h, w, oh: h, ow: w, k: 3, stride: 1, pad: 1, act };
        assert!(eligible(&op));
        let x = init_normals(1, "x", cin * h * w);
        let wt = init_normals(2, "w", cout * cin * 9);
        let b = init_normals(3, "b", cout);
        let r = with_res.then(|| init_normals(4, "r", cout * h * w));
        let want = conv2d::reference(&op, &x, &wt, &b, r.as_deref());
        let packed = pack(&op, &wt);
        // Up to 5 workers: tile ranges, output-channel groups, and both.
        for threads in [1, 2, 5] {
            let mut y = vec![f32::NAN; cout * h * w];
            let mut s = vec![f32::NAN; scratch_len(&op, threads)];
            conv2d(&op, &x, &packed, &b, r.as_deref(), &mut y, &mut s, threads);
            let max_err = crate::ops::worst(y.iter().zip(&want).map(|(a, b)| (a - b).abs() as f64)) as f32;
            let tol = tolerance(cin);
            assert!(max_err < tol, "{cin}->{cout} {h}x{w} {act:?} res {with_res} threads {threads}: max err {max_err} (tolerance {tol})");
        }
    }

    #[test]
    fn winograd_matches_direct_reference_on_odd_shapes() {
        if !crate::ops::avx512_testable("the Winograd path is") {
            return;
        }
        // Sizes that are not multiples of 4 (tiles partly off the grid), rows of tiles that
        // straddle the 16-tile vectors and the chunks, several chunks per thread, channel blocks
        // of 12, 8, 5, 4 and 1 rows, residual and ReLU.
        case(16, 16, 7, 9, Act::None, false);
        case(17, 25, 13, 35, Act::Relu, true);
        case(24, 20, 30, 41, Act::Relu, false);
        case(40, 36, 33, 70, Act::None, true);
        case(96, 29, 19, 25, Act::Relu, false);
        case(16, 16, 1, 1, Act::Relu, true);
        case(16, 16, 2, 3, Act::None, false);
        case(20, 16, 61, 2, Act::None, true);
    }
}
