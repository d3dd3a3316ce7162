//! 3×3 stride-1 "same" convolutions by Winograd's minimal filtering F(2×2, 3×3).
//!
//! Each 2×2 block of output pixels (a *tile*) is computed from the 4×4 input patch around it as
//! `Y = Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A` (Lavin & Gray, "Fast Algorithms for Convolutional Neural
//! Networks", 2016): 16 products per input channel instead of 36, so the reduction over input
//! channels becomes 16 independent GEMMs, `M_ξ [cout, tiles] = U_ξ [cout, cin] · V_ξ [cin, tiles]`
//! for the 16 positions ξ of the transformed patch, and 2.25× fewer multiply-adds than the
//! direct convolution. The transforms only add and subtract (the ½ of `G` is folded into the
//! weights at load), so the result differs from the direct sum by rounding alone.
//!
//! Each thread takes a contiguous range of tiles (rows of tiles, flattened) in chunks small
//! enough that a chunk's transformed input `V [16][cin][n]` stays in L2: it transforms the
//! chunk's input, then for each block of [`MR`] output channels runs the 16 GEMMs with the direct
//! convolution's register kernel (a 1×1 convolution over `V_ξ`) into a small `M` and transforms
//! that back into the output, adding bias and residual and applying the ReLU on the way.
//!
//! Weights are packed once at load: `U = G g Gᵀ` per (output, input) channel pair, laid out per
//! ξ as the direct kernel's `[⌈cout/MR⌉][cin][MR]` blocks.

use super::conv2d::OutPtr;
use super::conv2d_direct::{self, MR};
use crate::plan::{Act, Conv2d};

/// Tiles per GEMM column block (the direct kernel's 32 lanes).
const NR: usize = 32;
/// Floats of one chunk's transformed input (384 KiB: measured against 192 and 768 KiB, docs/PERFORMANCE.md).
const V_FLOATS: usize = 96 * 1024;
/// Most tiles per chunk.
const MAX_TILES: usize = 512;

/// Whether `op` runs here: a 3×3 stride-1 "same" convolution with at most a ReLU after its bias
/// and residual. Every such convolution of the model runs faster this way, the 5-channel stem
/// included (docs/PERFORMANCE.md); the road head (a sigmoid) stays on the direct kernel.
pub fn eligible(op: &Conv2d) -> bool {
    op.k == 3 && op.stride == 1 && op.pad == 1 && op.oh == op.h && op.ow == op.w && matches!(op.act, Act::None | Act::Relu)
}

/// Tiles across and down the output.
fn grid(op: &Conv2d) -> (usize, usize) {
    (op.oh.div_ceil(2), op.ow.div_ceil(2))
}

/// Tiles per chunk: whole column blocks, `V` within [`V_FLOATS`].
fn chunk_tiles(op: &Conv2d) -> usize {
    (V_FLOATS / (16 * op.cin) / NR * NR).clamp(NR, MAX_TILES)
}

/// Floats of the packed weights of `op`.
pub fn packed_len(op: &Conv2d) -> usize {
    16 * super::skinny_gemm::blocked_len(op.cout, op.cin, MR)
}

/// `w [cout, cin, 3, 3]` → `U_ξ = (G g Gᵀ)_ξ` for the 16 positions ξ, each in the direct kernel's
/// `[⌈cout/MR⌉][cin][MR]` layout.
pub fn pack(op: &Conv2d, w: &[f32]) -> Vec<f32> {
    const G: [[f64; 3]; 4] = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]];
    let (cout, cin) = (op.cout, op.cin);
    let mut u = vec![vec![0f32; cout * cin]; 16];
    for (pair, g) in w.chunks_exact(9).take(cout * cin).enumerate() {
        for a in 0..4 {
            for b in 0..4 {
                let mut s = 0f64;
                for i in 0..3 {
                    for j in 0..3 {
                        s += G[a][i] * g[3 * i + j] as f64 * G[b][j];
                    }
                }
                u[4 * a + b][pair] = s as f32;
            }
        }
    }
    u.iter().flat_map(|u| super::skinny_gemm::pack_blocked(u, cout, cin, MR)).collect()
}

/// Floats between the ξ planes of `rows` rows of `n` tiles in the scratch: one cache line more
/// than they hold. `V_FLOATS / 16` is a multiple of 4 KiB, so without the line the 16 planes'
/// stores and loads for one tile would fall in the same L1 set.
fn v_stride(rows: usize, n: usize) -> usize {
    rows * n + 16
}

