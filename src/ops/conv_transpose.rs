//! The encoder's transposed 2-D convolutions on the CPU: `col = Wᵀ · x` by GEMM, then a col2im
//! scatter (the denoiser's 1-D ones are in [`super::conv1d`]).

use rayon::prelude::*;

use super::act;
use super::gemm::{sgemm, View};
use crate::plan::{Act, ConvTranspose2d};

/// Scratch floats for [`conv_transpose2d`].
pub fn scratch_len_2d(op: &ConvTranspose2d) -> usize {
    op.cout * op.k * op.k * op.h * op.w
}

/// `y = conv_transpose(x, w) + b + add`; `x [cin, h, w]`, `w [cin, cout, k, k]`, `y [cout, oh, ow]`.
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2d(
    op: &ConvTranspose2d,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    add: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [f32],
    threads: usize,
) {
    let (k, hw) = (op.k, op.h * op.w);
    let ck = op.cout * k * k;
    let col = &mut scratch[..ck * hw];
    sgemm(ck, hw, op.cin, View::transposed(w, ck), View::row_major(x, hw), col, hw, 1, false, threads);
    let col = &*col;
    let plane = op.oh * op.ow;
    let s = op.stride;
    // Input index range `[lo, hi)` whose output `i·s + tap − pad` lands in `[0, len)`.
    let range = |tap: usize, n_in: usize, len: usize| {
        let lo = op.pad.saturating_sub(tap).div_ceil(s).min(n_in);
        let hi = (len + op.pad).saturating_sub(tap).div_ceil(s).clamp(lo, n_in);
        (lo, hi)
    };
    let pairs = op.k == 3 && s == 2 && op.pad == 1 && super::skinny_gemm::available();
    y[..op.cout * plane].par_chunks_mut(plane).enumerate().for_each(|(co, out)| {
        // The scatter adds into `out`: it starts as the bias, plus the lateral map if there is one
        // (never what the buffer held before).
        match add {
            Some(a) => act::bias_act(Act::None, out, Some(&a[co * plane..][..plane]), b[co], None),
            None => out.fill(b[co]),
        }
        if pairs {
            let taps: [&[f32]; 9] = std::array::from_fn(|t| &col[(co * 9 + t) * hw..][..hw]);
            for ky in 0..3 {
                let (y_lo, y_hi) = range(ky, op.h, op.oh);
                for iy in y_lo..y_hi {
                    let row = &mut out[(2 * iy + ky - 1) * op.ow..][..op.ow];
                    let tap = |kx: usize| &taps[3 * ky + kx][iy * op.w..][..op.w];
                    // SAFETY: AVX-512F is present (checked above).
                    unsafe { add_pairs(row, tap(1), tap(2), tap(0)) };
                }
            }
            return;
        }
        for ky in 0..k {
            let (y_lo, y_hi) = range(ky, op.h, op.oh);
            for kx in 0..k {
                let (x_lo, x_hi) = range(kx, op.w, op.ow);
                let src = &col[((co * k + ky) * k + kx) * hw..][..hw];
                for iy in y_lo..y_hi {
                    let row = &mut out[(iy * s + ky - op.pad) * op.ow..][..op.ow];
                    let src = &src[iy * op.w..][..op.w];
                    for ix in x_lo..x_hi {
                        row[ix * s + kx - op.pad] += src[ix];
                    }
                }
            }
        }
    });
}

