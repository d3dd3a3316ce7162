//! 1-D convolution over `[R, C, T]` on the CPU, with the ResBlock epilogue fused:
//! bias → GroupNorm + Mish → FiLM bias → residual.

use super::act::mish_slice;
use super::gemm::{sgemm, View};
use super::skinny_gemm;
use crate::plan::Conv1d;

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
    pub a: &'a [f32],
    pub b: Option<&'a [f32]>,
    pub residual: Option<&'a [f32]>,
    pub film: Option<Film<'a>>,
}

/// Parameters: weight, bias and, with GroupNorm, gamma and beta.
pub struct Conv1dParams<'a> {
    pub weight: &'a [f32],
    /// The weight packed for the skinny GEMM ([`skinny_gemm::pack`]) when the CPU runs it;
    /// `None` uses the general GEMM on `weight`.
    pub weight_packed: Option<&'a [f32]>,
    pub bias: &'a [f32],
    pub gn: Option<(&'a [f32], &'a [f32])>,
}

/// Scratch floats for [`conv1d`] with `rows` rows.
pub fn scratch_len(op: &Conv1d, rows: usize) -> usize {
    let n = rows * op.t_out;
    n * ((op.cin_a + op.cin_b) * op.k + op.cout)
}

/// `y = epilogue(W · im2col(x))` for all `rows` at once: one GEMM with `n = rows·t_out`
/// columns, written transposed (`[n, cout]`), then the epilogue row by row.
pub fn conv1d(op: &Conv1d, rows: usize, inp: &Conv1dInputs, p: &Conv1dParams, y: &mut [f32], scratch: &mut [f32]) {
    assert!(y.len() >= rows * op.cout * op.t_out, "conv1d: output too small");
    // SAFETY: `y` holds every row's `[cout, t_out]` block (asserted) and is borrowed mutably.
    unsafe { conv1d_channels(op, rows, inp, p, 0..op.cout, y.as_mut_ptr(), scratch) }
}

/// Where output channels split between two threads that share an op ([`conv1d_channels`]):
/// at a multiple of the skinny GEMM's 64-channel block (and so of a GroupNorm group, which the
/// epilogue needs whole), or nowhere (`cout`) when no such point exists.
pub fn channel_split(op: &Conv1d) -> usize {
    let mid = (op.cout / 2).next_multiple_of(skinny_gemm::BLOCK);
    let per_group = op.gn_mish.as_ref().map_or(1, |gn| op.cout / gn.groups);
    if mid < op.cout && mid.is_multiple_of(per_group) {
        mid
    } else {
        op.cout
    }
}

/// Output channels `ch` (of every row) of [`conv1d`]; `ch` starts at 0 or at
/// [`channel_split`], so two threads can each run one half of an op.
///
/// # Safety
/// `y` must point to `rows` blocks of `[cout, t_out]` floats, and no other thread may access
/// channels `ch` of any row while this runs.
pub unsafe fn conv1d_channels(
    op: &Conv1d,
    rows: usize,
    inp: &Conv1dInputs,
    p: &Conv1dParams,
    ch: std::ops::Range<usize>,
    y: *mut f32,
    scratch: &mut [f32],
) {
    assert!(ch.start == 0 || ch.start == channel_split(op), "conv1d: channels must start at 0 or at the split");
    assert!(ch.start <= ch.end && ch.end <= op.cout);
    let kk = (op.cin_a + op.cin_b) * op.k;
    let n = rows * op.t_out;
    let m = ch.len();
    let (col, out) = scratch.split_at_mut(kk * n);
    let col = &mut col[..kk * n];
    im2col(op, rows, inp.a, inp.b, col);
    let out = &mut out[..m * n];
    match p.weight_packed {
        Some(wt) => skinny_gemm::gemm_wt(m, n, kk, &wt[ch.start * kk..], col, out),
        None => sgemm(m, n, kk, View::row_major(&p.weight[ch.start * kk..], kk), View::row_major(col, n), out, 1, m, false, 1),
    }
    let t = op.t_out;
    for r in 0..rows {
        // SAFETY: channels `ch` of row `r`, inside `y` and this thread's alone (the contract).
        let dst = unsafe { std::slice::from_raw_parts_mut(y.add((r * op.cout + ch.start) * t), m * t) };
        epilogue(op, inp, p, out, ch.clone(), r, dst);
    }
}

