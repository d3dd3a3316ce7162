//! 2-D convolution on the CPU: column tiles of im2col + GEMM, epilogue fused per tile.

use rayon::prelude::*;

use super::gemm::{sgemm, View};
use super::{act, conv2d_direct, conv2d_winograd};
use crate::plan::Conv2d;

/// im2col tiles hold at most this many floats (≈ 512 KiB, an L2's worth).
const TILE_FLOATS: usize = 128 * 1024;

/// A raw output pointer shared by threads that write disjoint elements.
#[derive(Clone, Copy)]
pub(super) struct OutPtr(pub(super) *mut f32);
// SAFETY: every user writes a disjoint set of indices (its own tiles' columns).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// # Safety
    /// `at..at + len` must be in bounds, and no other thread may access it while the slice lives.
    #[allow(clippy::mut_from_ref)]
    pub(super) unsafe fn slice(&self, at: usize, len: usize) -> &mut [f32] {
        unsafe { std::slice::from_raw_parts_mut(self.0.add(at), len) }
    }
}

fn is_pointwise(op: &Conv2d) -> bool {
    op.k == 1 && op.stride == 1 && op.pad == 0
}

fn tile_cols(op: &Conv2d) -> usize {
    let kk = op.cin * op.k * op.k;
    (TILE_FLOATS / kk).clamp(64, 4096).min(op.oh * op.ow)
}

/// im2col floats of one tile (none for a pointwise conv: the GEMM reads `x` in place).
fn col_len(op: &Conv2d) -> usize {
    if is_pointwise(op) {
        0
    } else {
        tile_cols(op) * op.cin * op.k * op.k
    }
}

/// Scratch floats [`conv2d`] needs with `threads` workers (any path).
pub fn scratch_len(op: &Conv2d, threads: usize) -> usize {
    let winograd = if conv2d_winograd::eligible(op) { conv2d_winograd::scratch_len(op, threads) } else { 0 };
    (threads * (col_len(op) + tile_cols(op) * op.cout)).max(conv2d_direct::scratch_len(op, threads)).max(winograd)
}

/// How the CPU runs the encoder's 3×3 stride-1 convolutions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ConvAlgorithm {
    /// Winograd F(4×4, 3×3) ([`conv2d_winograd`]): a quarter of the multiply-adds, the sum
    /// changed by rounding (up to ≈ 2e-5 of the outputs' typical magnitude).
    #[default]
    Winograd,
    /// The direct kernel ([`conv2d_direct`]): the sum in the order the kernel reduces it.
    Direct,
}

impl std::str::FromStr for ConvAlgorithm {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "winograd" => Ok(ConvAlgorithm::Winograd),
            "direct" => Ok(ConvAlgorithm::Direct),
            other => Err(format!("expected winograd or direct, got `{other}`")),
        }
    }
}

impl std::fmt::Display for ConvAlgorithm {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(match self {
            ConvAlgorithm::Winograd => "winograd",
            ConvAlgorithm::Direct => "direct",
        })
    }
}

/// Whether this CPU runs the AVX-512 kernels [`pack`] packs for (otherwise every convolution runs
/// im2col tiles and the `gemm` crate, whatever the [`ConvAlgorithm`]).
pub fn has_packed_kernels() -> bool {
    conv2d_direct::available()
}

/// A convolution's weights packed at load for one AVX-512 kernel.
#[derive(Clone, Debug)]
pub struct Packed {
    /// The kernel the layout is for: [`ConvAlgorithm::Winograd`] only for an op
    /// [`conv2d_winograd::eligible`] takes, [`ConvAlgorithm::Direct`] for any op with a
    /// [`conv2d_direct::route`].
    pub algorithm: ConvAlgorithm,
    pub weights: Vec<f32>,
}

/// `op`'s weights `w [cout, cin, k, k]` packed for the AVX-512 kernel that runs it: Winograd for
/// the 3×3 stride-1 convolutions it takes when `algorithm` asks for it, the direct kernel for the
/// other routed ones; `None` where neither applies (no AVX-512F, or an op no kernel takes), and
/// [`conv2d`] then runs im2col tiles and the `gemm` crate.
pub fn pack(op: &Conv2d, w: &[f32], algorithm: ConvAlgorithm) -> Option<Packed> {
    if !has_packed_kernels() {
        None
    } else if algorithm == ConvAlgorithm::Winograd && conv2d_winograd::eligible(op) {
        Some(Packed { algorithm, weights: conv2d_winograd::pack(op, w) })
    } else {
        conv2d_direct::route(op).map(|_| Packed { algorithm: ConvAlgorithm::Direct, weights: conv2d_direct::pack(op, w) })
    }
}