/// Scratch floats one thread needs: a chunk's `V` and one channel block's `M`.
fn per_thread(op: &Conv2d) -> usize {
    16 * (v_stride(op.cin, chunk_tiles(op)) + v_stride(MR, chunk_tiles(op)))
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
    let per = tiles.div_ceil(threads).div_ceil(NR) * NR;
    let nt = chunk_tiles(op);
    let out = OutPtr(y.as_mut_ptr());
    let work = |tid: usize, s: &mut [f32]| {
        let (v, m) = s.split_at_mut(16 * v_stride(op.cin, nt));
        let end = ((tid + 1) * per).min(tiles);
        for t0 in (tid * per..end).step_by(nt) {
            let t1 = (t0 + nt).min(end);
            // SAFETY: AVX-512F is present (asserted); the slices were checked above, and this
            // thread alone writes the outputs of tiles t0..t1.
            unsafe { chunk(op, x, packed, b, residual, out, t0, t1, v, m) };
        }
    };
    if threads == 1 {
        work(0, scratch);
    } else {
        use rayon::prelude::*;
        scratch[..threads * per_thread(op)].par_chunks_mut(per_thread(op)).enumerate().for_each(|(tid, s)| work(tid, s));
    }
}

/// Each row of tiles that `t0..t1` meets, as `(tile row, first column, last column + 1,
/// position in the chunk of the first column)`.
fn segments(tw: usize, t0: usize, t1: usize) -> impl Iterator<Item = (usize, usize, usize, usize)> {
    (t0 / tw..t1.div_ceil(tw)).map(move |i| {
        let (j0, j1) = (t0.saturating_sub(i * tw).min(tw), (t1 - i * tw).min(tw));
        (i, j0, j1, i * tw + j0 - t0)
    })
}

/// Lanes `lo..hi` of 32 (clamped), as a mask.
fn lanes(lo: isize, hi: isize) -> u32 {
    let (lo, hi) = (lo.clamp(0, 32) as u32, hi.clamp(0, 32) as u32);
    let upto = |n: u32| if n >= 32 { u32::MAX } else { (1u32 << n) - 1 };
    upto(hi) & !upto(lo)
}