/// Row `r`'s channels `ch` (`dst`, `[ch.len(), t]`) from the GEMM result `out [n, ch.len()]`, one
/// GroupNorm group (or, without GroupNorm, all of `ch`) at a time over its contiguous
/// `[channels, t]` block: bias; then GroupNorm (statistics in f64, two passes) and Mish,
/// vectorised; then FiLM bias and residual.
fn epilogue(op: &Conv1d, inp: &Conv1dInputs, p: &Conv1dParams, out: &[f32], ch: std::ops::Range<usize>, r: usize, dst: &mut [f32]) {
    let t = op.t_out;
    let m = ch.len();
    let group = match (&op.gn_mish, p.gn) {
        (Some(gn), Some(gb)) => Some((gn.eps as f64, gb)),
        _ => None,
    };
    let per_group = op.gn_mish.as_ref().map_or(m.max(1), |gn| op.cout / gn.groups);
    for (g, block) in dst.chunks_mut(per_group * t).enumerate() {
        let c0 = ch.start + g * per_group;
        for (i, d) in block.chunks_mut(t).enumerate() {
            let (co, b) = (c0 + i, p.bias[c0 + i]);
            d.iter_mut().enumerate().for_each(|(to, d)| *d = out[(r * t + to) * m + co - ch.start] + b);
        }
        if let Some((eps, (gamma, beta))) = group {
            let len = block.len() as f64;
            let mean = block.iter().map(|&v| v as f64).sum::<f64>() / len;
            let var = block.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / len;
            let inv = 1.0 / (var + eps).sqrt();
            for (i, d) in block.chunks_mut(t).enumerate() {
                let (gm, bt) = (gamma[c0 + i], beta[c0 + i]);
                d.iter_mut().for_each(|v| *v = (((*v as f64 - mean) * inv) as f32) * gm + bt);
            }
            mish_slice(block);
        }
        if let (Some(off), Some(f)) = (op.film, inp.film) {
            let scene = &f.cond[((f.first_row + r) / f.samples_per_scene) * f.width + off..];
            for (i, d) in block.chunks_mut(t).enumerate() {
                let add = f.t_row[off + c0 + i] + scene[c0 + i];
                d.iter_mut().for_each(|v| *v += add);
            }
        }
        if let Some(res) = inp.residual {
            let res = &res[(r * op.cout + c0) * t..][..block.len()];
            block.iter_mut().zip(res).for_each(|(v, &x)| *v += x);
        }
    }
}

/// im2col for a "same" convolution (stride 1, `k = 2·pad + 1`, `t_out = t_in = T`), the
/// U-Net's blocks: each input row is padded once in a small array, and every tap is then a
/// fixed-size copy of `T` floats (the general loop's per-segment bookkeeping costs as much as
/// the GEMM at T = 2).
fn im2col_same<const T: usize>(op: &Conv1d, rows: usize, a: &[f32], b: Option<&[f32]>, col: &mut [f32]) {
    let (n, k, pad) = (rows * T, op.k, op.pad);
    let cin = op.cin_a + op.cin_b;
    let mut xp = [0f32; 32];
    assert!(T + 2 * pad <= xp.len(), "im2col_same: padded row too long");
    for r in 0..rows {
        for ci in 0..cin {
            let src = if ci < op.cin_a {
                &a[(r * op.cin_a + ci) * T..][..T]
            } else {
                &b.expect("concat input")[(r * op.cin_b + ci - op.cin_a) * T..][..T]
            };
            xp[pad..pad + T].copy_from_slice(src);
            for j in 0..k {
                col[(ci * k + j) * n + r * T..][..T].copy_from_slice(&xp[j..j + T]);
            }
        }
    }
}