/// `y = act(conv(x, w) + b + residual)`; `x [cin, h, w]`, `w [cout, cin, k, k]`, `y [cout, oh, ow]`.
///
/// With `packed` (the weights as [`pack`] returns them) it runs the kernel they are packed for;
/// otherwise im2col tiles and the `gemm` crate.
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    op: &Conv2d,
    x: &[f32],
    w: &[f32],
    packed: Option<&Packed>,
    b: &[f32],
    residual: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [f32],
    threads: usize,
) {
    if let Some(p) = packed {
        let kernel = match p.algorithm {
            ConvAlgorithm::Winograd => conv2d_winograd::conv2d,
            ConvAlgorithm::Direct => conv2d_direct::conv2d,
        };
        return kernel(op, x, &p.weights, b, residual, y, scratch, threads);
    }
    let p_all = op.oh * op.ow;
    let kk = op.cin * op.k * op.k;
    let tn = tile_cols(op);
    let n_tiles = p_all.div_ceil(tn);
    let per_thread = col_len(op) + tn * op.cout;
    let out = OutPtr(y.as_mut_ptr());
    assert!(y.len() >= op.cout * p_all && scratch.len() >= threads * per_thread);
    // Each worker owns every `threads`-th tile of output columns: GEMM into its tile buffer
    // (single-threaded, on im2col columns or, for a pointwise conv, straight on `x`), then the
    // fused epilogue into `y` while the tile is in cache.
    scratch[..threads * per_thread].par_chunks_mut(per_thread).enumerate().for_each(|(tid, s)| {
        let (col, tile_out) = s.split_at_mut(col_len(op));
        for tile in (tid..n_tiles).step_by(threads) {
            let p0 = tile * tn;
            let n = tn.min(p_all - p0);
            let cols = if is_pointwise(op) {
                View { data: &x[p0..], rs: p_all, cs: 1 }
            } else {
                im2col(op, x, p0, n, &mut col[..kk * n]);
                View::row_major(col, n)
            };
            sgemm(op.cout, n, kk, View::row_major(w, kk), cols, tile_out, n, 1, false, 1);
            for co in 0..op.cout {
                let at = co * p_all + p0;
                // SAFETY: `at..at + n` are this tile's columns of channel `co`: inside `y` by the
                // assert above, and no other thread touches them while this slice lives.
                let dst = unsafe { out.slice(at, n) };
                act::bias_act(op.act, dst, Some(&tile_out[co * n..][..n]), b[co], residual.map(|r| &r[at..at + n]));
            }
        }
    });
}

/// Columns `p0..p0 + n` of the im2col matrix `[cin·k·k, oh·ow]`, row-major with row length `n`.
/// Walks the tile one output-row segment at a time, so stride-1 rows are slice copies.
fn im2col(op: &Conv2d, x: &[f32], p0: usize, n: usize, col: &mut [f32]) {
    let (k, s, pad) = (op.k, op.stride, op.pad);
    for ci in 0..op.cin {
        let plane = &x[ci * op.h * op.w..(ci + 1) * op.h * op.w];
        for ky in 0..k {
            for kx in 0..k {
                let row = &mut col[((ci * k + ky) * k + kx) * n..][..n];
                let (mut p, mut off) = (p0, 0);
                while off < n {
                    let (oy, ox0) = (p / op.ow, p % op.ow);
                    let len = (op.ow - ox0).min(n - off);
                    let dst = &mut row[off..off + len];
                    let iy = (oy * s + ky).wrapping_sub(pad);
                    if iy >= op.h {
                        dst.fill(0.0);
                    } else {
                        let src = &plane[iy * op.w..(iy + 1) * op.w];
                        if s == 1 {
                            // Column ox reads ox + shift: one copy between two zero runs.
                            let shift = kx as isize - pad as isize;
                            let lo = (-shift - ox0 as isize).clamp(0, len as isize) as usize;
                            let hi = (op.w as isize - shift - ox0 as isize).clamp(lo as isize, len as isize) as usize;
                            let start = (ox0 + lo) as isize + shift;
                            dst[..lo].fill(0.0);
                            dst[lo..hi].copy_from_slice(&src[start as usize..start as usize + hi - lo]);
                            dst[hi..].fill(0.0);
                        } else {
                            // Column ox reads ox·s + kx − pad, inside the row for ox in [lo, hi).
                            let lo = pad.saturating_sub(kx).div_ceil(s).clamp(ox0, ox0 + len) - ox0;
                            let hi = (op.w + pad).saturating_sub(kx).div_ceil(s).clamp(ox0 + lo, ox0 + len) - ox0;
                            dst[..lo].fill(0.0);
                            dst[hi..].fill(0.0);
                            for (j, d) in dst[lo..hi].iter_mut().enumerate() {
                                *d = src[(ox0 + lo + j) * s + kx - pad];
                            }
                        }
                    }
                    off += len;
                    p += len;
                }
            }
        }
    }
}

