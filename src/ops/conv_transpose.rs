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
    y[..op.cout * plane].par_chunks_mut(plane).enumerate().for_each(|(co, out)| {
        act::bias_act(Act::None, out, add.map(|a| &a[co * plane..][..plane]), b[co], None);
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
        // 5x7 → 10x13: output_padding (1, 0) of a k3 s2 p1 transposed conv.
        let op = ConvTranspose2d {
            input: 0,
            output: 1,
            weight: 0,
            bias: 1,
            add: None,
            cin: 4,
            cout: 3,
            h: 5,
            w: 7,
            oh: 10,
            ow: 13,
            k: 3,
            stride: 2,
            pad: 1,
        };
        let x = init_normals(1, "x", 4 * 35);
        let w = init_normals(2, "w", 4 * 3 * 9);
        let b = init_normals(3, "b", 3);
        let want = reference_2d(&op, &x, &w, &b);
        let mut y = vec![0f32; 3 * 130];
        let mut s = vec![0f32; scratch_len_2d(&op)];
        conv_transpose2d(&op, &x, &w, &b, None, &mut y, &mut s, 2);
        for (a, b) in y.iter().zip(&want) {
            assert!((*a as f64 - b).abs() < 1e-5);
        }
    }
}