/// Tiles `t0..t1`: input transform into `v`, then per block of output channels the 16 GEMMs into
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
    v: &mut [f32],
    m: &mut [f32],
) {
    use std::arch::x86_64::*;
    let (h, w, cin, cout) = (op.h, op.w, op.cin, op.cout);
    let (_, tw) = grid(op);
    let n = t1 - t0;
    let (vs, ms) = (v_stride(cin, n), v_stride(MR, n));
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    let vp = v.as_mut_ptr();

    // Input transform: V_ξ[ci][p] = (Bᵀ d B)_ξ of tile p's patch, rows 2i − 1 .. 2i + 2 and
    // columns 2j − 1 .. 2j + 2, zero outside the input; 16 tiles of a row at a time.
    for ci in 0..cin {
        let xc = x.as_ptr().wrapping_add(ci * h * w);
        for (i, j0, j1, p0) in segments(tw, t0, t1) {
            for j in (j0..j1).step_by(16) {
                let count = (j1 - j).min(16);
                let mut e = [[_mm512_setzero_ps(); 4]; 4];
                for (a, e) in e.iter_mut().enumerate() {
                    let row = (2 * i + a) as isize - 1;
                    if row < 0 || row >= h as isize {
                        continue;
                    }
                    let c0 = 2 * j as isize - 1;
                    let rp = xc.wrapping_offset(row * w as isize + c0);
                    // Columns c0 .. c0 + 32 and c0 + 2 .. c0 + 34, the lanes inside the row.
                    let (ma, mb) = (lanes(-c0, w as isize - c0), lanes(-c0 - 2, w as isize - c0 - 2));
                    // SAFETY: the masks enable only lanes inside row `row` of channel `ci`.
                    let (a0, a1, b0, b1) = unsafe {
                        (
                            _mm512_maskz_loadu_ps(ma as u16, rp),
                            _mm512_maskz_loadu_ps((ma >> 16) as u16, rp.wrapping_add(16)),
                            _mm512_maskz_loadu_ps(mb as u16, rp.wrapping_add(2)),
                            _mm512_maskz_loadu_ps((mb >> 16) as u16, rp.wrapping_add(18)),
                        )
                    };
                    let d0 = _mm512_permutex2var_ps(a0, even, a1);
                    let d1 = _mm512_permutex2var_ps(a0, odd, a1);
                    let d2 = _mm512_permutex2var_ps(b0, even, b1);
                    let d3 = _mm512_permutex2var_ps(b0, odd, b1);
                    *e = [_mm512_sub_ps(d0, d2), _mm512_add_ps(d1, d2), _mm512_sub_ps(d2, d1), _mm512_sub_ps(d1, d3)];
                }
                let keep = ((1u32 << count) - 1) as u16;
                let p = p0 + (j - j0);
                // The same down each column `c` of the patch: V_{4a + c} for a = 0..4.
                let cols: [[__m512; 4]; 4] = std::array::from_fn(|c| {
                    let (e0, e1, e2, e3) = (e[0][c], e[1][c], e[2][c], e[3][c]);
                    [_mm512_sub_ps(e0, e2), _mm512_add_ps(e1, e2), _mm512_sub_ps(e2, e1), _mm512_sub_ps(e1, e3)]
                });
                for (c, col) in cols.iter().enumerate() {
                    for (a, &val) in col.iter().enumerate() {
                        // SAFETY: position p + lane < n of row ξ·cin + ci of `v`.
                        unsafe { _mm512_mask_storeu_ps(vp.add((4 * a + c) * vs + ci * n + p), keep, val) };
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
    for (blk, co0) in (0..cout).step_by(MR).enumerate() {
        let rows = (cout - co0).min(MR);
        for xi in 0..16 {
            let u = packed[xi * blocked + blk * cin * MR..].as_ptr();
            for q in (0..n).step_by(NR) {
                // SAFETY: V_ξ is `cin` rows of `n` floats; M_ξ is `MR` rows of `n`; the tail mask
                // keeps the block inside both.
                unsafe {
                    conv2d_direct::gemm_block(vp.add(xi * vs), n, cin, q, n - q, u, rows, mp.add(xi * ms), n);
                }
            }
        }
        // Output transform: Y = Aᵀ M A per tile, plus bias and residual, into rows 2i and 2i + 1.
        for r in 0..rows {
            let co = co0 + r;
            let bias = _mm512_set1_ps(b[co]);
            for (i, j0, j1, p0) in segments(tw, t0, t1) {
                for j in (j0..j1).step_by(16) {
                    let p = p0 + (j - j0);
                    let keep = ((1u32 << (j1 - j).min(16)) - 1) as u16;
                    // SAFETY: positions p + lane < n of rows ξ·MR + r of `m`.
                    let mv: [__m512; 16] = std::array::from_fn(|xi| unsafe { _mm512_maskz_loadu_ps(keep, mp.add(xi * ms + r * n + p)) });
                    let t = |a: usize, bcol: usize| mv[4 * a + bcol];
                    let row0: [__m512; 4] = std::array::from_fn(|c| _mm512_add_ps(_mm512_add_ps(t(0, c), t(1, c)), t(2, c)));
                    let row1: [__m512; 4] = std::array::from_fn(|c| _mm512_sub_ps(_mm512_sub_ps(t(1, c), t(2, c)), t(3, c)));
                    for (dy, tr) in [row0, row1].iter().enumerate() {
                        let oy = 2 * i + dy;
                        if oy >= op.oh {
                            continue;
                        }
                        let y0 = _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(tr[0], tr[1]), tr[2]), bias);
                        let y1 = _mm512_add_ps(_mm512_sub_ps(_mm512_sub_ps(tr[1], tr[2]), tr[3]), bias);
                        // Columns 2j, 2j + 1, …: the two outputs of each tile side by side.
                        let (mut z0, mut z1) = (_mm512_permutex2var_ps(y0, lo, y1), _mm512_permutex2var_ps(y0, hi, y1));
                        let at = co * plane + oy * op.ow + 2 * j;
                        let cols = lanes(0, (2 * (j1 - j).min(16)).min(op.ow - 2 * j) as isize);
                        let (k0, k1) = (cols as u16, (cols >> 16) as u16);
                        if let Some(res) = residual {
                            let rp = res.as_ptr().wrapping_add(at);
                            // SAFETY: the masks keep the lanes inside row oy of channel co.
                            unsafe {
                                z0 = _mm512_add_ps(z0, _mm512_maskz_loadu_ps(k0, rp));
                                z1 = _mm512_add_ps(z1, _mm512_maskz_loadu_ps(k1, rp.wrapping_add(16)));
                            }
                        }
                        if relu {
                            z0 = _mm512_max_ps(z0, _mm512_setzero_ps());
                            z1 = _mm512_max_ps(z1, _mm512_setzero_ps());
                        }
                        let yp = out.0.wrapping_add(at);
                        // SAFETY: as above; these tiles' outputs belong to this thread.
                        unsafe {
                            _mm512_mask_storeu_ps(yp, k0, z0);
                            _mm512_mask_storeu_ps(yp.wrapping_add(16), k1, z1);
                        }
                    }
                }
            }
        }
    }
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
    _: &mut [f32],
    _: &mut [f32],
) {
    unreachable!("winograd conv2d is x86-64 only")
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
        for threads in [1, 2] {
            let mut y = vec![f32::NAN; cout * h * w];
            let mut s = vec![f32::NAN; scratch_len(&op, threads)];
            conv2d(&op, &x, &packed, &b, r.as_deref(), &mut y, &mut s, threads);
            let max_err = y.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            // Unit-variance inputs and weights: sums of 9·cin terms of size ≈ 1, so |y| ≈ 3√cin;
            // f32 rounding of the transforms and the 16-term sums stays below 1e-5 of that.
            let tol = 3e-6 * (9.0 * cin as f32).sqrt() * 4.0;
            assert!(max_err < tol, "{cin}->{cout} {h}x{w} {act:?} res {with_res} threads {threads}: max err {max_err} (tolerance {tol})");
        }
    }

    #[test]
    fn winograd_matches_direct_reference_on_odd_shapes() {
        if !conv2d_direct::available() {
            eprintln!("no AVX-512F: the Winograd path is not tested on this CPU");
            return;
        }
        // Odd sizes (a tile half off the grid), rows of tiles that straddle the 16-tile vectors
        // and the chunks, every channel-block height, residual and ReLU.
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