/// Direct convolution in f64: the reference for tests.
pub fn reference(op: &Conv2d, x: &[f32], w: &[f32], b: &[f32], residual: Option<&[f32]>) -> Vec<f32> {
    let mut y = vec![0f32; op.cout * op.oh * op.ow];
    for co in 0..op.cout {
        for oy in 0..op.oh {
            for ox in 0..op.ow {
                let mut acc = b[co] as f64;
                for ci in 0..op.cin {
                    for ky in 0..op.k {
                        for kx in 0..op.k {
                            let iy = (oy * op.stride + ky) as isize - op.pad as isize;
                            let ix = (ox * op.stride + kx) as isize - op.pad as isize;
                            if iy >= 0 && ix >= 0 && (iy as usize) < op.h && (ix as usize) < op.w {
                                acc += w[((co * op.cin + ci) * op.k + ky) * op.k + kx] as f64
                                    * x[(ci * op.h + iy as usize) * op.w + ix as usize] as f64;
                            }
                        }
                    }
                }
                let idx = (co * op.oh + oy) * op.ow + ox;
                acc += residual.map_or(0.0, |r| r[idx] as f64);
                y[idx] = act::apply(op.act, acc as f32);
            }
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::Act;
    use crate::rng::init_normals;

    #[allow(clippy::too_many_arguments)]
    fn case(cin: usize, cout: usize, h: usize, w: usize, k: usize, stride: usize, act: Act, with_res: bool) {
        let pad = k / 2;
        let (oh, ow) = ((h + 2 * pad - k) / stride + 1, (w + 2 * pad - k) / stride + 1);
        let op = Conv2d { input: 0, output: 1, weight: 0, bias: 1, residual: None, cin, cout, h, w, oh, ow, k, stride, pad, act };
        let x = init_normals(1, "x", cin * h * w);
        let wt = init_normals(2, "w", cout * cin * k * k);
        let b = init_normals(3, "b", cout);
        let r = with_res.then(|| init_normals(4, "r", cout * oh * ow));
        let want = reference(&op, &x, &wt, &b, r.as_deref());
        // Both algorithms (the same direct kernel twice where Winograd does not take the op).
        let mut paths = vec![("im2col + gemm".to_string(), None)];
        if crate::ops::avx512_testable("the direct and Winograd conv2d paths are") {
            for algorithm in [ConvAlgorithm::Winograd, ConvAlgorithm::Direct] {
                let packed = pack(&op, &wt, algorithm);
                let expect = if conv2d_winograd::eligible(&op) { algorithm } else { ConvAlgorithm::Direct };
                assert_eq!(packed.as_ref().map(|p| p.algorithm), Some(expect), "k{k} s{stride}: packed for the wrong kernel");
                paths.push((expect.to_string(), packed));
            }
        }
        for (path, packed) in paths {
            for threads in [1, 2] {
                let mut y = vec![f32::NAN; cout * oh * ow];
                let mut s = vec![0f32; scratch_len(&op, threads)];
                conv2d(&op, &x, &wt, packed.as_ref(), &b, r.as_deref(), &mut y, &mut s, threads);
                let max_err = crate::ops::worst(y.iter().zip(&want).map(|(a, b)| (a - b).abs() as f64)) as f32;
                // f32 accumulation against an f64 reference over ≤ 9·cin terms of unit size;
                // Winograd's transforms add their own rounding (`conv2d_winograd::tolerance`).
                let tol = if path == "winograd" { conv2d_winograd::tolerance(cin) } else { 1e-4 };
                assert!(
                    max_err < tol,
                    "{path}: k{k} s{stride} {cin}->{cout} {h}x{w} threads {threads}: max err {max_err} (tolerance {tol})"
                );
            }
        }
    }

    #[test]
    fn conv2d_matches_direct_reference_on_odd_shapes() {
        case(3, 5, 7, 9, 3, 1, Act::Relu, false);
        case(4, 6, 9, 7, 3, 2, Act::None, true);
        case(5, 3, 11, 5, 1, 2, Act::None, false);
        case(6, 7, 5, 13, 1, 1, Act::Relu, true);
        case(1, 8, 6, 10, 3, 2, Act::Sigmoid, false);
        // Enough columns for several tiles (and direct chunks) per thread.
        case(40, 9, 33, 71, 3, 1, Act::Relu, true);
        // Every register-block height (cout mod 12), stride-2 convs on odd sizes, and
        // the activations the direct kernel applies after its store.
        case(7, 25, 19, 23, 3, 1, Act::None, true);
        case(3, 13, 8, 8, 3, 1, Act::Mish, false);
        case(2, 30, 70, 90, 3, 2, Act::Relu, true);
        case(9, 14, 40, 60, 1, 2, Act::Sigmoid, false);
        case(33, 23, 17, 19, 1, 1, Act::Relu, true);
        // 1×1 blocks of whole lanes with 8 and 4 channels left (12 + 8, 12 + 4), direct and
        // through the polyphase copy.
        case(24, 20, 9, 50, 1, 1, Act::Relu, true);
        case(10, 16, 8, 40, 1, 2, Act::None, false);
        // Stride 2 over several polyphase bands per thread (odd sizes: zero-filled phases).
        case(64, 13, 99, 41, 3, 2, Act::Relu, true);
        case(300, 5, 99, 41, 1, 2, Act::None, true);
    }
}
