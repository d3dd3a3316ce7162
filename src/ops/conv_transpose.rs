//! Transposed convolutions on the CPU: `col = Wᵀ · x` by GEMM, then a col2im scatter.

use rayon::prelude::*;

use super::act;
use super::gemm::{sgemm, View};
use crate::plan::{Act, ConvTranspose1d, ConvTranspose2d};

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

/// Scratch floats for [`conv_transpose1d`] with `rows` rows.
pub fn scratch_len_1d(op: &ConvTranspose1d, rows: usize) -> usize {
    rows * op.t_in * (op.cin + op.cout * op.k)
}

/// `y = conv_transpose(x, w) + b` over rows; `x [R, cin, t_in]`, `w [cin, cout, k]`, `y [R, cout, t_out]`.
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose1d(
    op: &ConvTranspose1d,
    rows: usize,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    y: &mut [f32],
    scratch: &mut [f32],
    threads: usize,
) {
    let n = rows * op.t_in;
    let ck = op.cout * op.k;
    let (packed, col) = scratch.split_at_mut(op.cin * n);
    // [R, cin, t] → [cin, R·t] so one GEMM covers every row.
    for r in 0..rows {
        for ci in 0..op.cin {
            packed[ci * n + r * op.t_in..][..op.t_in].copy_from_slice(&x[(r * op.cin + ci) * op.t_in..][..op.t_in]);
        }
    }
    let col = &mut col[..ck * n];
    sgemm(ck, n, op.cin, View::transposed(w, ck), View::row_major(packed, n), col, n, 1, false, threads);
    for r in 0..rows {
        for co in 0..op.cout {
            let out = &mut y[(r * op.cout + co) * op.t_out..][..op.t_out];
            out.fill(b[co]);
            for kk in 0..op.k {
                let src = &col[(co * op.k + kk) * n + r * op.t_in..][..op.t_in];
                for (ti, &v) in src.iter().enumerate() {
                    let to = (ti * op.stride + kk) as isize - op.pad as isize;
                    if to >= 0 && (to as usize) < op.t_out {
                        out[to as usize] += v;
                    }
                }
            }
        }
    }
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

    #[test]
    fn conv_transpose1d_matches_scatter_reference_for_each_row() {
        let op = ConvTranspose1d { input: 0, output: 1, weight: 0, bias: 1, cin: 5, cout: 3, t_in: 4, t_out: 8, k: 4, stride: 2, pad: 1 };
        let rows = 3;
        let x = init_normals(1, "x", rows * 5 * 4);
        let w = init_normals(2, "w", 5 * 3 * 4);
        let b = init_normals(3, "b", 3);
        let mut y = vec![0f32; rows * 3 * 8];
        let mut s = vec![0f32; scratch_len_1d(&op, rows)];
        conv_transpose1d(&op, rows, &x, &w, &b, &mut y, &mut s, 1);
        for r in 0..rows {
            for co in 0..3 {
                for to in 0..8 {
                    let mut want = b[co] as f64;
                    for ci in 0..5 {
                        for ti in 0..4 {
                            let kk = to as isize + 1 - 2 * ti as isize;
                            if (0..4).contains(&kk) {
                                want += w[(ci * 3 + co) * 4 + kk as usize] as f64 * x[(r * 5 + ci) * 4 + ti] as f64;
                            }
                        }
                    }
                    assert!((y[(r * 3 + co) * 8 + to] as f64 - want).abs() < 1e-5);
                }
            }
        }
    }
}