/// One output row of a k3 s2 p1 transposed conv from one input row's three column taps: column
/// `2i` gets `centre[i]` (kx = 1), column `2i + 1` gets `right[i] + left[i + 1]` (kx = 2 from
/// input column i, kx = 0 from i + 1). Sixteen input columns at a time, interleaved by two
/// permutes (the scalar scatter, one column in two, did not vectorise).
///
/// # Safety
/// AVX-512F must be present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn add_pairs(row: &mut [f32], centre: &[f32], right: &[f32], left: &[f32]) {
    use std::arch::x86_64::*;
    let w = centre.len();
    assert!(right.len() == w && left.len() == w && row.len() <= 2 * w);
    let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    let lanes = |n: usize| if n >= 16 { u16::MAX } else { ((1u32 << n) - 1) as u16 };
    for i in (0..w).step_by(16) {
        let (m, m_left) = (lanes(w - i), lanes(w - i - 1));
        // SAFETY: the masks keep every load inside its slice (`left` is read from i + 1), and
        // the stores inside `row`.
        unsafe {
            let even = _mm512_maskz_loadu_ps(m, centre.as_ptr().add(i));
            let odd =
                _mm512_add_ps(_mm512_maskz_loadu_ps(m, right.as_ptr().add(i)), _mm512_maskz_loadu_ps(m_left, left.as_ptr().add(i + 1)));
            let at = 2 * i;
            for (k, idx) in [lo, hi].into_iter().enumerate() {
                let start = at + 16 * k;
                if start >= row.len() {
                    break;
                }
                let keep = lanes(row.len() - start);
                let dst = row.as_mut_ptr().add(start);
                let sum = _mm512_add_ps(_mm512_maskz_loadu_ps(keep, dst), _mm512_permutex2var_ps(even, idx, odd));
                _mm512_mask_storeu_ps(dst, keep, sum);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn add_pairs(_: &mut [f32], _: &[f32], _: &[f32], _: &[f32]) {
    unreachable!("the AVX-512 scatter is x86-64 only")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::init_normals;

    /// Scatter form straight from the definition, in f64.
    fn reference_2d(op: &ConvTranspose2d, x: &[f32], w: &[f32], b: &[f32]) -> Vec<f64> {
        let mut y: Vec<f64> = (0..op.cout * op.oh * op.ow).map(|i| b[i / (op.oh * op.ow)] as f64).collect();
        for ci in 0..op.cin {
            for iy in 0..op.h {
                for ix in 0..op.w {
                    for co in 0..op.cout {
                        for ky in 0..op.k {
                            for kx in 0..op.k {
                                let oy = (iy * op.stride + ky) as isize - op.pad as isize;
                                let ox = (ix * op.stride + kx) as isize - op.pad as isize;
                                if oy >= 0 && ox >= 0 && (oy as usize) < op.oh && (ox as usize) < op.ow {
                                    y[(co * op.oh + oy as usize) * op.ow + ox as usize] +=
                                        w[((ci * op.cout + co) * op.k + ky) * op.k + kx] as f64 * x[(ci * op.h + iy) * op.w + ix] as f64;
                                }
                            }
                        }
                    }
                }
            }
        }
        y
    }

    #[test]
    fn conv_transpose2d_matches_scatter_reference_with_output_padding() {
        // k3 s2 p1 with output_padding (1, 0), (0, 1) and (1, 1); rows of less than one vector
        // and of several (37 and 50 input columns), and a k2 s2 p0 conv for the generic scatter.
        for (h, w, oh, ow, k, pad) in [(5, 7, 10, 13, 3, 1), (9, 37, 17, 74, 3, 1), (4, 50, 8, 100, 3, 1), (3, 5, 6, 10, 2, 0)] {
            let (cin, cout) = (4, 3);
            let op = ConvTranspose2d { input: 0, output: 1, weight: 0, bias: 1, add: None, cin, cout, h, w, oh, ow, k, stride: 2, pad };
            let x = init_normals(1, "x", cin * h * w);
            let wt = init_normals(2, "w", cin * cout * k * k);
            let b = init_normals(3, "b", cout);
            let want = reference_2d(&op, &x, &wt, &b);
            let mut y = vec![f32::NAN; cout * oh * ow];
            let mut s = vec![0f32; scratch_len_2d(&op)];
            conv_transpose2d(&op, &x, &wt, &b, None, &mut y, &mut s, 2);
            let err = crate::ops::worst(y.iter().zip(&want).map(|(a, b)| (*a as f64 - b).abs()));
            assert!(err < 1e-5, "{h}×{w} → {oh}×{ow} k{k}: max error {err}");
        }
    }
}
