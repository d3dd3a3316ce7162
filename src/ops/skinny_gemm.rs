//! GEMM for the denoiser's skinny shapes: `Cᵀ[n, m] = (W[m, k] · B[k, n])ᵀ` with `n = K·T` small
//! (10–40 columns) and the weights pre-transposed once at load (`Wᵀ[k, m]`).
//!
//! A general GEMM packs both operands on every call; here the weights are the big operand
//! (up to 1 MB per op, ≈ 9 MB per denoiser step) and the columns few, so packing the weights
//! each step costs more than the arithmetic. Here the weights are packed once at load, in
//! blocks of 64 output channels (`[m/64][k][64]`, the last block zero-padded), so each block is
//! one contiguous stream the prefetcher follows; the kernel keeps 64 channels (4 AVX-512
//! registers) × up to 6 columns of accumulators, one broadcast of `B` per column and k, and
//! re-reads a block (≤ 200 KB, L2-resident) once per further 6 columns. Without AVX-512 the
//! caller uses the general GEMM ([`super::gemm::sgemm`]) on the unpacked weights instead.

/// Whether this CPU runs [`gemm_wt`].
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
pub const BLOCK: usize = 64;

/// Floats of a packed `[m, k]` weight.
pub fn packed_len(m: usize, k: usize) -> usize {
    blocked_len(m, k, BLOCK)
}

/// `W [m, k]` row-major → the packed `[m/64][k][64]` layout [`gemm_wt`] reads (zero-padded).
pub fn pack(w: &[f32], m: usize, k: usize) -> Vec<f32> {
    pack_blocked(w, m, k, BLOCK)
}

/// Floats of `[⌈m/block⌉][k][block]`.
pub fn blocked_len(m: usize, k: usize, block: usize) -> usize {
    m.div_ceil(block) * block * k
}

/// `W [m, k]` row-major → `[⌈m/block⌉][k][block]`, rows zero-padded to whole blocks: the layout
/// of the AVX-512 kernels that broadcast or load `block` output channels per reduction step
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

/// `ct[j·m + i] = Σₚ W[i, p] · b[p·n + j]` for `i < m`, `j < n`, with `W` [`pack`]ed.
///
/// # Panics
/// If a slice is too short, or if [`available`] is false.
pub fn gemm_wt(m: usize, n: usize, k: usize, wt: &[f32], b: &[f32], ct: &mut [f32]) {
    assert!(wt.len() >= packed_len(m, k) && b.len() >= k * n && ct.len() >= m * n, "skinny gemm: operand too small");
    assert!(available(), "skinny gemm needs AVX-512F");
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AVX-512F is present (asserted), and every access below stays inside the
    // lengths asserted above (column blocks end at `n`, channel groups are masked at `m`).
    unsafe {
        avx512::gemm_wt(m, n, k, wt, b, ct)
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// Channels per register.
    const L: usize = 16;
    /// Registers of channels per block.
    const Q: usize = 4;

    #[target_feature(enable = "avx512f")]
    pub unsafe fn gemm_wt(m: usize, n: usize, k: usize, wt: &[f32], b: &[f32], ct: &mut [f32]) {
        for (blk, i0) in (0..m).step_by(super::BLOCK).enumerate() {
            let rem = m - i0;
            let groups = rem.div_ceil(L).min(Q);
            // Lanes of the block's last register that exist.
            let last = rem.min(Q * L) - (groups - 1) * L;
            let mask: __mmask16 = if last == L { 0xFFFF } else { ((1u32 << last) - 1) as u16 };
            let w = &wt[blk * k * super::BLOCK..][..k * super::BLOCK];
            let mut j0 = 0;
            while j0 < n {
                let step = match n - j0 {
                    6.. => 6,
                    4..=5 => 4,
                    2..=3 => 2,
                    _ => 1,
                };
                // SAFETY: `j0 + step <= n`, `w` holds the block's k × 64 floats, and stores
                // are masked to the block's `rem` channels.
                unsafe {
                    match step {
                        6 => block::<6>(m, n, k, w, b, ct, i0, j0, groups, mask),
                        4 => block::<4>(m, n, k, w, b, ct, i0, j0, groups, mask),
                        2 => block::<2>(m, n, k, w, b, ct, i0, j0, groups, mask),
                        _ => block::<1>(m, n, k, w, b, ct, i0, j0, groups, mask),
                    }
                }
                j0 += step;
            }
        }
    }

    /// Columns `j0..j0+NJ` of channels `i0..i0+64` (padded lanes computed, not stored).
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn block<const NJ: usize>(
        m: usize,
        n: usize,
        k: usize,
        w: &[f32],
        b: &[f32],
        ct: &mut [f32],
        i0: usize,
        j0: usize,
        groups: usize,
        mask: __mmask16,
    ) {
        let mut acc = [[_mm512_setzero_ps(); Q]; NJ];
        let (wp, bp) = (w.as_ptr(), b.as_ptr());
        for p in 0..k {
            // SAFETY: row p of the block: 64 floats at p·64 < k·64.
            let wv: [__m512; Q] = std::array::from_fn(|q| unsafe { _mm512_loadu_ps(wp.add(p * super::BLOCK + q * L)) });
            for (jj, a) in acc.iter_mut().enumerate() {
                // SAFETY: p < k and j0 + jj < n.
                let bj = _mm512_set1_ps(unsafe { *bp.add(p * n + j0 + jj) });
                for q in 0..Q {
                    a[q] = _mm512_fmadd_ps(wv[q], bj, a[q]);
                }
            }
        }
        let cp = ct.as_mut_ptr();
        for (jj, a) in acc.iter().enumerate() {
            for (q, v) in a.iter().enumerate().take(groups) {
                let lanes = if q + 1 == groups { mask } else { 0xFFFF };
                // SAFETY: row j0 + jj < n of Cᵀ, lanes i0 + 16q.. masked at m.
                unsafe { _mm512_mask_storeu_ps(cp.add((j0 + jj) * m + i0 + q * L), lanes, *v) };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_f64_reference_on_every_block_shape() {
        if !available() {
            eprintln!("skinny gemm: no AVX-512F on this CPU; the general GEMM path is used instead");
            return;
        }
        for &(m, n, k) in &[(64, 40, 192), (256, 10, 768), (2, 40, 64), (33, 7, 5), (130, 13, 9), (16, 1, 3), (200, 3, 17)] {
            let w: Vec<f32> = (0..m * k).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0).collect();
            let b: Vec<f32> = (0..k * n).map(|i| ((i * 53 % 97) as f32 - 48.0) / 48.0).collect();
            let wt = pack(&w, m, k);
            let mut ct = vec![f32::NAN; m * n + 5];
            gemm_wt(m, n, k, &wt, &b, &mut ct);
            for i in 0..m {
                for j in 0..n {
                    let want: f64 = (0..k).map(|p| w[i * k + p] as f64 * b[p * n + j] as f64).sum();
                    let got = ct[j * m + i] as f64;
                    assert!((got - want).abs() <= 1e-5 * (k as f64).sqrt() * want.abs().max(1.0), "m {m} n {n} k {k} ({i},{j}): {got} vs {want}");
                }
            }
            assert!(ct[m * n..].iter().all(|v| v.is_nan()), "m {m} n {n} k {k}: wrote past the end");
        }
    }
}