/// im2col over every row: `col[(ci·k + j), r·t_out + to] = x[r, ci, to·s − pad + j]` (0 outside).
/// The valid `to` of tap `j` are a range `[lo, hi)` computed once per tap; the segments are only
/// 2–8 floats long, so they are copied by plain loops rather than `memcpy` calls.
fn im2col(op: &Conv1d, rows: usize, a: &[f32], b: Option<&[f32]>, col: &mut [f32]) {
    if op.stride == 1 && op.k == 2 * op.pad + 1 && op.t_in == op.t_out && op.pad <= 8 {
        match op.t_out {
            1 => return im2col_same::<1>(op, rows, a, b, col),
            2 => return im2col_same::<2>(op, rows, a, b, col),
            4 => return im2col_same::<4>(op, rows, a, b, col),
            8 => return im2col_same::<8>(op, rows, a, b, col),
            16 => return im2col_same::<16>(op, rows, a, b, col),
            _ => {}
        }
    }
    let (n, t_out, s, t_in) = (rows * op.t_out, op.t_out, op.stride, op.t_in);
    for j in 0..op.k {
        // to·s + j − pad ∈ [0, t_in)  ⇔  to ∈ [lo, hi)
        let lo = op.pad.saturating_sub(j).div_ceil(s).min(t_out);
        let hi = ((t_in + op.pad).saturating_sub(j)).div_ceil(s).clamp(lo, t_out);
        let first = (lo * s + j).saturating_sub(op.pad);
        for ci in 0..op.cin_a + op.cin_b {
            let (src, c, cn) = if ci < op.cin_a { (a, ci, op.cin_a) } else { (b.expect("concat input"), ci - op.cin_a, op.cin_b) };
            let dst = &mut col[(ci * op.k + j) * n..][..n];
            for (r, d) in dst.chunks_exact_mut(t_out).enumerate() {
                let x = &src[(r * cn + c) * t_in..][..t_in];
                d[..lo].fill(0.0);
                for (q, v) in d[lo..hi].iter_mut().enumerate() {
                    *v = x[first + q * s];
                }
                d[hi..].fill(0.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::GroupNormMish;

    /// Direct convolution + epilogue in f64, the definition the fast path must match.
    fn reference(op: &Conv1d, rows: usize, inp: &Conv1dInputs, p: &Conv1dParams) -> Vec<f64> {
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
                                    inp.a[(r * op.cin_a + ci) * op.t_in + ti as usize]
                                } else {
                                    inp.b.unwrap()[(r * op.cin_b + ci - op.cin_a) * op.t_in + ti as usize]
                                };
                                acc += p.weight[(co * cin + ci) * op.k + j] as f64 * x as f64;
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
                    if let (Some(off), Some(f)) = (op.film, inp.film) {
                        y[i] += (f.t_row[off + co] + f.cond[((f.first_row + r) / f.samples_per_scene) * f.width + off + co]) as f64;
                    }
                    if let Some(res) = inp.residual {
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

    #[test]
    fn both_gemm_paths_match_the_direct_definition() {
        // (cin_a, cin_b, cout, t_in, k, stride, pad, groupnorm+film+residual)
        let cases = [
            (6, 0, 40, 8, 3, 1, 1, true),
            (5, 3, 16, 8, 5, 1, 2, true),
            (7, 0, 33, 9, 3, 2, 1, false),
            (4, 0, 8, 3, 1, 1, 0, false),
            (5, 0, 16, 2, 3, 1, 1, true),
            (3, 2, 8, 4, 1, 1, 0, false),
            // Wide enough to split between two threads (at 64 and at 128 channels).
            (6, 2, 128, 4, 3, 1, 1, true),
            (3, 0, 256, 2, 3, 1, 1, true),
        ];
        for &(cin_a, cin_b, cout, t_in, k, stride, pad, full) in &cases {
            let t_out = (t_in + 2 * pad - k) / stride + 1;
            let groups = if cout % 8 == 0 { 8 } else { 1 };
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
                let inp = Conv1dInputs {
                    a: &a,
                    b: (cin_b > 0).then_some(b.as_slice()),
                    residual: full.then_some(res.as_slice()),
                    film: full.then_some(Film { t_row: &t_row, cond: &cond, width: cout + 3, samples_per_scene: 3, first_row: 1 }),
                };
                let wt = skinny_gemm::pack(&w, cout, (cin_a + cin_b) * k);
                let gn = full.then_some((gamma.as_slice(), beta.as_slice()));
                let general = Conv1dParams { weight: &w, weight_packed: None, bias: &bias, gn };
                let skinny = Conv1dParams { weight_packed: Some(&wt), ..general };
                let want = reference(&op, rows, &inp, &general);
                let paths = if skinny_gemm::available() { vec![("general", &general), ("skinny", &skinny)] } else { vec![("general", &general)] };
                for (path, p) in paths {
                    let mut y = vec![0f32; rows * cout * t_out];
                    let mut scratch = vec![0f32; scratch_len(&op, rows)];
                    conv1d(&op, rows, &inp, p, &mut y, &mut scratch);
                    for (i, (&got, &w)) in y.iter().zip(&want).enumerate() {
                        assert!((got as f64 - w).abs() <= 1e-5 * w.abs().max(1.0), "case {cin_a}+{cin_b}->{cout} k{k} s{stride} rows {rows} {path} [{i}]: {got} vs {w}");
                    }
                    // The two halves of a split op, run one after the other, give the same floats.
                    let mid = channel_split(&op);
                    assert_eq!(mid < cout, cout >= 128, "case ->{cout}: split at {mid}");
                    let mut halves = vec![f32::NAN; y.len()];
                    for ch in [0..mid, mid..cout] {
                        // SAFETY: `halves` holds every row, and nothing else touches it.
                        unsafe { conv1d_channels(&op, rows, &inp, p, ch, halves.as_mut_ptr(), &mut scratch) };
                    }
                    assert_eq!(halves, y, "case ->{cout} {path}: split at {mid}");
                }
            }
        }
    }
}
